"""The test-wide guard of ``tests/conftest.py`` refuses traffic beyond loopback, and lets loopback through."""

from __future__ import annotations

import socket

import pytest
import requests

from loopback import OutboundTrafficError
from servers import TileServer


@pytest.mark.parametrize("url", ["https://tiles.example/1/2/3.png", "https://api.mapbox.com/v4/x.jpg", "http://93.184.215.14/"])
def test_requests_beyond_loopback_are_refused(url: str) -> None:
    with pytest.raises(OutboundTrafficError, match="never reach beyond loopback"):
        requests.get(url, timeout=1.0)


def test_a_raw_socket_beyond_loopback_is_refused() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s, pytest.raises(OutboundTrafficError):
        s.connect(("10.255.255.1", 80))


def test_loopback_goes_through() -> None:
    with TileServer() as server:
        r = requests.get(f"http://127.0.0.1:{server.port}/does-not-exist", timeout=5.0)
        r2 = requests.get(f"http://localhost:{server.port}/does-not-exist", timeout=5.0)
    assert r.status_code == r2.status_code == 400  # the tile server's answer to a path that is no tile
