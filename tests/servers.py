"""Loopback servers for the fetch tests: an XYZ tile server and an Overpass-compatible server.

Both are ``http.server`` in a daemon thread on 127.0.0.1 only, port 0 (the OS picks), with fault injection:
``server.faults[key]`` is a list of faults served (and consumed) in order before the normal answer,
``server.always[key]`` a fault served on every request. Faults:

- ``"429"`` (with ``Retry-After: server.retry_after``), ``"500"``, ``"502"``, ``"503"``, ``"504"``,
  ``"401"``, ``"403"``, ``"404"``;
- ``"stall"``: no answer for ``server.stall_s``, then the normal one;
- ``"drip"``: headers at once (with the true Content-Length), then the body one byte every
  ``server.drip_s`` seconds; ``"drip_head"``: the status line and headers themselves dripped that way;
- ``"truncate"``: half the body, then the connection is closed;
- ``"oversize"``: a 200 declaring ``server.oversize_bytes`` (Content-Length) and streaming zeros;
  ``"oversize_nolength"``: the same without Content-Length (the body ends when the connection closes);
- ``"bomb"``: a 200 whose body is :func:`bomb_png` (a ~110 KB PNG declaring 30,000 x 30,000 px);
- ``"notimage"``: an HTML body with status 200;
- ``"remark"`` (Overpass): 200 with a runtime-error remark.

Bounded: a server answers at most ``max_requests`` requests (then 503 and the connection closed), and
shuts itself down ``lifetime_s`` seconds after it started; stalls, drips and streams stop when it closes
(and a drip or stream after ``slow_max_s``). ``server.log`` records every request as (path, query dict,
monotonic time).
"""

from __future__ import annotations

import contextlib
import functools
import threading
import time
import urllib.parse
import zlib
from collections import defaultdict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Callable
from xml.sax.saxutils import quoteattr

import cv2
import numpy as np

__all__ = ["TileServer", "OverpassServer", "coord_tile_png", "decode_coord_image", "load_highways", "bomb_png"]


# ------------------------------------------------------------------------------------ test imagery


def coord_tile_png(z: int, x: int, y: int, tile_size_px: int) -> bytes:
    """A lossless PNG tile whose every pixel encodes its global pixel (gx, gy) modulo 4096, 12 bits each.

    R = gx & 0xFF, G = (gx >> 8 & 0xF) | (gy & 0xF) << 4, B = gy >> 4 & 0xFF (RGB order).
    """
    gx = (np.arange(tile_size_px, dtype=np.int64) + x * tile_size_px) % 4096
    gy = (np.arange(tile_size_px, dtype=np.int64) + y * tile_size_px) % 4096
    gxx, gyy = np.meshgrid(gx, gy)
    r = gxx & 0xFF
    g = ((gxx >> 8) & 0xF) | ((gyy & 0xF) << 4)
    b = (gyy >> 4) & 0xFF
    bgr = np.stack([b, g, r], axis=-1).astype(np.uint8)
    ok, buf = cv2.imencode(".png", bgr)
    assert ok
    return buf.tobytes()


@functools.lru_cache(maxsize=4)
def bomb_png(side_px: int = 30_000) -> bytes:
    """A decompression bomb: a valid 1-bit palette PNG of ``side_px`` x ``side_px`` black pixels.

    30,000 px: about 110 KB on disk, 2.7 GB once decoded to 8-bit BGR (what ``cv2.imdecode`` makes).
    Built row by row with zlib (never holds the raw image); about 0.3 s, cached.
    """
    import struct

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", side_px, side_px, 1, 3, 0, 0, 0)  # 1 bit, palette
    row = b"\x00" * (1 + (side_px + 7) // 8)  # filter byte 0 + packed pixels
    comp = zlib.compressobj(9)
    parts = []
    block = row * 1000
    for start in range(0, side_px, 1000):
        parts.append(comp.compress(block if side_px - start >= 1000 else row * (side_px - start)))
    parts.append(comp.flush())
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"PLTE", b"\x00\x00\x00\xff\xff\xff")
            + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b""))


