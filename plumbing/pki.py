"""Where a ``teleop-certs`` directory keeps each party's files (standard library only)."""

from __future__ import annotations

import os
from typing import Any

RELAY_NAME = "relay"
#: Common name of the admin's client certificate (plumbing.security.ADMIN).
ADMIN_NAME = "admin"


def cert_path(directory: str, role: str) -> str:
    """Certificate file of ``role`` (``relay``, ``master`` ...) in a teleop-certs directory."""
    return os.path.join(directory, f"{role}.pem")


def key_path(directory: str, role: str) -> str:
    """Private key file of ``role`` in a teleop-certs directory."""
    return os.path.join(directory, f"{role}-key.pem")


def ca_path(directory: str) -> str:
    """CA certificate of a teleop-certs directory."""
    return os.path.join(directory, "ca.pem")


def station_config_path(directory: str, role: str) -> str:
    """Zenoh JSON5 client config of ``role`` (its mTLS settings) in a teleop-certs directory."""
    return os.path.join(directory, f"{role}.json5")


def client_tls(ca: str, cert: str, key: str) -> dict[str, Any]:
    """The ``transport/link/tls`` section of a station: mTLS with its own certificate.

    Args:
        ca: CA certificate path (verifies the relay's certificate).
        cert: The station's certificate path.
        key: The station's private key path.
    """
    return {
        "root_ca_certificate": ca,
        "enable_mtls": True,
        "connect_private_key": key,
        "connect_certificate": cert,
    }
