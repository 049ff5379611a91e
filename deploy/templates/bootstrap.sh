#!/bin/sh
# Installs a staging tree rendered by `onboard-deploy render` onto this host. Run as root:
#   sh STAGE/opt/onboard/deploy/bootstrap.sh STAGE
# STAGE holds the host's files at their absolute paths, opt/onboard/deploy/{manifest.tsv,host.env} and the
# project's wheel in STAGE/dist/. Idempotent: a second run with the same tree changes nothing and restarts
# nothing. POSIX sh (runs on a stock JetPack 4 / Ubuntu 18.04).
set -eu

STAGE=${1:?usage: bootstrap.sh STAGE_DIR}
say() { echo "onboard-bootstrap: $*"; }

HOST_ENV=$(find "$STAGE" -path '*/deploy/host.env' | head -n 1)
[ -n "$HOST_ENV" ] || { say "no deploy/host.env under $STAGE"; exit 2; }
# shellcheck disable=SC1090
. "$HOST_ENV"
MANIFEST=$(dirname "$HOST_ENV")/manifest.tsv

# 1. The service user: its own, in dialout for the serial port.
getent group onboard >/dev/null || groupadd --system onboard
if ! id -u onboard >/dev/null 2>&1; then
  useradd --system --gid onboard --groups dialout --home-dir /var/lib/onboard --no-create-home \
    --shell /usr/sbin/nologin onboard
  say "created user onboard"
fi
id -nG onboard | tr ' ' '\n' | grep -qx dialout || usermod -aG dialout onboard

# 2. chrony (the fleet's clock discipline; replaces systemd-timesyncd) and rsync.
if ! command -v chronyd >/dev/null 2>&1; then
  say "installing chrony"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chrony
fi

# 3. The files of the manifest, each only if it differs.
changed_udev=0 changed_chrony=0 changed_systemd=0 changed_any=0
while read -r kind mode group path target; do
  case "$kind" in
    file)
      src="$STAGE$path"
      if [ -f "$path" ] && cmp -s "$src" "$path"; then
        chmod "$mode" "$path"; chgrp "$group" "$path"
        continue
      fi
      install -D -m "$mode" -o root -g "$group" "$src" "$path"
      say "installed $path" ;;
    link)
      [ "$(readlink "$path" 2>/dev/null || true)" = "$target" ] && continue
      mkdir -p "$(dirname "$path")"
      ln -sfn "$target" "$path"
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

# 4. A modern Python (uv-managed; JetPack 4 ships 3.6) and the project in its own virtual environment.
UV="$PREFIX/bin/uv"
if [ ! -x "$UV" ]; then
  if [ -x "$STAGE/dist/uv" ]; then
    install -D -m 0755 "$STAGE/dist/uv" "$UV"
  else
    say "installing uv into $PREFIX/bin"
    curl -LsSf https://astral.sh/uv/install.sh | env UV_INSTALL_DIR="$PREFIX/bin" UV_NO_MODIFY_PATH=1 sh
  fi
fi
export UV_PYTHON_INSTALL_DIR="$PREFIX/python" UV_CACHE_DIR=/var/cache/onboard-uv
if [ ! -x "$PREFIX/venv/bin/python" ]; then
  "$UV" python install "$PYTHON_VERSION"
  "$UV" venv --python "$PYTHON_VERSION" "$PREFIX/venv"
  changed_any=1
fi
WHEEL=$(ls "$STAGE"/dist/formation_onboard-*.whl 2>/dev/null | tail -n 1 || true)
if [ -n "$WHEEL" ]; then
  sum=$(sha256sum "$WHEEL" | cut -d' ' -f1)
  if [ "$(cat "$PREFIX/deploy/wheel.sha256" 2>/dev/null || true)" != "$sum" ]; then
    "$UV" pip install --python "$PREFIX/venv/bin/python" --reinstall-package formation-onboard "$WHEEL"
    echo "$sum" > "$PREFIX/deploy/wheel.sha256"
    say "installed $(basename "$WHEEL")"
    changed_any=1
  fi
fi
install -d -o onboard -g onboard -m 0750 /var/lib/onboard /var/lib/onboard/recordings

# 5. Reload what changed.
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
[ "$changed_systemd" = 1 ] && systemctl daemon-reload
# shellcheck disable=SC2086
systemctl enable $UNITS >/dev/null 2>&1
if [ "$changed_any" = 1 ]; then
  # shellcheck disable=SC2086
  systemctl restart --no-block $UNITS && say "restarted $UNITS"
else
  # shellcheck disable=SC2086
  systemctl start --no-block $UNITS
  say "nothing changed"
fi
# shellcheck disable=SC2086
systemctl --no-pager --lines=0 status $UNITS || true
