"""``teleop-certs``: a small PKI for mutual TLS between the stations and the relay.

Creates, in one output directory (``docs/security.md``):

* ``ca.pem`` / ``ca-key.pem``: the teleop certificate authority (EC P-256). The CA key
  signs nothing at run time: keep it off the hosts.
* ``relay.pem`` / ``relay-key.pem``: the relay's server certificate, CN ``relay``, one
  subject alternative name per ``--relay-hosts`` entry (IP address or DNS name); a station
  checks the host of its ``tls/HOST:PORT`` endpoint against these.
* ``ROLE.pem`` / ``ROLE-key.pem`` per ``--stations`` entry: client certificates whose
  common name is the role name. The relay's access control keys on this name
  (:func:`plumbing.security.access_control`): only CN ``master`` may publish commands, only
  CN ``slave`` feedback.
* ``admin.pem`` / ``admin-key.pem`` (unless ``--no-admin``): the client certificate whose
  holder may change a running relay's profiles and scenarios (``teleop-netem set
  --security DIR``); the relay's access control refuses that to every other role.
* ``ROLE.json5``: that station's (or the admin's) zenoh TLS settings (absolute paths into
  the directory), what ``teleop-master/teleop-slave --security DIR`` loads; also usable
  as ``--zenoh-config``.

Private keys are written with mode 0600, the directory is created with 0700. Uses the
``cryptography`` package (imported when the command runs).

Usage::

    teleop-certs --out DIR [--stations master,slave] [--relay-hosts 127.0.0.1,localhost]
                 [--days N] [--force] [--no-admin]

On several hosts, copy the directory to the same absolute path on each (the JSON5 files
name it), then delete from each host the private keys of the other roles and ``ca-key.pem``.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from common.errors import UserError
from plumbing.cliargs import UserErrorParser, guarded
from plumbing.pki import (
    ADMIN_NAME,
    RELAY_NAME,
    ca_path,
    cert_path,
    client_tls,
    key_path,
    station_config_path,
)

CA_NAME = "teleop CA"
PROG = "teleop-certs"
DEFAULT_STATIONS = ("master", "slave")
DEFAULT_RELAY_HOSTS = ("127.0.0.1", "::1", "localhost")
DEFAULT_DAYS = 365
MAX_DAYS = 3650
# Backdating of notBefore, for hosts whose clocks are slightly behind. [s]
BACKDATE_S = 300
_ROLE_RE = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")
_DNS_RE = re.compile(
    r"^(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
    r"(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$"
)


@dataclass(frozen=True)
class PkiFiles:
    """Paths of the files :func:`create_pki` wrote."""

    # CA certificate (the trust root of every party)
    ca_cert: str
    # CA private key (0600; needed only to issue more certificates)
    ca_key: str
    # role name -> (certificate, private key); includes "relay"
    identities: dict[str, tuple[str, str]]


def parse_stations(text: str) -> tuple[str, ...]:
    """Parse ``--stations``: comma-separated unique role names (lower case, ``[a-z0-9_-]``).

    Raises:
        UserError: Empty, malformed, duplicated or reserved (``relay``, ``ca``) names.
    """
    names = tuple(s.strip() for s in text.split(","))
    if not names or any(not n for n in names):
        raise UserError(f"bad --stations {text!r}: expected comma-separated role names")
    for n in names:
        if not _ROLE_RE.match(n):
            raise UserError(
                f"bad station name {n!r}: expected 1-32 characters a-z, 0-9, '_' or '-', "
                "starting with a letter"
            )
        if n in (RELAY_NAME, "ca"):
            raise UserError(f"bad station name {n!r}: reserved")
        if n == ADMIN_NAME:
            raise UserError(
                f"bad station name {n!r}: reserved for the admin certificate, which "
                "teleop-certs creates anyway (unless --no-admin)"
            )
    if len(set(names)) != len(names):
        raise UserError(f"bad --stations {text!r}: duplicate name")
    return names


def parse_relay_hosts(text: str) -> tuple[str, ...]:
    """Parse ``--relay-hosts``: comma-separated IP addresses or DNS names.

    Raises:
        UserError: Empty or malformed entries.
    """
    hosts = tuple(h.strip() for h in text.split(","))
    if not hosts or any(not h for h in hosts):
        raise UserError(f"bad --relay-hosts {text!r}: expected comma-separated hosts")
    for h in hosts:
        try:
            ipaddress.ip_address(h.strip("[]"))
        except ValueError:
            if not _DNS_RE.match(h):
                raise UserError(f"bad relay host {h!r}: not an IP address or DNS name") from None
    if len(set(hosts)) != len(hosts):
        raise UserError(f"bad --relay-hosts {text!r}: duplicate host")
    return hosts


def _write(path: str, data: bytes, mode: int) -> None:
    """Write ``data`` with permission ``mode`` (set before any byte is written)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)  # O_CREAT's mode is masked by the umask and ignored if it existed
        os.write(fd, data)
    finally:
        os.close(fd)


