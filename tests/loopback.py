"""The loopback-only guard that ``tests/conftest.py`` installs for every test: no test reaches beyond loopback.

Some tests name outside URLs (``https://tiles.example/...``, the Mapbox template) to check how a source
is parsed or built, never to send a request. This guard makes that a checked promise for the test
process: a name lookup of any host but ``localhost``, or a connection to any address but a loopback one
(127.0.0.0/8, ::1) or a Unix socket, fails the test with the host named. (Processes a test starts, such as
a CLI subprocess or a Ray node, are given loopback addresses by the tests themselves.)
"""

from __future__ import annotations

import ipaddress
import socket
from typing import Any

_LOCAL_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost", ""}


class OutboundTrafficError(AssertionError):
    """A test tried to reach beyond loopback."""


def _is_loopback(host: Any) -> bool:
    if isinstance(host, bytes):
        host = host.decode(errors="replace")
    if host is None or str(host).lower() in _LOCAL_NAMES:
        return True
    try:
        return ipaddress.ip_address(str(host).split("%", 1)[0]).is_loopback
    except ValueError:
        return False


def _check_address(sock: socket.socket, address: Any) -> None:
    if sock.family not in (socket.AF_INET, socket.AF_INET6):
        return  # Unix sockets and the like never leave the machine
    host = address[0] if isinstance(address, tuple) else address
    if not _is_loopback(host):
        raise OutboundTrafficError(f"a test tried to connect to {host!r}: tests never reach beyond loopback")


def loopback_only() -> Any:
    """Install the guard; a generator that removes it again when closed."""
    real_getaddrinfo = socket.getaddrinfo
    real_connect = socket.socket.connect
    real_connect_ex = socket.socket.connect_ex

    def getaddrinfo(host: Any, *args: Any, **kwargs: Any) -> Any:
        if not _is_loopback(host):
            raise OutboundTrafficError(f"a test tried to look up {host!r}: tests never reach beyond loopback")
        return real_getaddrinfo(host, *args, **kwargs)

    def connect(self: socket.socket, address: Any) -> Any:
        _check_address(self, address)
        return real_connect(self, address)

    def connect_ex(self: socket.socket, address: Any) -> Any:
        _check_address(self, address)
        return real_connect_ex(self, address)

    socket.getaddrinfo = getaddrinfo  # type: ignore[assignment]
    socket.socket.connect = connect  # type: ignore[method-assign]
    socket.socket.connect_ex = connect_ex  # type: ignore[method-assign]
    try:
        yield
    finally:
        socket.getaddrinfo = real_getaddrinfo  # type: ignore[assignment]
        socket.socket.connect = real_connect  # type: ignore[method-assign]
        socket.socket.connect_ex = real_connect_ex  # type: ignore[method-assign]
