"""The project talks over the network only on loopback (127.0.0.0/8): checks for user-given addresses."""

from __future__ import annotations

import ipaddress

NETWORK_PREFIXES = ("udpin:", "udpout:", "udp:", "tcpin:", "tcp:", "udpbcast:")
"""pymavlink connection strings that open a socket (anything else is a serial device)."""


def is_loopback(host: str) -> bool:
    """True for a 127.0.0.0/8 or ::1 address or ``localhost`` (an empty host is not: it binds every interface)."""
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def mavlink_url_problem(url: str) -> str | None:
    """Why a pymavlink connection string leaves loopback, or None when it stays on it (or is serial)."""
    for prefix in NETWORK_PREFIXES:
        if url.startswith(prefix):
            host = url[len(prefix):].rpartition(":")[0]
            if prefix == "udpbcast:":
                return "broadcast is not allowed (only 127.0.0.0/8 unicast)"
            if not is_loopback(host):
                return f"{host or 'every interface'} is not a loopback address (only 127.0.0.0/8 is allowed)"
            return None
    return None


def endpoint_problem(endpoint: str) -> str | None:
    """Why a Zenoh endpoint (``tcp/127.0.0.1:7447``) is malformed or leaves loopback, or None."""
    proto, sep, rest = endpoint.partition("/")
    host, colon, port = rest.split("#")[0].split("?")[0].rpartition(":")
    if not sep or not colon or not port.isdigit():
        return f"endpoint {endpoint!r}: expected PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447"
    if proto in ("tcp", "udp", "tls", "quic", "ws") and not is_loopback(host):
        return f"endpoint {endpoint!r}: {host} is not a loopback address (only 127.0.0.0/8 is allowed)"
    return None