def decode_coord_image(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`coord_tile_png` on an RGB array: (gx mod 4096, gy mod 4096) per pixel."""
    r = rgb[..., 0].astype(np.int64)
    g = rgb[..., 1].astype(np.int64)
    b = rgb[..., 2].astype(np.int64)
    return r | ((g & 0xF) << 8), (g >> 4) | (b << 4)


# ------------------------------------------------------------------------------------------- servers


class _Base:
    def __init__(self, max_requests: int = 5_000, lifetime_s: float = 300.0) -> None:
        self.faults: dict[object, list[str]] = defaultdict(list)
        self.always: dict[object, str] = {}
        self.log: list[tuple[str, dict[str, str], float]] = []
        self.retry_after = "1"
        self.stall_s = 2.0
        self.drip_s = 1.5  # seconds between two bytes of a "drip"
        self.slow_max_s = 60.0  # a drip or an oversize stream gives up after this long
        self.oversize_bytes = 400 * 1024 * 1024
        self.delay_s = 0.0  # added to every normal answer (to observe concurrency)
        self.max_requests = max_requests
        self.lifetime_s = lifetime_s
        self.requests = 0
        self.bytes_sent = 0  # body bytes written by "oversize" streams
        self.in_flight = 0
        self.max_in_flight = 0
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._closed = False
        self._timer = threading.Timer(lifetime_s, self.close)
        self._timer.daemon = True
        owner = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: object) -> None:  # keep test output quiet
                pass

            def do_GET(self) -> None:
                owner._track(self, b"")

            def do_POST(self) -> None:
                n = int(self.headers.get("Content-Length") or 0)
                owner._track(self, self.rfile.read(n))

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        self._thread.start()
        self._timer.start()  # stops by itself, whatever the test does
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._closing.set()
        self._timer.cancel()
        self.httpd.shutdown()
        self.httpd.server_close()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=5)

    def requests_for(self, fragment: str) -> int:
        """How many requests had ``fragment`` in their path."""
        with self._lock:
            return sum(1 for p, _, _ in self.log if fragment in p)

    def _next_fault(self, key: object) -> str | None:
        with self._lock:
            if key in self.always:
                return self.always[key]
            queue = self.faults.get(key)
            if queue:
                return queue.pop(0)
        return None

    @staticmethod
    def _send(h: BaseHTTPRequestHandler, status: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
        h.send_response(status)
        h.send_header("Content-Type", ctype)
        h.send_header("Content-Length", str(len(body)))
        for k, v in (extra or {}).items():
            h.send_header(k, v)
        h.end_headers()
        h.wfile.write(body)

    def _fault(self, h: BaseHTTPRequestHandler, fault: str, good: Callable[[], bytes], ctype: str) -> None:
        if fault == "429":
            self._send(h, 429, b"slow down", "text/plain", {"Retry-After": self.retry_after})
        elif fault in ("500", "502", "503", "504", "401", "403", "404"):
            self._send(h, int(fault), f"error {fault}".encode(), "text/plain")
        elif fault == "stall":
            self._closing.wait(self.stall_s)
            try:
                self._send(h, 200, good(), ctype)
            except OSError:
                pass
        elif fault == "truncate":
            body = good()
            h.send_response(200)
            h.send_header("Content-Type", ctype)
            h.send_header("Content-Length", str(len(body)))
            h.send_header("Connection", "close")
            h.end_headers()
            h.wfile.write(body[: len(body) // 2])
            h.wfile.flush()
            h.close_connection = True
        elif fault == "drip":
            body = good()
            h.send_response(200)
            h.send_header("Content-Type", ctype)
            h.send_header("Content-Length", str(len(body)))
            h.end_headers()
            h.wfile.flush()
            self._drip(h, body)
        elif fault == "drip_head":
            body = good()
            head = (f"HTTP/1.1 200 OK\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n\r\n").encode()
            if self._drip(h, head):
                with contextlib.suppress(OSError):
                    h.wfile.write(body)
            h.close_connection = True
        elif fault in ("oversize", "oversize_nolength"):
            h.send_response(200)
            h.send_header("Content-Type", ctype)
            if fault == "oversize":
                h.send_header("Content-Length", str(self.oversize_bytes))
            else:
                h.send_header("Connection", "close")
            h.end_headers()
            block = b"\x00" * 65536
            left, t_end = self.oversize_bytes, time.monotonic() + self.slow_max_s
            try:
                while left > 0 and not self._closing.is_set() and time.monotonic() < t_end:
                    n = min(left, len(block))
                    h.wfile.write(block[:n])
                    left -= n
                    with self._lock:
                        self.bytes_sent += n
            except OSError:  # the client hung up: what a capped reader does
                pass
            h.close_connection = True
        elif fault == "bomb":
            self._send(h, 200, bomb_png(), "image/png")
        elif fault == "notimage":
            self._send(h, 200, b"<html><body>Service temporarily unavailable</body></html>", "text/html")
        elif fault == "remark":
            body = (
                b"<?xml version='1.0' encoding='UTF-8'?>\n<osm version=\"0.6\">\n<remark> runtime error: Query "
                b"timed out in \"query\" at line 1 after 180 seconds. </remark>\n</osm>\n"
            )
            self._send(h, 200, body, "application/osm3s+xml")
        else:  # pragma: no cover - a typo in a test
            raise ValueError(f"unknown fault {fault!r}")

    def _drip(self, h: BaseHTTPRequestHandler, data: bytes) -> bool:
        """Write ``data`` one byte every ``drip_s``; False if cut short (closing, client gone, time up)."""
        t_end = time.monotonic() + self.slow_max_s
        try:
            for i in range(len(data)):
                if self._closing.wait(self.drip_s if i else 0.0) or time.monotonic() > t_end:
                    h.close_connection = True
                    return False
                h.wfile.write(data[i : i + 1])
                h.wfile.flush()
        except OSError:
            h.close_connection = True
            return False
        return True

    def _track(self, h: BaseHTTPRequestHandler, body: bytes) -> None:
        with self._lock:
            self.requests += 1
            over = self.requests > self.max_requests
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
        try:
            if over:  # the budget is spent: refuse, whatever the test asked for
                h.close_connection = True
                self._send(h, 503, b"test server request budget exhausted", "text/plain", {"Connection": "close"})
                return
            self._handle(h, body)
        finally:
            with self._lock:
                self.in_flight -= 1

    def _handle(self, h: BaseHTTPRequestHandler, body: bytes) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class TileServer(_Base):
    """Serves ``/{z}/{x}/{y}{scale}.png`` tiles made by ``make_tile(z, x, y, tile_size_px)``.

    ``scale`` "@2x" means 512 px tiles, none 256 px. If ``token`` is set, a request without
    ``access_token=<token>`` gets 401. Fault keys: (z, x, y) tuples, or "*" for every tile. ``no_coverage``:
    tiles answered 404.
    """

    def __init__(
        self,
        make_tile: Callable[[int, int, int, int], bytes] = coord_tile_png,
        token: str | None = None,
        max_requests: int = 5_000,
        lifetime_s: float = 300.0,
    ):
        super().__init__(max_requests=max_requests, lifetime_s=lifetime_s)
        self.make_tile = make_tile
        self.token = token
        self.no_coverage: set[tuple[int, int, int]] = set()

    def template(self, with_token: bool = False) -> str:
        """The URL template of this server for ``[satellite] tiles``."""
        q = "?access_token={token}" if with_token else ""
        return f"{self.base_url}/{{z}}/{{x}}/{{y}}{{scale}}.png{q}"

    def _handle(self, h: BaseHTTPRequestHandler, body: bytes) -> None:
        parts = urllib.parse.urlsplit(h.path)
        query = dict(urllib.parse.parse_qsl(parts.query))
        with self._lock:
            self.log.append((parts.path, query, time.monotonic()))
        segs = parts.path.strip("/").split("/")
        try:
            z, x = int(segs[0]), int(segs[1])
            ystr = segs[2].split(".")[0]
            size = 512 if ystr.endswith("@2x") else 256
            y = int(ystr.replace("@2x", ""))
        except (IndexError, ValueError):
            self._send(h, 400, b"bad tile path", "text/plain")
            return
        key = (z, x, y)
        fault = self._next_fault(key) or self._next_fault("*")
        good = lambda: self.make_tile(z, x, y, size)  # noqa: E731
        if fault is None and self.token is not None and query.get("access_token") != self.token:
            fault = "401"
        if fault is None and key in self.no_coverage:
            fault = "404"
        if fault is not None:
            self._fault(h, fault, good, "image/png")
            return
        if self.delay_s:
            self._closing.wait(self.delay_s)
        self._send(h, 200, good(), "image/png")


# ----------------------------------------------------------------------------------------- overpass

_HIGHWAYS: dict[str, tuple] = {}


def load_highways(pbf: Path) -> tuple[dict[int, tuple[float, float]], dict[int, dict[str, str]], list[tuple[int, list[int], dict[str, str]]]]:
    """(node locations, tags of tagged nodes, highway ways (id, node ids, tags)) of an extract (cached)."""
    import osmium

    key = str(Path(pbf).resolve())
    if key in _HIGHWAYS:
        return _HIGHWAYS[key]
    node_tags: dict[int, dict[str, str]] = {}
    locs: dict[int, tuple[float, float]] = {}
    ways: list[tuple[int, list[int], dict[str, str]]] = []
    for obj in osmium.FileProcessor(str(pbf)).with_locations():
        if obj.is_node():
            if len(obj.tags):
                node_tags[obj.id] = {t.k: t.v for t in obj.tags}
        elif obj.is_way() and "highway" in obj.tags:
            refs = []
            for n in obj.nodes:
                if n.location.valid():
                    locs[n.ref] = (n.location.lon, n.location.lat)
                    refs.append(n.ref)
            if len(refs) >= 2:
                ways.append((obj.id, refs, {t.k: t.v for t in obj.tags}))
    _HIGHWAYS[key] = (locs, node_tags, ways)
    return _HIGHWAYS[key]


class OverpassServer(_Base):
    """An Overpass-compatible ``/api/interpreter`` answering from a local extract.

    It understands the one query priorkit sends (``way[highway](s,w,n,e);>;``) and answers, as OSM XML,
    every highway way with at least one node in the bbox plus all of those ways' nodes. Fault key:
    "*" (every request) or the bbox tuple (s, w, n, e) as floats.
    """

    def __init__(self, pbf: Path):
        super().__init__()
        self.locs, self.node_tags, self.ways = load_highways(pbf)

    @property
    def endpoint(self) -> str:
        return f"{self.base_url}/api/interpreter"

    def answer(self, s: float, w: float, n: float, e: float) -> bytes:
        """The XML answer for a bbox."""
        chosen = []
        need: set[int] = set()
        for wid, refs, tags in self.ways:
            if any(w <= self.locs[r][0] <= e and s <= self.locs[r][1] <= n for r in refs):
                chosen.append((wid, refs, tags))
                need.update(refs)
        out = ["<?xml version=\"1.0\" encoding=\"UTF-8\"?>", '<osm version="0.6" generator="priorkit test overpass">',
               '<note>The data included in this document is from www.openstreetmap.org.</note>']
        for nid in sorted(need):
            lon, lat = self.locs[nid]
            tags = self.node_tags.get(nid)
            if tags:
                out.append(f'  <node id="{nid}" lat="{lat:.7f}" lon="{lon:.7f}">')
                out.extend(f"    <tag k={quoteattr(k)} v={quoteattr(v)}/>" for k, v in tags.items())
                out.append("  </node>")
            else:
                out.append(f'  <node id="{nid}" lat="{lat:.7f}" lon="{lon:.7f}"/>')
        for wid, refs, tags in sorted(chosen):
            out.append(f'  <way id="{wid}">')
            out.extend(f'    <nd ref="{r}"/>' for r in refs)
            out.extend(f"    <tag k={quoteattr(k)} v={quoteattr(v)}/>" for k, v in tags.items())
            out.append("  </way>")
        out.append("</osm>")
        return ("\n".join(out) + "\n").encode("utf-8")

    def _handle(self, h: BaseHTTPRequestHandler, body: bytes) -> None:
        parts = urllib.parse.urlsplit(h.path)
        form = dict(urllib.parse.parse_qsl(body.decode("utf-8"))) if body else dict(urllib.parse.parse_qsl(parts.query))
        with self._lock:
            self.log.append((parts.path, form, time.monotonic()))
        import re

        m = re.search(r"way\[highway\]\(([-\d.]+),([-\d.]+),([-\d.]+),([-\d.]+)\);>;", form.get("data", ""))
        if parts.path != "/api/interpreter" or m is None:
            self._send(h, 400, b"Error: line 1: parse error: unknown query", "text/plain")
            return
        s, w, n, e = (float(v) for v in m.groups())
        fault = self._next_fault((s, w, n, e)) or self._next_fault("*")
        good = lambda: self.answer(s, w, n, e)  # noqa: E731
        if fault is not None:
            self._fault(h, fault, good, "application/osm3s+xml")
            return
        self._send(h, 200, good(), "application/osm3s+xml")
