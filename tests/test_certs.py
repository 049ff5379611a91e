"""The fleet PKI (deploy/certs.py, ``onboard-certs``)."""

from __future__ import annotations

import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("cryptography")

from cryptography import x509

from deploy.certs import (
    OPERATOR_CN,
    ROUTER_CN,
    Pki,
    common_name,
    ensure_pki,
    load_cert,
    robot_cn,
    signed_by,
)

FLEET_FILE = Path(__file__).resolve().parents[1] / "onboard" / "scenarios" / "paper-experiment.yaml"
IDS = [0, 1, 2, 3]


def stems() -> list[str]:
    return [ROUTER_CN, OPERATOR_CN, *(robot_cn(i) for i in IDS)]


def test_makes_ca_router_operator_and_one_certificate_per_robot(tmp_path: Path) -> None:
    written = ensure_pki(tmp_path, IDS, fleet_name="paper-experiment")
    pki = Pki(tmp_path)
    assert len(written) == 2 * (1 + len(stems()))
    ca = load_cert(pki.ca_cert)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for stem in stems():
        cert = load_cert(pki.cert(stem))
        assert common_name(cert) == stem
        assert signed_by(cert, ca)
        assert stat.S_IMODE(pki.key(stem).stat().st_mode) == 0o600
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH in eku
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert stat.S_IMODE(pki.ca_key.stat().st_mode) == 0o600
    router = load_cert(pki.cert(ROUTER_CN))
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in san.get_values_for_type(x509.DNSName)
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    eku = router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert x509.oid.ExtendedKeyUsageOID.SERVER_AUTH in eku
    assert robot_cn(2) == "robot-2"


def test_second_run_changes_nothing(tmp_path: Path) -> None:
    ensure_pki(tmp_path, IDS)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert ensure_pki(tmp_path, IDS) == []
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_adds_what_is_missing_and_reissues_what_is_wrong(tmp_path: Path) -> None:
    ensure_pki(tmp_path, IDS)
    pki = Pki(tmp_path)
    ca_before = pki.ca_cert.read_bytes()
    other = tmp_path / "other"
    ensure_pki(other, IDS)
    shutil.copy(Pki(other).cert(robot_cn(1)), pki.cert(robot_cn(1)))  # a certificate of another CA
    written = ensure_pki(tmp_path, [*IDS, 4], router_names=("localhost", "127.0.0.1", "edge.example.net"))
    assert set(written) == {
        pki.cert(robot_cn(1)),
        pki.key(robot_cn(1)),
        pki.cert(robot_cn(4)),
        pki.key(robot_cn(4)),
        pki.cert(ROUTER_CN),
        pki.key(ROUTER_CN),
    }
    assert pki.ca_cert.read_bytes() == ca_before
    assert signed_by(load_cert(pki.cert(robot_cn(1))), load_cert(pki.ca_cert))


def test_other_ca_does_not_verify(tmp_path: Path) -> None:
    ensure_pki(tmp_path / "a", IDS)
    ensure_pki(tmp_path / "b", IDS)
    assert not signed_by(
        load_cert(Pki(tmp_path / "b").cert(robot_cn(0))), load_cert(Pki(tmp_path / "a").ca_cert)
    )


def test_force_makes_a_new_ca(tmp_path: Path) -> None:
    ensure_pki(tmp_path, IDS)
    ca = Pki(tmp_path).ca_cert.read_bytes()
    assert len(ensure_pki(tmp_path, IDS, force=True)) == 2 * (1 + len(stems()))
    assert Pki(tmp_path).ca_cert.read_bytes() != ca


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_openssl_agrees(tmp_path: Path) -> None:
    ensure_pki(tmp_path, IDS)
    pki = Pki(tmp_path)
    for stem in stems():
        out = subprocess.run(
            ["openssl", "verify", "-CAfile", str(pki.ca_cert), str(pki.cert(stem))],
            capture_output=True,
            text=True,
        )
        assert out.returncode == 0 and out.stdout.strip().endswith("OK"), out.stdout + out.stderr


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "deploy.certs", *args], capture_output=True, text=True, timeout=60
    )


def test_cli(tmp_path: Path) -> None:
    out = run_cli("--fleet", str(FLEET_FILE), "--out", str(tmp_path / "pki"), "--router-name", "192.0.2.1")
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("wrote ") == 14
    router = load_cert(Pki(tmp_path / "pki").cert(ROUTER_CN))
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["192.0.2.1"]
    again = run_cli("--fleet", str(FLEET_FILE), "--out", str(tmp_path / "pki"), "--router-name", "192.0.2.1")
    assert again.returncode == 0 and "up to date" in again.stdout


def test_cli_bad_fleet_is_one_line_exit_2(tmp_path: Path) -> None:
    out = run_cli("--fleet", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "pki"))
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and "missing.yaml" in out.stderr
