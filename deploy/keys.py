"""`maic keys DIR --agents N`: the swarm's certificate authority and one key/certificate per process.

Secure mode (docs/SWARM.md, "Secure mode") runs every process as a Zenoh client of one router hub
over mutual TLS; the hub's access control names each process by its certificate's common name
(world, learner, supervisor, observer, agent-<i>), so the name in the certificate *is* the role.
The hub's own certificate ("hub") carries a subjectAltName for every address clients dial, which
TLS name verification checks. Made with the `cryptography` package (an optional extra: `pip install
"maic[secure]"`), never by shelling out; private keys are written 0600.
"""
from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
from pathlib import Path

from bus.session import identities

HUB = "hub"  # the identity whose certificate the hub listens with
DAYS = 825  # validity of every certificate (the longest most TLS stacks accept for a leaf)
DEFAULT_HOSTS = "127.0.0.1,localhost"


class KeysMissing(RuntimeError):
    """The `cryptography` package is not installed; the message says what to install."""


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise KeysMissing("maic keys needs the cryptography package: pip install 'maic[secure]' "
                          "(or pip install 'cryptography>=41')") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _alt_names(x509, hosts: list[str]) -> list:
    out = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def _write_key(path: Path, key, serialization) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def make_keys(folder: str | Path, agents: int, hosts: list[str] | None = None, days: int = DAYS) -> list[str]:
    """Write ca.crt (+ ca.key) and <name>.crt/.key for the hub and every identity of an N-agent
    swarm into `folder`; the names written, hub first. An existing CA in the folder is reused, so
    keys for more agents can be added later without re-issuing the others."""
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_crt, ca_key = folder / "ca.crt", folder / "ca.key"
    if ca_crt.is_file() and ca_key.is_file():
        ca = x509.load_pem_x509_certificate(ca_crt.read_bytes())
        key = serialization.load_pem_private_key(ca_key.read_bytes(), None)
    else:
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "maic swarm CA")])
        ca = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
              .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
              .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
              .sign(key, hashes.SHA256()))
        _write_key(ca_key, key, serialization)
        ca_crt.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    names = [HUB] + identities(agents)
    for name in names:
        leaf = ec.generate_private_key(ec.SECP256R1())
        alt = _alt_names(x509, list(hosts or DEFAULT_HOSTS.split(",")) if name == HUB else []) + [x509.DNSName(name)]
        cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca.subject).public_key(leaf.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
                .sign(key, hashes.SHA256()))
        _write_key(folder / f"{name}.key", leaf, serialization)
        (folder / f"{name}.crt").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return names


def add_command(sub) -> None:
    p = sub.add_parser("keys", help="secure mode: a CA and one key/certificate per process (world, learner, agents, ...)")
    p.add_argument("dir", help="folder to write ca.crt and <name>.crt/.key into (the --tls DIR of the other commands)")
    p.add_argument("--agents", type=int, default=2, help="agents of the swarm: agent-0..agent-(N-1) (default: 2)")
    p.add_argument("--hosts", default=DEFAULT_HOSTS,
                   help=f"comma-separated addresses clients dial the hub at (the hub certificate's names; default: {DEFAULT_HOSTS})")
    p.add_argument("--days", type=int, default=DAYS, help=f"validity in days (default: {DAYS})")
    p.set_defaults(func=cmd_keys)


def cmd_keys(args: argparse.Namespace) -> int:
    from agents.swarm_config import ConfigError

    if args.agents < 1:
        raise ConfigError(f"--agents {args.agents}: must be at least 1")
    if args.days < 1:
        raise ConfigError(f"--days {args.days}: must be at least 1")
    hosts = [h.strip() for h in args.hosts.split(",") if h.strip()]
    if not hosts:
        raise ConfigError(f"--hosts {args.hosts!r}: give at least one address, e.g. {DEFAULT_HOSTS}")
    names = make_keys(args.dir, args.agents, hosts, args.days)
    print(f"maic keys: CA and {len(names)} certificates ({', '.join(names)}) in {args.dir}")
    return 0
