"""Local socket helpers."""
from __future__ import annotations

import socket


def free_port(kind: str = "udp") -> int:
    """A port on 127.0.0.1 that nothing is bound to right now (``kind``: ``udp`` or ``tcp``).

    The port is released before it is returned, so another process may take it first; callers
    that start a server on it retry or fail with the port in their message."""
    if kind not in ("udp", "tcp"):
        raise ValueError(f"free_port: kind must be 'udp' or 'tcp', not {kind!r}")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    return free_port("udp")


def free_tcp_port() -> int:
    return free_port("tcp")
