#!/bin/sh
# Installs a staging tree rendered by `onboard-deploy render` onto this host. Run as root:
#   sh STAGE/opt/onboard/deploy/bootstrap.sh STAGE
# STAGE holds the host's files at their absolute paths, opt/onboard/deploy/{manifest.tsv,host.env} and the
# project's wheel in STAGE/dist/. Idempotent: a second run with the same tree changes nothing and restarts
# nothing. POSIX sh (runs on a stock JetPack 4 / Ubuntu 18.04). DESTDIR (default empty) prefixes every path
# written, for tests.
set -eu

STAGE=${1:?usage: bootstrap.sh STAGE_DIR}
D=${DESTDIR:-}
say() { echo "onboard-bootstrap: $*"; }

HOST_ENV=$(find "$STAGE" -path '*/deploy/host.env' | head -n 1)
[ -n "$HOST_ENV" ] || { say "no deploy/host.env under $STAGE"; exit 2; }
# shellcheck disable=SC1090
. "$HOST_ENV"
MANIFEST=$(dirname "$HOST_ENV")/manifest.tsv
# The versions of every runtime dependency, the same on every host of the fleet and in CI.
CONSTRAINTS=$(dirname "$HOST_ENV")/constraints.txt

# 1. The service user: its own, in dialout for the serial port.
getent group onboard >/dev/null || groupadd --system onboard
if ! id -u onboard >/dev/null 2>&1; then
  useradd --system --gid onboard --groups dialout --home-dir /var/lib/onboard --no-create-home \
    --shell /usr/sbin/nologin onboard
  say "created user onboard"
fi
id -nG onboard | tr ' ' '\n' | grep -qx dialout || usermod -aG dialout onboard

# 2. chrony (the fleet's clock discipline; replaces systemd-timesyncd).
if ! command -v chronyd >/dev/null 2>&1; then
  say "installing chrony"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chrony
fi

# 3. The files of the manifest, each only if it differs.
changed_udev=0 changed_chrony=0 changed_systemd=0 changed_any=0
while read -r kind mode group path target; do
  dst="$D$path"
  case "$kind" in
    file)
      src="$STAGE$path"
      if [ -f "$dst" ] && cmp -s "$src" "$dst"; then
        chmod "$mode" "$dst"; chgrp "$group" "$dst"
        continue
      fi
      install -D -m "$mode" "$src" "$dst"
      chgrp "$group" "$dst"
      say "installed $path" ;;
    link)
      [ "$(readlink "$dst" 2>/dev/null || true)" = "$target" ] && continue
      mkdir -p "$(dirname "$dst")"
      ln -sfn "$target" "$dst"
      say "linked $path -> $target" ;;
    *) continue ;;
  esac
  changed_any=1
  case "$path" in
    /etc/udev/*) changed_udev=1 ;;
    /etc/chrony/*) changed_chrony=1 ;;
    /etc/systemd/*) changed_systemd=1 ;;
  esac
done < "$MANIFEST"
# Hardening drop-ins of another systemd version (the inventory's version corrected): not in the manifest, so
# removed; a drop-in with settings the host's systemd does not know would be logged and ignored on each load.
for f in "$D"/etc/systemd/system/*.service.d/50-hardening-v*.conf; do
  [ -e "$f" ] || continue
  p=${f#"$D"}
  awk -v p="$p" '$1 == "file" && $4 == p { found = 1 } END { exit !found }' "$MANIFEST" && continue
  rm -f "$f"
  say "removed $p"
  changed_systemd=1 changed_any=1
done

# 4. A modern Python (uv-managed; JetPack 4 ships 3.6) and the project in its own virtual environment.
UV="$D$PREFIX/bin/uv"
if [ ! -x "$UV" ]; then
  if [ -x "$STAGE/dist/uv" ]; then
    install -D -m 0755 "$STAGE/dist/uv" "$UV"
  else
    say "installing uv into $PREFIX/bin"
    curl -LsSf https://astral.sh/uv/install.sh | env UV_INSTALL_DIR="$D$PREFIX/bin" UV_NO_MODIFY_PATH=1 sh
  fi
fi
export UV_PYTHON_INSTALL_DIR="$D$PREFIX/python" UV_CACHE_DIR="$D/var/cache/onboard-uv"
VENV="$D$PREFIX/venv"
if [ ! -x "$VENV/bin/python" ]; then
  "$UV" python install "$PYTHON_VERSION"
  "$UV" venv --python "$PYTHON_VERSION" "$VENV"
  changed_any=1
fi
# Other wheels in dist/ (a wheelhouse, e.g. eclipse-zenoh built for glibc 2.27) are installed with it.
WHEEL=$(find "$STAGE/dist" -maxdepth 1 -name 'formation_onboard-*.whl' 2>/dev/null | sort | tail -n 1)
if [ -n "$WHEEL" ]; then
  # a new constraints file reinstalls too
  sum=$({ find "$STAGE/dist" -maxdepth 1 -name '*.whl' | sort; echo "$CONSTRAINTS"; } | xargs cat | sha256sum \
    | cut -d' ' -f1)
  if [ "$(cat "$D$PREFIX/deploy/wheel.sha256" 2>/dev/null || true)" != "$sum" ]; then
    # Every wheel of dist/ is a requirement (a wheelhouse's versions win over newer ones on PyPI), and nothing
    # is built on the robot: --no-build picks the newest version of each dependency with a wheel for this
    # glibc (e.g. numpy with manylinux_2_17 wheels on JetPack 4's glibc 2.27), within the constraints file's
    # pins (-c: a version it does not allow is not installed; the install fails instead).
    # shellcheck disable=SC2046
    "$UV" pip install --python "$VENV/bin/python" --no-build --find-links "$STAGE/dist" -c "$CONSTRAINTS" \
      --reinstall-package formation-onboard $(find "$STAGE/dist" -maxdepth 1 -name '*.whl' | sort)
    echo "$sum" > "$D$PREFIX/deploy/wheel.sha256"
    say "installed $(basename "$WHEEL")"
    changed_any=1
  fi
fi
for dir in /var/lib/onboard /var/lib/onboard/recordings; do
  [ -d "$D$dir" ] || install -d -m 0750 "$D$dir"
  chown onboard:onboard "$D$dir"
done

# 5. Reload what changed; enable the units; (re)start them.
for u in $DISABLE_UNITS; do
  if systemctl is-enabled --quiet "$u" 2>/dev/null || systemctl is-active --quiet "$u" 2>/dev/null; then
    systemctl disable --now "$u" && say "disabled $u"
  fi
done
if [ "$changed_udev" = 1 ]; then
  udevadm control --reload-rules
  udevadm trigger --action=add --subsystem-match=tty --subsystem-match=usb-serial
fi
if [ "$changed_chrony" = 1 ]; then
  systemctl restart chrony 2>/dev/null || systemctl restart chronyd
fi
if [ "$changed_systemd" = 1 ]; then
  systemctl daemon-reload
fi
# shellcheck disable=SC2086
systemctl enable $UNITS >/dev/null 2>&1
if [ "$changed_any" = 1 ]; then
  # shellcheck disable=SC2086
  systemctl restart --no-block $UNITS
  say "restarted $UNITS"
else
  # shellcheck disable=SC2086
  systemctl start --no-block $UNITS
  say "nothing changed"
fi
# shellcheck disable=SC2086
systemctl --no-pager --lines=0 status $UNITS || true
