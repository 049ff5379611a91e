"""The systemd versions table (deploy/systemd_versions.py) and the units rendered for systemd 237, 245 and
249: no setting or system-call group newer than the target, ``systemd-analyze verify`` (here, systemd of
this machine) clean on each unit with its drop-ins, and every ``Documentation=`` a file the staging
installs. The table in docs/deploy.md is the code's."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

pytest.importorskip("cryptography")

from test_inventory import FLEET, FLEET_FILE, inventory
from test_render import fleet_pki
from test_systemd_units import needs_analyze, verify

from deploy.certs import Pki
from deploy.render import Host, Sources, render
from deploy.systemd_versions import (
    BASELINE,
    DIRECTIVES,
    SYSCALL_GROUPS,
    UNANNOUNCED,
    UnknownSettingError,
    newest,
    parse_systemctl_version,
    requirements,
    settings,
)

REPO = Path(__file__).resolve().parents[1]
UNITS = REPO / "systemd"
NEWS = Path("/usr/share/doc/systemd/NEWS.gz")  # systemd's own NEWS, where the Debian package ships it
TARGETS = (237, 245, 249)  # JetPack 4, 5 and 6
EARLIER_MENTION = {"RemoveIPC": "212 names logind.conf's RemoveIPC=, not the unit setting"}


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return fleet_pki(tmp_path_factory.mktemp("pki"))


def rendered(pki: Pki, systemd: int, prefix: str = "/opt/onboard", realtime: bool = True) -> list[Host]:
    """The paper fleet's hosts, every robot and the router on ``systemd``."""
    inv = inventory(
        systemd=systemd,
        prefix=prefix,
        realtime=realtime,
        router={"host": "192.0.2.1", "address": "192.0.2.1", "systemd": systemd},
    )
    return render(FLEET, inv, Sources(FLEET_FILE.read_bytes(), pki))


def unit_files(host: Host) -> dict[str, str]:
    """The host's units and drop-ins, relative to /etc/systemd/system."""
    d = "/etc/systemd/system/"
    return {
        f.path.removeprefix(d): f.content.decode()
        for f in host.files
        if f.path.startswith(d) and f.link is None
    }


def test_every_setting_of_the_units_is_in_the_table() -> None:
    for p in sorted(UNITS.iterdir()):
        need = requirements(p.read_text())
        assert need, p.name
        for key, _value in settings(p.read_text()):
            assert key in need
    with pytest.raises(UnknownSettingError, match="ProtectProc="):
        requirements("[Service]\nProtectProc=invisible\n")
    with pytest.raises(UnknownSettingError, match="@pkey"):
        requirements("[Service]\nSystemCallFilter=@pkey\n")


def test_the_base_units_keep_to_systemd_237() -> None:
    """Before: ProtectClock=, ProtectHostname=, ProtectKernelLogs=, RestrictSUIDSGID= and @system-service in
    the base units, which systemd 237 ignores with a log line. Now the base needs 237 at most."""
    for p in sorted(UNITS.iterdir()):
        too_new = {k: s.version for k, s in requirements(p.read_text()).items() if s.version > BASELINE}
        assert too_new == {}, p.name
    assert newest("[Service]\nProtectClock=yes\n") == 245
    assert newest("[Service]\nSystemCallFilter=@system-service\n") == 241


def test_rows_cite_their_news_section() -> None:
    for name, s in {**DIRECTIVES, **SYSCALL_GROUPS}.items():
        assert s.how in ("added", "named", "unannounced"), name
        if s.how == "unannounced":
            assert s.version == UNANNOUNCED and s.news.startswith("not announced in NEWS"), name
        else:
            assert s.news.startswith(f"NEWS, CHANGES WITH {s.version}"), name


@pytest.mark.skipif(not NEWS.exists(), reason="no systemd NEWS file on this machine")
def test_each_row_is_what_news_says() -> None:
    """Each ``added``/``named`` row: its NEWS section names it, and no older section does; an
    ``unannounced`` one is announced nowhere as new ("A new ... X=", "X= has been added")."""
    import gzip

    text = gzip.decompress(NEWS.read_bytes()).decode()
    sections = {
        int(m.group(1)): body
        for m, body in zip(
            re.finditer(r"^CHANGES WITH (\d+)", text, re.MULTILINE),
            re.split(r"^CHANGES WITH \d+.*$", text, flags=re.MULTILINE)[1:],
            strict=True,
        )
    }
    flat = {v: " ".join(body.split()) for v, body in sections.items()}
    for name, s in {**DIRECTIVES, **SYSCALL_GROUPS}.items():
        word = name if name.startswith("@") else f"{name}="
        mention = re.compile(rf"(?<![A-Za-z]){re.escape(word)}")
        named_in = sorted(v for v, body in flat.items() if mention.search(body))
        if s.how == "unannounced":
            assert not any(
                re.search(
                    rf"new \S+ (?:setting|option) {re.escape(word)}|{re.escape(word)} has been added", b
                )
                for b in flat.values()
            ), name
        elif name in EARLIER_MENTION:
            assert named_in and named_in[0] < s.version, name
        else:
            assert named_in and named_in[0] == s.version, (name, named_in[:3])


