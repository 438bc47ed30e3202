"""``flowswarm credentials DIR --vehicles N``: a swarm's TLS credentials for mutual TLS and
access control (:mod:`companion.acl`): a private CA, and a certificate and key per participant
whose common name names it (``vehicle-<k>``, ``ground``, ``simulator``), EC P-256, valid for
127.0.0.1, localhost and the names given with ``--host``, for server and client use.

Keys are written readable by their owner only. Copy ``ca.pem`` and one participant's
``<name>.pem`` / ``<name>.key`` to each machine; keep ``ca.key`` off the vehicles (it makes new
certificates).
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from companion.acl import GROUND_CN, SIMULATOR_CN, vehicle_cn


def _write(path: Path, data: bytes, private: bool) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def make_credentials(
    out_dir: str | Path,
    names: Sequence[str],
    hosts: Sequence[str] = (),
    days: int = 365,
) -> dict[str, dict[str, str]]:
    """A CA (``ca.pem``, ``ca.key``) and a certificate per name; returns, per name, the
    bus's TLS settings (``tls_root_ca``, ``tls_cert``, ``tls_key``: file paths)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    pem = serialization.Encoding.PEM

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def signed(subject, key, issuer_key, extensions) -> x509.Certificate:
        b = x509.CertificateBuilder().subject_name(name(subject)).issuer_name(name("flowswarm-ca"))
        b = b.public_key(key.public_key()).serial_number(x509.random_serial_number())
        b = b.not_valid_before(now - datetime.timedelta(minutes=5))
        b = b.not_valid_after(now + datetime.timedelta(days=days))
        for ext, critical in extensions:
            b = b.add_extension(ext, critical=critical)
        return b.sign(issuer_key, hashes.SHA256())

    def key_bytes(key) -> bytes:
        return key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = signed("flowswarm-ca", ca_key, ca_key, [(x509.BasicConstraints(True, None), True)])
    _write(out / "ca.pem", ca.public_bytes(pem), private=False)
    _write(out / "ca.key", key_bytes(ca_key), private=True)
    alt: list[x509.GeneralName] = [
        x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
        x509.DNSName("localhost"),
    ]
    for h in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    settings = {}
    for n in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = signed(n, key, ca_key, [
            (x509.SubjectAlternativeName(alt), False),
            (x509.BasicConstraints(False, None), True),
            (x509.ExtendedKeyUsage(usage), False),
        ])  # fmt: skip
        _write(out / f"{n}.pem", cert.public_bytes(pem), private=False)
        _write(out / f"{n}.key", key_bytes(key), private=True)
        settings[n] = {
            "tls_root_ca": str(out / "ca.pem"),
            "tls_cert": str(out / f"{n}.pem"),
            "tls_key": str(out / f"{n}.key"),
        }
    return settings


def swarm_names(n_vehicles: int) -> list[str]:
    return [vehicle_cn(k) for k in range(n_vehicles)] + [GROUND_CN, SIMULATOR_CN]


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("dir", help="folder for ca.pem, ca.key and <name>.pem / <name>.key")
    ap.add_argument("--vehicles", type=int, required=True, help="vehicles 0..N-1")
    ap.add_argument("--host", action="append", default=[], help="more names or addresses")
    ap.add_argument("--days", type=int, default=365)


def run(args: argparse.Namespace) -> int:
    names = swarm_names(args.vehicles)
    make_credentials(args.dir, names, args.host, args.days)
    print(f"credentials: ca.pem and {', '.join(names)} in {args.dir}", file=sys.stderr)
    return 0