def create_pki(
    out: str,
    stations: Sequence[str] = DEFAULT_STATIONS,
    relay_hosts: Sequence[str] = DEFAULT_RELAY_HOSTS,
    days: int = DEFAULT_DAYS,
    *,
    force: bool = False,
    ca_name: str | None = None,
    admin: bool = True,
) -> PkiFiles:
    """Create the CA, the relay's server certificate and one client certificate per station.

    Also the ``admin`` client certificate (the role that may change the relay's profiles),
    unless ``admin`` is False.

    Args:
        out: Output directory (created with mode 0700 if missing).
        stations: Role names; each gets a client certificate with that common name.
        relay_hosts: Subject alternative names of the relay certificate (IPs or DNS names).
        days: Validity of every certificate. [days]
        force: Replace an existing CA in ``out``.
        ca_name: Common name of the CA; default ``teleop CA <random hex>``, unique so that
            no other CA's certificates are checked against this one's key.
        admin: Also create the ``admin`` certificate.

    Returns:
        The written paths.

    Raises:
        UserError: Bad arguments, an existing CA without ``force``, missing ``cryptography``.
    """
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise UserError(
            "teleop-certs needs the 'cryptography' package (pip install cryptography)"
        ) from None
    if not (isinstance(days, int) and 1 <= days <= MAX_DAYS):
        raise UserError(f"bad --days {days!r}: expected an integer in 1..{MAX_DAYS}")
    parse_stations(",".join(stations))
    parse_relay_hosts(",".join(relay_hosts))
    if os.path.exists(out) and not os.path.isdir(out):
        raise UserError(f"--out {out!r} exists and is not a directory")
    if os.path.exists(ca_path(out)) and not force:
        raise UserError(f"{out!r} already holds a CA (ca.pem); use --force to replace it")
    os.makedirs(out, mode=0o700, exist_ok=True)

    now = datetime.datetime.now(datetime.UTC)
    not_before = now - datetime.timedelta(seconds=BACKDATE_S)
    not_after = now + datetime.timedelta(days=days)

    def new_key() -> Any:
        return ec.generate_private_key(ec.SECP256R1())

    def pem_key(key: Any) -> bytes:
        return key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )

    def name(cn: str) -> x509.Name:
        return x509.Name(
            [
                x509.NameAttribute(NameOID.ORGANIZATION_NAME, "teleop"),
                x509.NameAttribute(NameOID.COMMON_NAME, cn),
            ]
        )

    def builder(subject: x509.Name, issuer: x509.Name, public_key: Any) -> x509.CertificateBuilder:
        return (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(issuer)
            .public_key(public_key)
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before)
            .not_valid_after(not_after)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public_key), critical=False)
        )

    ca_key = new_key()
    ca_name = name(ca_name or f"{CA_NAME} {secrets.token_hex(4)}")
    ca_cert = (
        builder(ca_name, ca_name, ca_key.public_key())
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    leaf_usage = x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=False,
        crl_sign=False,
        encipher_only=False,
        decipher_only=False,
    )

    def leaf(cn: str, eku: Any, sans: list[x509.GeneralName]) -> tuple[bytes, bytes]:
        key = new_key()
        b = (
            builder(name(cn), ca_name, key.public_key())
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(leaf_usage, critical=True)
            .add_extension(x509.ExtendedKeyUsage([eku]), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                critical=False,
            )
        )
        if sans:
            b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        return cert.public_bytes(serialization.Encoding.PEM), pem_key(key)

    relay_sans: list[x509.GeneralName] = []
    for h in relay_hosts:
        try:
            relay_sans.append(x509.IPAddress(ipaddress.ip_address(h.strip("[]"))))
        except ValueError:
            relay_sans.append(x509.DNSName(h))
    issued = {RELAY_NAME: leaf(RELAY_NAME, ExtendedKeyUsageOID.SERVER_AUTH, relay_sans)}
    for role in (*stations, ADMIN_NAME) if admin else stations:
        issued[role] = leaf(role, ExtendedKeyUsageOID.CLIENT_AUTH, [])

    _write(key_path(out, "ca"), pem_key(ca_key), 0o600)
    _write(ca_path(out), ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    identities = {}
    top = os.path.abspath(out)
    for role, (cert_pem, key_pem) in issued.items():
        _write(key_path(out, role), key_pem, 0o600)
        _write(cert_path(out, role), cert_pem, 0o644)
        identities[role] = (cert_path(out, role), key_path(out, role))
        if role != RELAY_NAME:
            tls = client_tls(ca_path(top), cert_path(top, role), key_path(top, role))
            text = json.dumps({"transport": {"link": {"tls": tls}}}, indent=2) + "\n"
            _write(station_config_path(out, role), text.encode(), 0o644)
    return PkiFiles(ca_cert=ca_path(out), ca_key=key_path(out, "ca"), identities=identities)


def build_parser() -> argparse.ArgumentParser:
    """Parser of ``teleop-certs``."""
    p = UserErrorParser(
        prog="teleop-certs",
        description="Create a CA, the relay's TLS certificate and one client certificate "
        "per station (CN = role) for teleop's mutual TLS.",
    )
    p.add_argument("--out", required=True, help="output directory (created, mode 0700)")
    p.add_argument(
        "--stations",
        default=",".join(DEFAULT_STATIONS),
        help="comma-separated station roles, one client certificate each (default %(default)s)",
    )
    p.add_argument(
        "--relay-hosts",
        default=",".join(DEFAULT_RELAY_HOSTS),
        help="comma-separated IPs / DNS names the relay is reached at (default %(default)s)",
    )
    p.add_argument(
        "--days", default=str(DEFAULT_DAYS), help="validity [days] (default %(default)s)"
    )
    p.add_argument("--force", action="store_true", help="replace an existing CA in --out")
    p.add_argument(
        "--no-admin",
        dest="admin",
        action="store_false",
        help="no admin certificate (by default one is created: the role that may change a "
        "running relay's profiles with teleop-netem set --security DIR)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-certs``.

    Args:
        argv: Arguments without the program name (default ``sys.argv[1:]``).

    Returns:
        Exit status: 0 ok, 1 runtime failure (I/O), 2 bad input.
    """

    def body() -> int:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
        try:
            days = int(args.days)
        except ValueError:
            raise UserError(f"bad --days {args.days!r}: expected an integer") from None
        files = create_pki(
            args.out,
            parse_stations(args.stations),
            parse_relay_hosts(args.relay_hosts),
            days,
            force=args.force,
            admin=args.admin,
        )
        roles = ", ".join(files.identities)
        print(f"{PROG}: wrote CA and certificates for {roles} to {args.out}")
        return 0

    return guarded(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