@pytest.mark.parametrize("systemd", TARGETS)
def test_rendered_units_and_drop_ins_need_no_newer_systemd(pki: Pki, systemd: int) -> None:
    hosts = [h for h in rendered(pki, systemd) if h.name != "operator"]
    seen: set[str] = set()
    for h in hosts:
        for name, text in unit_files(h).items():
            for key, since in requirements(text).items():
                assert since.version <= systemd, (h.name, name, key, since)
                seen.add(key)
    # the hardening is all there once the target has it
    newer = {"ProtectClock", "ProtectHostname", "ProtectKernelLogs", "RestrictSUIDSGID", "@system-service"}
    assert newer <= seen if systemd >= 245 else not (newer & seen)


def test_drop_ins_by_target(pki: Pki) -> None:
    names = {
        v: sorted(n for n in unit_files(rendered(pki, v)[1]) if ".service.d/50-hardening" in n)
        for v in TARGETS
    }
    assert names[237] == []
    assert (
        names[245]
        == names[249]
        == [f"onboard@.service.d/50-hardening-v{v}.conf" for v in (241, 242, 244, 245)]
    )
    router = unit_files(next(h for h in rendered(pki, 245) if h.name == "router"))
    assert "ProtectClock=yes" in router["onboard-router.service.d/50-hardening-v245.conf"]


@needs_analyze
@pytest.mark.parametrize("systemd", TARGETS)
def test_rendered_units_verify_with_their_drop_ins(pki: Pki, systemd: int, tmp_path: Path) -> None:
    """``systemd-analyze verify`` of each unit with its drop-ins as rendered for ``systemd`` (the realtime
    one too), no warning. This machine's systemd is newer than the targets: it checks the syntax and values,
    not that an older systemd knows the settings (the table does that)."""
    for h in rendered(pki, systemd):
        files = unit_files(h)
        for unit in (n for n in files if n.endswith(".service")):
            d = tmp_path / h.name / unit
            d.mkdir(parents=True)
            own = {n: t for n, t in files.items() if n == unit or n.startswith(f"{unit}.d/")}
            out = verify(own, d, unit)
            assert out.returncode == 0 and out.stderr.strip() == "", (h.name, unit, out.stderr)


@needs_analyze
def test_verify_reads_the_drop_ins(pki: Pki, tmp_path: Path) -> None:
    """The check above can fail: a bad value in a rendered drop-in is reported."""
    files = unit_files(rendered(pki, 249)[0])
    own = {n: t for n, t in files.items() if n.startswith("onboard@.service")}
    own["onboard@.service.d/50-hardening-v245.conf"] += "ProtectClock=maybe\n"
    out = verify(own, tmp_path, "onboard@.service")
    assert "50-hardening-v245.conf" in out.stderr and "maybe" in out.stderr, out.stderr


@pytest.mark.parametrize("systemd", (237, 249))
def test_every_documentation_path_is_installed(pki: Pki, systemd: int) -> None:
    """Before: Documentation=file:///opt/onboard/share/docs/deploy.md, which nothing installed. Now every
    file:// path the rendered units name is a file of the host's staging (in its manifest), with the
    repository's docs/ content."""
    prefix = "/opt/fleet"
    for h in rendered(pki, systemd, prefix=prefix):
        if h.name == "operator":
            continue
        staged = {f.path: f for f in h.files if f.link is None}
        manifest = staged[f"{prefix}/deploy/manifest.tsv"].content.decode()
        docs = [
            uri.removeprefix("file://")
            for text in unit_files(h).values()
            for line in re.findall(r"^Documentation=(.*)$", text, flags=re.MULTILINE)
            for uri in line.split()
        ]
        assert docs and all(d.startswith(f"{prefix}/share/docs/") for d in docs), docs
        for d in docs:
            assert d in staged and f" {d}\n" in manifest, (h.name, d)
            assert staged[d].content == (REPO / "docs" / Path(d).name).read_bytes()


def test_parse_systemctl_version() -> None:
    assert parse_systemctl_version("systemd 237\n+PAM +AUDIT +SELINUX\n") == 237
    assert parse_systemctl_version("systemd 245 (245.4-4ubuntu3.22)\n+PAM\n") == 245
    with pytest.raises(
        ValueError, match="not the output of systemctl --version: 'bash: systemctl: not found'"
    ):
        parse_systemctl_version("bash: systemctl: not found\n")


@pytest.mark.skipif(shutil.which("systemctl") is None, reason="no systemctl here")
def test_parse_this_machines_systemctl_version() -> None:
    import subprocess

    out = subprocess.run(["systemctl", "--version"], capture_output=True, text=True, check=True).stdout
    assert parse_systemctl_version(out) == int(out.split()[1])


def test_the_docs_table_is_the_codes() -> None:
    """docs/deploy.md's table: one row per setting and group, with the code's version."""
    text = (
        (REPO / "docs" / "deploy.md").read_text().split("\n## systemd versions\n", 1)[1].split("\n## ", 1)[0]
    )
    rows = dict(re.findall(r"^\| `([@A-Za-z-]+=?)` \| ([^|]+) \|", text, flags=re.MULTILINE))
    want = {f"{k}=": s for k, s in DIRECTIVES.items()} | dict(SYSCALL_GROUPS)
    assert set(rows) == set(want)
    for name, s in want.items():
        assert rows[name].strip() == ("—" if s.version == UNANNOUNCED else str(s.version)), name
