"""The fleet's public-key infrastructure: one CA, the router's certificate, one client certificate per robot
and one for the operator (``onboard-certs``).

Every Zenoh link of the fleet is mutual TLS: the router presents ``router.pem`` (with the DNS names and IP
addresses the robots dial as subject alternative names); each robot presents ``robot-<id>.pem`` whose common
name (CN) names the robot, and the ground station presents ``operator.pem``. The router's access-control rules
(:mod:`deploy.acl`) match these common names, so the CN *is* the identity: keep ``ca.key`` off the robots.

Layout of the PKI directory (keys are 0600, certificates 0644)::

    ca.pem ca.key                  the fleet CA (self-signed)
    router.pem router.key          server + client auth, SANs = --router-name values
    operator.pem operator.key      client auth, CN "operator"
    robot-<id>.pem robot-<id>.key  client auth, CN "robot-<id>"

Idempotent: an existing CA is reused; an existing leaf is kept while it is signed by that CA, has the expected
CN (and, for the router, the requested names) and is valid for at least 30 more days. ``--force`` re-issues
everything (a new CA: every robot must then be re-provisioned).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from onboard import __version__

ROUTER_CN = "router"
OPERATOR_CN = "operator"
DEFAULT_ROUTER_NAMES = ("localhost", "127.0.0.1")
DEFAULT_DAYS = 825
RENEW_BEFORE = dt.timedelta(days=30)


def robot_cn(robot_id: int) -> str:
    """The common name of robot ``robot_id``'s client certificate (and its file stem in the PKI directory)."""
    return f"robot-{robot_id}"


@dataclass(frozen=True)
class Pki:
    """Paths of a PKI directory made by :func:`ensure_pki`."""

    directory: Path

    @property
    def ca_cert(self) -> Path:
        return self.directory / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.directory / "ca.key"

    def cert(self, name: str) -> Path:
        return self.directory / f"{name}.pem"

    def key(self, name: str) -> Path:
        return self.directory / f"{name}.key"


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    os.chmod(path, 0o644)


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{path}: not an EC private key")
    return key


def load_cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def common_name(cert: x509.Certificate) -> str:
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def _general_names(names: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return out


def _builder(
    subject: x509.Name, issuer: x509.Name, key: ec.EllipticCurvePrivateKey, days: int, *, ca: bool
) -> x509.CertificateBuilder:
    """What the CA and the leaves have in common: names, validity (from an hour ago, for clock skew), basic
    constraints and key usage (a CA signs certificates; a leaf only signs its handshakes)."""
    now = _now()
    usage = x509.KeyUsage(
        digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
        key_agreement=False, key_cert_sign=ca, crl_sign=ca, encipher_only=False, decipher_only=False,
    )  # fmt: skip
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(usage, critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )


def make_ca(name: str, days: int = DEFAULT_DAYS * 4) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA certificate named ``name`` and its key."""
    key = _new_key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    return key, _builder(subject, subject, key, days, ca=True).sign(key, hashes.SHA256())


def issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    cn: str,
    *,
    names: Sequence[str] = (),
    server: bool = False,
    days: int = DEFAULT_DAYS,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A leaf certificate named ``cn``, signed by the CA: client auth, and server auth if ``server``.

    ``names`` become subject alternative names (DNS names or IP addresses); the CN is always one of them.
    """
    key = _new_key()
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if server else [])
    san = _general_names(dict.fromkeys([cn, *names]))
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
    cert = (
        _builder(subject, ca_cert.subject, key, days, ca=False)
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def signed_by(cert: x509.Certificate, ca_cert: x509.Certificate) -> bool:
    try:
        cert.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, InvalidSignature):
        return False
    return True


def san_names(cert: x509.Certificate) -> set[str]:
    """The DNS names and IP addresses a certificate is for (its subject alternative names)."""
    try:
        ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set()
    return {str(n) for n in ext.get_values_for_type(x509.DNSName)} | {
        str(ip) for ip in ext.get_values_for_type(x509.IPAddress)
    }


def _leaf_ok(pki: Pki, stem: str, ca_cert: x509.Certificate, cn: str, names: Sequence[str]) -> bool:
    if not (pki.cert(stem).exists() and pki.key(stem).exists()):
        return False
    try:
        cert = load_cert(pki.cert(stem))
        key = _load_key(pki.key(stem))
    except ValueError:
        return False
    return (
        signed_by(cert, ca_cert)
        and common_name(cert) == cn
        and set(names) <= san_names(cert)
        and cert.public_key() == key.public_key()
        and cert.not_valid_after_utc - _now() > RENEW_BEFORE
    )


def ensure_pki(
    directory: str | Path,
    robot_ids: Iterable[int],
    *,
    fleet_name: str = "fleet",
    router_names: Sequence[str] = DEFAULT_ROUTER_NAMES,
    days: int = DEFAULT_DAYS,
    force: bool = False,
) -> list[Path]:
    """Make (or complete) the PKI directory. Returns the files written; an up-to-date directory returns []."""
    pki = Pki(Path(directory))
    written: list[Path] = []
    if force or not (pki.ca_cert.exists() and pki.ca_key.exists()):
        ca_key, ca_cert = make_ca(f"{fleet_name} fleet CA")
        _write_key(pki.ca_key, ca_key)
        _write_cert(pki.ca_cert, ca_cert)
        written += [pki.ca_key, pki.ca_cert]
        force = True  # leaves of an old CA are worthless now
    else:
        ca_key, ca_cert = _load_key(pki.ca_key), load_cert(pki.ca_cert)
    leaves: list[tuple[str, str, Sequence[str], bool]] = [(ROUTER_CN, ROUTER_CN, tuple(router_names), True)]
    leaves.append((OPERATOR_CN, OPERATOR_CN, (), False))
    leaves += [(robot_cn(i), robot_cn(i), (), False) for i in robot_ids]
    for stem, cn, names, server in leaves:
        if not force and _leaf_ok(pki, stem, ca_cert, cn, names):
            continue
        key, cert = issue(ca_key, ca_cert, cn, names=names, server=server, days=days)
        _write_key(pki.key(stem), key)
        _write_cert(pki.cert(stem), cert)
        written += [pki.key(stem), pki.cert(stem)]
    return written


def _robot_ids_from_args(args: argparse.Namespace) -> tuple[str, list[int]]:
    from onboard.fleetfile import load_fleet

    fleet = load_fleet(args.fleet)
    return fleet.name, [r.id for r in fleet.robots]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="onboard-certs",
        description="Make the fleet's CA, the router's certificate and one client certificate per robot and "
        "for the operator (idempotent).",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--fleet", required=True, help="the fleet file (robot ids and fleet name come from it)")
    p.add_argument("--out", required=True, help="PKI directory (created); keep ca.key here, never on a robot")
    p.add_argument(
        "--router-name",
        action="append",
        default=None,
        metavar="NAME",
        help="DNS name or IP address the clients dial the router by (repeat; default: localhost, 127.0.0.1)",
    )
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity of leaf certificates")
    p.add_argument("--force", action="store_true", help="re-issue everything, the CA included")
    args = p.parse_args(argv)
    try:
        fleet_name, ids = _robot_ids_from_args(args)
        written = ensure_pki(
            args.out,
            ids,
            fleet_name=fleet_name,
            router_names=tuple(args.router_name or DEFAULT_ROUTER_NAMES),
            days=args.days,
            force=args.force,
        )
    except (OSError, ValueError) as e:
        print(f"onboard-certs: {e}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    if not written:
        print(f"{args.out}: up to date")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
