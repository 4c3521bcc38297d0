"""Mutual TLS and access control for the relay and the stations (zenoh config pieces).

Secure mode (``--security DIR``, a ``teleop-certs`` (:mod:`tools.certs`) output directory):

* the relay listens on ``tls/HOST:PORT`` with its server certificate, ``enable_mtls`` and
  the teleop CA as root for the *clients'* certificates, so a client without a certificate
  of that CA cannot open a session;
* every station connects with ``tls/HOST:PORT``, its own certificate (CN = role) and the
  CA, and checks the relay's name against the relay certificate's SANs;
* the relay's access control (:func:`access_control`) denies by default and allows, per
  certificate common name, exactly the traffic of that role: ``master`` may put on
  ``teleop/*/m2s/sent``, subscribe ``teleop/*/s2m/delivered`` and declare its liveliness
  token ``teleop/*/@live/master``; ``slave`` the mirror image; ``admin`` may query the
  relay's admin key :data:`ADMIN_KEY` and receive its replies (``teleop-netem set``), and
  only ``admin`` may. Any other valid certificate (e.g. an observer) connects and gets
  nothing.

Key names were checked against zenoh 1.10.2 (``docs/security.md``). Zenoh denials are
silent (no error to the sender); the relay's own in-process subscribers and publishers are
not subject to the ACL (``tests/test_security.py``).

Insecure mode (plain ``tcp/``) stays the loopback default; the relay and the stations then
print :data:`INSECURE_WARNING` at start-up.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from common.errors import UserError
from plumbing.pki import ADMIN_NAME, RELAY_NAME, ca_path, cert_path, key_path, station_config_path

INSECURE_WARNING = "insecure: plain tcp, no authentication"
MASTER = "master"
SLAVE = "slave"
#: The role that may change a running relay's profiles (``teleop-netem set``).
ADMIN = ADMIN_NAME
#: The relay's admin queryable: profile and scenario changes, status (``docs/relay.md``).
ADMIN_KEY = "teleop/@netem/profile"
# Role -> (direction it publishes, direction it receives).
_ROLE_DIRECTIONS = {MASTER: ("m2s", "s2m"), SLAVE: ("s2m", "m2s")}


@dataclass(frozen=True)
class Identity:
    """One party's TLS files from a teleop-certs directory."""

    # role name = certificate common name ("relay", "master", "slave" ...)
    role: str
    # CA certificate (root of trust for the peer's certificate)
    ca: str
    # own certificate (PEM)
    cert: str
    # own private key (PEM, mode 0600)
    key: str


def load_identity(directory: str, role: str) -> Identity:
    """The files of ``role`` in a teleop-certs directory, checked to exist and be private.

    Args:
        directory: Output directory of ``teleop-certs``.
        role: ``relay``, ``master``, ``slave`` or another station name.

    Raises:
        UserError: A file is missing, or the key is readable by group or others.
    """
    ident = Identity(
        role=role,
        ca=os.path.abspath(ca_path(directory)),
        cert=os.path.abspath(cert_path(directory, role)),
        key=os.path.abspath(key_path(directory, role)),
    )
    for what, path in (("CA certificate", ident.ca), ("certificate", ident.cert)):
        if not os.path.isfile(path):
            raise UserError(f"--security {directory!r}: no {what} {path} (run teleop-certs)")
    try:
        mode = os.stat(ident.key).st_mode
    except OSError:
        raise UserError(f"--security {directory!r}: no private key {ident.key}") from None
    if mode & 0o077:
        raise UserError(f"private key {ident.key} is accessible by others (chmod 600 it)")
    return ident


def is_tls(endpoint: str) -> bool:
    """Whether a zenoh endpoint uses TLS (``tls/`` or ``quic/``)."""
    return endpoint.startswith(("tls/", "quic/"))


def access_control(pairs: Sequence[str] = ()) -> dict[str, Any]:
    """The relay's ``access_control`` block: default deny, per-role allow rules.

    A subject is the certificate common name (``cert_common_names``). Rules are per flow:
    *ingress* is what the router accepts from the subject, *egress* what it forwards to it
    (without the egress ``declare_subscriber`` rule a publisher never learns that the relay
    subscribes, and sends nothing).

    Args:
        pairs: Station pairs to allow; empty = any pair (``*``).

    Returns:
        JSON-able dict for ``conf.insert_json5("access_control", json.dumps(...))``.
    """
    chunks = list(pairs) or ["*"]

    def k(suffix: str) -> list[str]:
        return [f"teleop/{p}/{suffix}" for p in chunks]

    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: str, messages: list[str], key_exprs: list[str]) -> str:
        rules.append(
            {
                "id": rid,
                "permission": "allow",
                "flows": [flow],
                "messages": messages,
                "key_exprs": key_exprs,
            }
        )
        return rid

    for role, (out, inn) in _ROLE_DIRECTIONS.items():
        peer = SLAVE if role == MASTER else MASTER
        ids = [
            # publish own stream to the relay; learn that the relay subscribes to it
            rule(f"{role}_put_in", "ingress", ["put"], k(f"{out}/sent")),
            rule(f"{role}_sent_sub_out", "egress", ["declare_subscriber"], k(f"{out}/sent")),
            # subscribe to the peer's delivered stream; receive it
            rule(f"{role}_sub_in", "ingress", ["declare_subscriber"], k(f"{inn}/delivered")),
            rule(f"{role}_put_out", "egress", ["put"], k(f"{inn}/delivered")),
            # own liveliness token; watch the peer's token (history=True needs no query rule)
            rule(f"{role}_token_in", "ingress", ["liveliness_token"], k(f"@live/{role}")),
            rule(
                f"{role}_live_sub_in",
                "ingress",
                ["declare_liveliness_subscriber"],
                k(f"@live/{peer}"),
            ),
            rule(f"{role}_live_out", "egress", ["liveliness_token"], k(f"@live/{peer}")),
        ]
        policies.append({"rules": ids, "subjects": [role]})
    # The admin queries the relay's queryable and receives its reply; the put path of the
    # admin key (insecure mode's acknowledged puts) stays closed.
    ids = [
        rule(f"{ADMIN}_query_in", "ingress", ["query"], [ADMIN_KEY]),
        rule(f"{ADMIN}_reply_out", "egress", ["reply"], [ADMIN_KEY]),
    ]
    policies.append({"rules": ids, "subjects": [ADMIN]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": r, "cert_common_names": [r]} for r in (*_ROLE_DIRECTIONS, ADMIN)],
        "policies": policies,
    }


def apply_relay_security(
    conf: zenoh.Config, ident: Identity, *, pairs: Sequence[str] = (), acl: bool = True
) -> None:
    """Merge mTLS (server side) and the access control into a router config.

    Args:
        conf: Config built by :func:`plumbing.zenoh_io.zenoh_config` (listen ``tls/``).
        ident: The relay's identity (:func:`load_identity` with role ``relay``).
        pairs: Pairs the ACL allows; empty = any.
        acl: Install :func:`access_control` (tests switch it off to compare).
    """
    tls = {
        "root_ca_certificate": ident.ca,
        "listen_private_key": ident.key,
        "listen_certificate": ident.cert,
        "enable_mtls": True,
    }
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    if acl:
        conf.insert_json5("access_control", json.dumps(access_control(pairs)))


def has_client_certificate(conf: zenoh.Config) -> bool:
    """Whether a config carries a client certificate (from ``--security`` or a JSON5 file)."""
    try:
        tls = json.loads(conf.get_json("transport/link/tls"))
    except (zenoh.ZError, ValueError):
        return False
    return bool(tls.get("connect_certificate") or tls.get("connect_certificate_base64"))


__all__ = [
    "ADMIN",
    "ADMIN_KEY",
    "INSECURE_WARNING",
    "RELAY_NAME",
    "Identity",
    "access_control",
    "apply_relay_security",
    "has_client_certificate",
    "is_tls",
    "load_identity",
    "station_config_path",
]
