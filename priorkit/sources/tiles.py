"""Raster tile sources behind one small protocol, and the on-disk tile cache.

Sources (``[satellite] tiles``):

- a preset: ``mapbox-satellite`` (Mapbox Raster Tiles API, tileset ``mapbox.satellite``, needs an access
  token) or ``esri-world-imagery`` (Esri World Imagery, 256 px tiles);
- any XYZ URL template with ``{z}``, ``{x}``, ``{y}``, optional ``{scale}`` (``@2x`` for 512 px tiles)
  and optional ``{token}`` (the access token, filled in at request time and never stored);
- ``mbtiles:PATH``: an MBTiles file (sqlite3, TMS rows: ``row = 2^z - 1 - y``);
- ``dir:PATH``: a folder of ``z/x/y.ext`` files.

HTTP sources are only read through :class:`TileCache` outside ``priorkit fetch``; local sources are read
directly. The cache is keyed by request identity (provider, tileset, z/x/y, scale, format), never by the
token::

    CACHE/tiles/<provider>/<tileset>/<z>/<x>/<y><scale>.<format>          tile bytes as served
    CACHE/tiles/<provider>/<tileset>/<z>/<x>/<y><scale>.<format>.sha256   sha256 (hex) of those bytes
    CACHE/tiles/<provider>/<tileset>/<z>/<x>/<y><scale>.<format>.404      the server has no tile there (JSON:
                                                                          status, redacted URL, UTC date)

Every file is written to a temporary name (``.<name>.<random>.part``) and renamed; the ``.sha256`` file is
written last, so an entry without it is incomplete and is fetched again. ``.part`` files left by a killed
fetch are removed by the next fetch (:meth:`TileCache.remove_partial`, under the cache's fetch lock).

Hostile tiles: a tile's pixel size is read from its header (PNG ``IHDR``, JPEG ``SOF``, WebP ``VP8``/
``VP8L``/``VP8X``; :func:`tile_image_size`) before anything is decoded, and a tile that is not the expected
size is rejected, so a 100 KB PNG declaring 30,000 x 30,000 px never allocates its 2.7 GB. HTTP bodies are
streamed with a byte cap (``[satellite] max_tile_bytes``) and every request has a total deadline
(``[satellite] timeout_s``), not only a per-read timeout.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import email.utils
import hashlib
import io
import json
import logging
import os
import re
import socket
import sqlite3
import struct
import tempfile
import threading
import time
import urllib.parse
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Protocol, runtime_checkable

import cv2
import numpy as np
import requests
import urllib3.connection
import urllib3.connectionpool
import urllib3.exceptions
from requests.adapters import HTTPAdapter

from priorkit.errors import AuthError, CacheError, ConfigError, FetchError

__all__ = [
    "PRESETS",
    "TileSpec",
    "TileSource",
    "HttpTileSource",
    "MBTilesSource",
    "DirTileSource",
    "TileCache",
    "TransientTileError",
    "RejectedTileError",
    "NotAnImageError",
    "TileSizeError",
    "TileTooLargeError",
    "DEFAULT_MAX_TILE_BYTES",
    "tile_image_size",
    "check_tile_header",
    "NOT_FOUND",
    "MISSING",
    "parse_tile_source",
    "open_tile_source",
    "open_tile_reader",
    "decode_tile",
    "redact",
    "secret_registered",
    "url_host",
    "user_agent",
]

log = logging.getLogger(__name__)

#: lookup() result: the source (or the cache's record of it) has no tile at this address.
NOT_FOUND = "no imagery coverage"
#: lookup() result: an HTTP source's tile is not in the cache (run ``priorkit fetch``).
MISSING = "tile not cached"

_TOKEN_MASK = "REDACTED"


@dataclass(frozen=True)
class _Preset:
    template: str
    provider: str
    tileset: str
    fmt: str
    attribution: str
    terms_url: str
    tile_sizes: tuple[int, ...]


PRESETS: dict[str, _Preset] = {
    "mapbox-satellite": _Preset(
        template="https://api.mapbox.com/v4/mapbox.satellite/{z}/{x}/{y}{scale}.jpg?access_token={token}",
        provider="mapbox",
        tileset="mapbox.satellite",
        fmt="jpg",
        attribution="© Mapbox © OpenStreetMap © Maxar",
        terms_url="https://www.mapbox.com/legal/tos",
        tile_sizes=(256, 512),
    ),
    "esri-world-imagery": _Preset(
        template="https://server.arcgisonline.com/ArcGIS/rest/services/World_Imagery/MapServer/tile/{z}/{y}/{x}",
        provider="esri",
        tileset="World_Imagery",
        fmt="jpg",
        attribution="Source: Esri, Maxar, Earthstar Geographics, and the GIS User Community",
        terms_url="https://www.esri.com/en-us/legal/terms/full-master-agreement",
        tile_sizes=(256,),
    ),
}


@dataclass(frozen=True)
class TileSpec:
    """What ``[satellite] tiles`` names, resolved: never holds a token.

    ``kind``: "http" | "mbtiles" | "dir". ``template``: the URL template (http; ``{token}`` left as a
    placeholder) or the file/folder path. ``scale``: "@2x" for 512 px tiles on a template with
    ``{scale}``, else "". ``fmt``: the file extension of the tiles ("jpg", "png", ...).
    """

    kind: str
    name: str
    provider: str
    tileset: str
    template: str
    tile_size_px: int
    scale: str
    fmt: str
    attribution: str
    terms_url: str | None
    needs_token: bool

    def describe(self) -> dict[str, object]:
        """JSON-able description for shard metadata (no token, no path outside the source's name)."""
        return {
            "source": self.name,
            "kind": self.kind,
            "provider": self.provider,
            "tileset": self.tileset,
            "tile_size_px": self.tile_size_px,
            "scale": self.scale,
            "format": self.fmt,
            "attribution": self.attribution,
            "terms_url": self.terms_url,
        }

    def url(self, z: int, x: int, y: int, token: str | None) -> str:
        """The request URL of one tile (http sources). With ``token=None`` the token is shown redacted."""
        if self.kind != "http":
            raise ValueError(f"{self.name} is not an HTTP tile source")
        return (
            self.template.replace("{z}", str(z))
            .replace("{x}", str(x))
            .replace("{y}", str(y))
            .replace("{scale}", self.scale)
            .replace("{token}", _TOKEN_MASK if token is None else urllib.parse.quote(token, safe=""))
        )


_SECRET_QUERY = re.compile(
    r"(?:^|[?&])(access_token|token|api_key|apikey|key)=([A-Za-z0-9._~%+{}-]*)", re.IGNORECASE
)


def parse_tile_source(tiles: str, tile_size_px: int = 512, base_dir: Path | None = None) -> TileSpec:
    """Resolve a ``[satellite] tiles`` value into a :class:`TileSpec`.

    ``mbtiles:`` and ``dir:`` paths are relative to ``base_dir`` (the config file's folder; default the
    working directory).

    Raises:
        ConfigError: unknown preset, template without ``{z}``/``{x}``/``{y}``, a token written into the
            template, a preset that does not serve ``tile_size_px``.
    """
    if not isinstance(tiles, str) or not tiles.strip():
        raise ConfigError("[satellite] tiles must be a preset name, an URL template, mbtiles:PATH or dir:PATH")
    tiles = tiles.strip()
    if tile_size_px not in (256, 512):
        raise ConfigError(f"[satellite] tile_size_px must be 256 or 512, got {tile_size_px!r}")
    if tiles in PRESETS:
        p = PRESETS[tiles]
        if tile_size_px not in p.tile_sizes:
            raise ConfigError(
                f"[satellite] tiles = {tiles!r} serves {'/'.join(map(str, p.tile_sizes))} px tiles only; "
                f"set [satellite] tile_size_px = {p.tile_sizes[0]}"
            )
        return TileSpec(
            kind="http",
            name=tiles,
            provider=p.provider,
            tileset=p.tileset,
            template=p.template,
            tile_size_px=tile_size_px,
            scale="@2x" if ("{scale}" in p.template and tile_size_px == 512) else "",
            fmt=p.fmt,
            attribution=p.attribution,
            terms_url=p.terms_url,
            needs_token="{token}" in p.template,
        )
    for prefix, kind in (("mbtiles:", "mbtiles"), ("dir:", "dir")):
        if tiles.startswith(prefix):
            raw = Path(tiles[len(prefix):]).expanduser()
            path = raw if raw.is_absolute() or base_dir is None else Path(base_dir) / raw
            return TileSpec(
                kind=kind,
                name=tiles,
                provider=kind,
                tileset=path.stem if kind == "mbtiles" else path.name,
                template=str(path),
                tile_size_px=tile_size_px,
                scale="",
                fmt="",
                attribution="",
                terms_url=None,
                needs_token=False,
            )
    if tiles.startswith(("http://", "https://")):
        missing = [k for k in ("{z}", "{x}", "{y}") if k not in tiles]
        if missing:
            raise ConfigError(f"[satellite] tiles URL template lacks {', '.join(missing)}: {redact(tiles)}")
        for m in _SECRET_QUERY.finditer(tiles):
            if m.group(2) != "{token}":
                raise ConfigError(
                    f"[satellite] tiles URL template carries a literal {m.group(1)}=...; write "
                    f"{m.group(1)}={{token}} and pass the token with MAPBOX_ACCESS_TOKEN or --token "
                    "(secrets never go in the config file)"
                )
        parts = urllib.parse.urlsplit(tiles.replace("{", "%7B").replace("}", "%7D"))
        host = re.sub(r"[^A-Za-z0-9.-]+", "_", parts.hostname or "host")
        if parts.port:
            host = f"{host}_{parts.port}"
        ext = re.search(r"\.([A-Za-z0-9]{2,5})$", parts.path)
        return TileSpec(
            kind="http",
            name="custom",
            provider=f"xyz-{host}",
            tileset=hashlib.sha256(tiles.encode()).hexdigest()[:16],
            template=tiles,
            tile_size_px=tile_size_px,
            scale="@2x" if ("{scale}" in tiles and tile_size_px == 512) else "",
            fmt=ext.group(1).lower() if ext else "tile",
            attribution="see the tile provider's terms",
            terms_url=None,
            needs_token="{token}" in tiles,
        )
    raise ConfigError(
        f"[satellite] tiles = {redact(tiles)!r} is not a preset ({', '.join(PRESETS)}), an http(s) URL template "
        "with {z}/{x}/{y}, mbtiles:PATH or dir:PATH"
    )


# ------------------------------------------------------------------------------------------- secrets

_secrets: set[str] = set()
_secrets_lock = threading.Lock()


def redact(text: str, *extra: str | None) -> str:
    """``text`` with every registered secret (and ``extra``) replaced by ``REDACTED``.

    Also masks the value of any ``access_token=`` / ``token=`` / ``key=`` query parameter, so a URL built
    with a token can be shown.
    """
    with _secrets_lock:
        secrets = {s for s in _secrets if s} | {s for s in extra if s}
    for s in sorted(secrets, key=len, reverse=True):
        text = text.replace(s, _TOKEN_MASK)
        quoted = urllib.parse.quote(s, safe="")
        if quoted != s:
            text = text.replace(quoted, _TOKEN_MASK)
    def mask(m: re.Match[str]) -> str:
        whole, value = m.group(0), m.group(2)
        if value in ("{token}", _TOKEN_MASK):
            return whole
        return whole[: len(whole) - len(value)] + _TOKEN_MASK

    return _SECRET_QUERY.sub(mask, text)


@contextlib.contextmanager
def secret_registered(token: str | None) -> Iterator[None]:
    """While active, ``token`` is masked in :func:`redact` and in urllib3's / requests' log records."""
    if not token:
        yield
        return
    with _secrets_lock:
        _secrets.add(token)
    try:
        yield
    finally:
        with _secrets_lock:
            _secrets.discard(token)


class _RedactingFilter(logging.Filter):
    """Masks secrets in records of the HTTP libraries (urllib3 logs full request URLs at DEBUG)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not _secrets:
            return True
        try:
            message = record.getMessage()
        except Exception:  # noqa: BLE001 - a malformed record is not ours to break
            return True
        clean = redact(message)
        if clean != message:
            record.msg, record.args = clean, ()
        return True


_FILTER = _RedactingFilter()
for _name in ("urllib3", "urllib3.connectionpool", "urllib3.util.retry", "urllib3.response", "requests", __name__):
    logging.getLogger(_name).addFilter(_FILTER)


def user_agent() -> str:
    """The identifying User-Agent sent with every request."""
    try:
        from importlib.metadata import version

        v = version("priorkit")
    except Exception:  # noqa: BLE001 - not installed (running from a checkout)
        v = "0.1.0"
    return f"priorkit/{v} (map-prior dataset builder; python-requests/{requests.__version__})"


# ------------------------------------------------------------------------------------------- decoding

#: Default cap on one tile's body, bytes (``[satellite] max_tile_bytes``). A 512 px RGBA PNG holds at most
#: about 1 MiB of pixels; 4 MiB leaves room for metadata and poor compression.
DEFAULT_MAX_TILE_BYTES = 4 * 1024 * 1024


class RejectedTileError(FetchError):
    """A body that is not a usable tile (never cached, never retried). ``reason``: the short, per-kind
    absent reason a prior records for a frame that needed it."""

    reason = "tile is not a usable image"


class NotAnImageError(RejectedTileError):
    """A tile body that does not decode as an image (never cached, never retried)."""

    reason = "tile is not a decodable image"


class TileSizeError(NotAnImageError):
    """A tile whose header declares another pixel size than the source's tile size (rejected before decoding)."""

    reason = "tile is not the expected size"


class TileTooLargeError(RejectedTileError):
    """A response body over ``[satellite] max_tile_bytes`` (the download is cut off at the cap)."""

    reason = "tile is larger than max_tile_bytes"


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (baseline, extended, progressive, lossless; Huffman and arithmetic).
_JPEG_SOF = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))
#: PNG chunks a tile decode needs; every other (ancillary) chunk is dropped before libpng sees it, so its
#: warnings ("iCCP: known incorrect sRGB profile", ...) never reach the terminal. OpenCV ignores them.
_PNG_KEEP = frozenset((b"IHDR", b"PLTE", b"tRNS", b"IDAT", b"IEND"))


def tile_image_size(data: bytes) -> tuple[str, int, int] | None:
    """``(format, width_px, height_px)`` from an image's header, without decoding; None if unrecognised.

    Reads PNG (``IHDR``), JPEG (the first ``SOFn`` marker), WebP (``VP8 ``, ``VP8L``, ``VP8X``), else
    falls back to Pillow's lazy ``Image.open`` (header only, when Pillow is installed). A header that
    claims to be one of these formats but is cut short or malformed gives None.
    """
    if data.startswith(_PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        w, h = struct.unpack(">II", data[16:24])
        return "png", w, h
    if data.startswith(b"\xff\xd8"):
        return _jpeg_size(data)
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return _webp_size(data)
    return _pillow_size(data)


def _jpeg_size(data: bytes) -> tuple[str, int, int] | None:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # standalone markers
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if length < 2:
            return None
        if marker in _JPEG_SOF:
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return "jpeg", w, h
        i += 2 + length
    return None


def _webp_size(data: bytes) -> tuple[str, int, int] | None:
    kind = data[12:16]
    if kind == b"VP8 " and len(data) >= 30 and data[23:26] == b"\x9d\x01\x2a":
        w, h = struct.unpack("<HH", data[26:30])
        return "webp", w & 0x3FFF, h & 0x3FFF
    if kind == b"VP8L" and len(data) >= 25 and data[20] == 0x2F:
        (bits,) = struct.unpack("<I", data[21:25])
        return "webp", (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if kind == b"VP8X" and len(data) >= 30:
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
        return "webp", w, h
    return None


def _pillow_size(data: bytes) -> tuple[str, int, int] | None:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow is optional
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # DecompressionBombWarning: we check the size ourselves
            with Image.open(io.BytesIO(data)) as im:  # lazy: reads the header only
                w, h = im.size
                fmt = (im.format or "image").lower()
    except Image.DecompressionBombError:
        return "image", 1 << 31, 1 << 31  # over Pillow's own limit: certainly not a tile
    except Exception:  # noqa: BLE001 - anything Pillow cannot identify is not an image
        return None
    return fmt, int(w), int(h)


def _strip_png_ancillary(data: bytes) -> bytes:
    """The PNG with only the chunks a decode needs (see ``_PNG_KEEP``); unchanged if none is dropped or
    the chunk structure is malformed (libpng then reports it as it decodes)."""
    i, n = 8, len(data)
    keep: list[bytes] = [data[:8]]
    dropped = False
    while i + 8 <= n:
        (length,) = struct.unpack(">I", data[i : i + 4])
        kind = data[i + 4 : i + 8]
        end = i + 12 + length
        if end > n:
            return data
        if kind in _PNG_KEEP:
            keep.append(data[i:end])
        else:
            dropped = True
        i = end
        if kind == b"IEND":
            break
    return b"".join(keep) if dropped else data


def check_tile_header(data: bytes, tile_size_px: int, where: str = "tile") -> str:
    """The tile's format, after checking from its header alone that it is ``tile_size_px`` square.

    Raises:
        NotAnImageError: the bytes are not a recognisable image.
        TileSizeError: the header declares another size (a decompression bomb declares e.g. 30,000 x
            30,000 px in 100 KB); nothing has been decoded.
    """
    size = tile_image_size(data) if data else None
    if size is None:
        head = data[:40].decode("latin-1", errors="replace").replace("\n", " ")
        raise NotAnImageError(f"{where}: the body ({len(data)} bytes, starting {head!r}) is not an image")
    fmt, w, h = size
    if w != tile_size_px or h != tile_size_px:
        raise TileSizeError(
            f"{where}: the {fmt.upper()} header declares {w}x{h} px, expected {tile_size_px}x{tile_size_px}; "
            "rejected without decoding (set [satellite] tile_size_px to the size the source serves)"
        )
    return fmt


def decode_tile(data: bytes, tile_size_px: int, where: str = "tile") -> np.ndarray:
    """Decode tile bytes to a BGR uint8 array [T, T, 3] (alpha and 16-bit depth dropped).

    The size is checked from the header first (:func:`check_tile_header`), so memory stays bounded by
    ``T x T`` pixels whatever the body declares. PNG ancillary chunks are dropped before decoding (their
    libpng warnings never reach stderr).

    Raises:
        NotAnImageError: the bytes are not an image.
        TileSizeError: the image is not ``tile_size_px`` square (checked before decoding).
    """
    fmt = check_tile_header(data, tile_size_px, where)
    if fmt == "png":
        data = _strip_png_ancillary(data)
    try:
        arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        arr = None
    if arr is None:
        head = data[:40].decode("latin-1", errors="replace").replace("\n", " ")
        raise NotAnImageError(f"{where}: the body ({len(data)} bytes, starting {head!r}) does not decode as an image")
    if arr.shape[0] != tile_size_px or arr.shape[1] != tile_size_px:
        raise TileSizeError(
            f"{where}: the tile is {arr.shape[1]}x{arr.shape[0]} px, expected {tile_size_px}x{tile_size_px}; "
            "set [satellite] tile_size_px to the size the source serves"
        )
    return arr


# -------------------------------------------------------------------------------------------- sources


@runtime_checkable
class TileSource(Protocol):
    """Anything that reads a tile by address: ``read(z, x, y)`` → bytes, or None where it has none."""

    spec: TileSpec

    def read(self, z: int, x: int, y: int) -> bytes | None:
        """The tile's encoded bytes, or None when the source has no tile there (no coverage)."""
        ...


class TransientTileError(FetchError):
    """One request failed in a way worth retrying (429, 5xx, timeout, truncated body, connection)."""

    def __init__(self, message: str, retry_after_s: float | None = None, status: int | None = None):
        super().__init__(message)
        self.retry_after_s = retry_after_s
        self.status = status


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (delta-seconds or HTTP-date), None if absent/bad."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


# The connection a request is using, for the deadline watchdog (see HttpTileSource.read).
_inflight = threading.local()


class _Inflight:
    """One request's connection and deadline state, shared with its watchdog timer."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.conn: Any = None
        self.finished = False
        self.expired = False

    def expire(self) -> None:
        """Deadline reached: shut the socket down, so a blocked read returns at once."""
        with self.lock:
            if self.finished:
                return
            self.expired = True
            sock = getattr(self.conn, "sock", None)
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)


def _tracked_request(conn: Any, send: Any, args: Any, kwargs: Any) -> None:
    """Register ``conn`` with the request's watchdog, then connect and send (in the requesting thread).
    A deadline that passed while connecting (no socket to shut down yet) takes effect right after."""
    holder = getattr(_inflight, "holder", None)
    if holder is not None:
        with holder.lock:
            holder.conn = conn
    send(*args, **kwargs)
    if holder is not None and holder.expired:
        holder.expire()


class _TrackedHTTPConnection(urllib3.connection.HTTPConnection):
    def request(self, *args: Any, **kwargs: Any) -> None:
        _tracked_request(self, super().request, args, kwargs)


class _TrackedHTTPSConnection(urllib3.connection.HTTPSConnection):
    def request(self, *args: Any, **kwargs: Any) -> None:
        _tracked_request(self, super().request, args, kwargs)


class _TrackedHTTPPool(urllib3.connectionpool.HTTPConnectionPool):
    ConnectionCls = _TrackedHTTPConnection


class _TrackedHTTPSPool(urllib3.connectionpool.HTTPSConnectionPool):
    ConnectionCls = _TrackedHTTPSConnection


class _DeadlineAdapter(HTTPAdapter):
    """An adapter whose connections let a watchdog find the socket of the request in flight."""

    _POOLS = {"http": _TrackedHTTPPool, "https": _TrackedHTTPSPool}

    def init_poolmanager(self, *args: Any, **kwargs: Any) -> None:
        super().init_poolmanager(*args, **kwargs)
        self.poolmanager.pool_classes_by_scheme = dict(self._POOLS)

    def proxy_manager_for(self, proxy: str, **proxy_kwargs: Any) -> Any:
        manager = super().proxy_manager_for(proxy, **proxy_kwargs)
        if hasattr(manager, "pool_classes_by_scheme"):
            manager.pool_classes_by_scheme = dict(self._POOLS)
        return manager


def _is_read_timeout(exc: BaseException) -> bool:
    """requests reports a read timeout in the body as a ConnectionError wrapping ReadTimeoutError."""
    seen: set[int] = set()
    stack: list[BaseException] = [exc]
    while stack:
        e = stack.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, urllib3.exceptions.NewConnectionError):  # a ConnectTimeoutError by inheritance only
            continue
        if isinstance(e, (requests.Timeout, socket.timeout, urllib3.exceptions.TimeoutError)):
            return True
        stack.extend(a for a in getattr(e, "args", ()) if isinstance(a, BaseException))
        for nxt in (e.__cause__, e.__context__, getattr(e, "reason", None)):
            if isinstance(nxt, BaseException):
                stack.append(nxt)
    return False


#: Plain-http hosts already warned about receiving a token (warn once per process and host).
_PLAIN_HTTP_WARNED: set[str] = set()


def url_host(template: str) -> str:
    """``host[:port]`` of an URL (template), never its path, query or user info."""
    parts = urllib.parse.urlsplit(template.replace("{", "%7B").replace("}", "%7D"))
    host = parts.hostname or "?"
    return f"{host}:{parts.port}" if parts.port else host


class HttpTileSource:
    """An XYZ tile server. ``read`` sends exactly one GET (the fetch engine retries and rate-limits).

    One ``requests.Session`` per thread, with an identifying User-Agent. Each request has a total deadline
    of ``timeout_s`` seconds (connect, headers and body together: a server dripping one byte a second is
    cut off at the deadline) and its body is streamed with a cap of ``max_tile_bytes``.
    """

    def __init__(
        self,
        spec: TileSpec,
        token: str | None = None,
        timeout_s: float = 20.0,
        max_tile_bytes: int = DEFAULT_MAX_TILE_BYTES,
    ):
        if spec.kind != "http":
            raise ValueError(f"{spec.name} is not an HTTP tile source")
        if spec.needs_token and not token:
            raise AuthError(
                f"tiles = {spec.name!r} needs an access token: set MAPBOX_ACCESS_TOKEN or pass --token"
            )
        self.spec = spec
        self._token = token
        self.timeout_s = timeout_s
        self.max_tile_bytes = int(max_tile_bytes)
        self.host = url_host(spec.template)
        self._local = threading.local()
        self._sessions: list[requests.Session] = []
        self._lock = threading.Lock()
        if token and spec.needs_token and spec.template.lower().startswith("http://"):
            with _secrets_lock:
                first = self.host not in _PLAIN_HTTP_WARNED
                _PLAIN_HTTP_WARNED.add(self.host)
            if first:
                log.warning(
                    "the access token is sent to %s over plain http:// (unencrypted: anyone on the network path "
                    "can read it); use an https:// tiles template", self.host,
                )

    def __repr__(self) -> str:  # never show the token
        return f"HttpTileSource({self.spec.name!r}, provider={self.spec.provider!r})"

    def _session(self) -> requests.Session:
        s = getattr(self._local, "session", None)
        if s is None:
            s = requests.Session()
            s.headers["User-Agent"] = user_agent()
            adapter = _DeadlineAdapter()
            s.mount("http://", adapter)
            s.mount("https://", adapter)
            self._local.session = s
            with self._lock:
                self._sessions.append(s)
        return s

    def close(self) -> None:
        """Close every session this source opened."""
        with self._lock:
            for s in self._sessions:
                s.close()
            self._sessions.clear()

    def redacted_url(self, z: int, x: int, y: int) -> str:
        """The request URL with the token shown as REDACTED."""
        return self.spec.url(z, x, y, None)

    def read(self, z: int, x: int, y: int) -> bytes | None:
        """GET one tile, within ``timeout_s`` seconds in all.

        Returns the body (200, complete), or None (404: no coverage).

        Raises:
            AuthError: 401 / 403.
            TransientTileError: 429, 5xx, timeout or deadline, connection error, truncated body.
            TileTooLargeError: the body (declared or received) exceeds ``max_tile_bytes``.
            FetchError: any other status.
        """
        url = self.spec.url(z, x, y, self._token)
        shown = self.redacted_url(z, x, y)
        holder = _Inflight()
        watchdog = threading.Timer(self.timeout_s, holder.expire)
        watchdog.daemon = True
        _inflight.holder = holder
        failure: Exception | None = None
        status = 0
        headers: Any = {}
        body = b""
        try:
            watchdog.start()
            resp = self._session().get(url, timeout=(self.timeout_s, self.timeout_s), stream=True)
            try:
                status, headers = resp.status_code, resp.headers
                cap = self.max_tile_bytes if status == 200 else 64 * 1024  # error bodies: read a little, then drop
                declared = headers.get("Content-Length")
                if status == 200 and declared is not None and declared.isdigit() and int(declared) > cap:
                    failure = TileTooLargeError(
                        f"{shown}: the server declares a {int(declared):,}-byte body, over [satellite] "
                        f"max_tile_bytes = {cap:,}; not downloaded"
                    )
                else:
                    chunks: list[bytes] = []
                    got = 0
                    for chunk in resp.iter_content(chunk_size=64 * 1024):
                        got += len(chunk)
                        if got > cap:
                            if status == 200:
                                failure = TileTooLargeError(
                                    f"{shown}: the body exceeds [satellite] max_tile_bytes = {cap:,} bytes; "
                                    "download cut off"
                                )
                            break
                        chunks.append(chunk)
                    body = b"".join(chunks)
            finally:
                resp.close()
        except requests.RequestException as exc:
            if holder.expired:
                failure = TransientTileError(
                    f"{shown}: no complete answer within {self.timeout_s:g} s (timeout: [satellite] timeout_s is "
                    "the total time a request may take)"
                )
            elif _is_read_timeout(exc):
                failure = TransientTileError(f"{shown}: no answer within {self.timeout_s:g} s (timeout)")
            elif isinstance(exc, (requests.exceptions.ChunkedEncodingError, requests.exceptions.ContentDecodingError)):
                failure = TransientTileError(f"{shown}: the response body was cut short (truncated)")
            else:
                failure = TransientTileError(
                    f"{shown}: connection failed ({redact(type(exc).__name__, self._token)})"
                )
        finally:
            with holder.lock:
                holder.finished = True
            watchdog.cancel()
            _inflight.holder = None
        if failure is None and holder.expired:  # a body cut by the deadline may look complete: never trust it
            failure = TransientTileError(f"{shown}: no complete answer within {self.timeout_s:g} s (timeout)")
        if failure is not None:  # raised outside the except block: no chained exception holds the URL
            raise failure
        if status == 200:
            expected = headers.get("Content-Length")
            if expected is not None and expected.isdigit() and int(expected) != len(body) and not headers.get(
                "Content-Encoding"
            ):
                raise TransientTileError(f"{shown}: truncated body ({len(body)} of {expected} bytes)")
            return body
        if status == 404:
            return None
        if status in (401, 403):
            raise AuthError(
                f"{shown}: the tile server refused the access token (HTTP {status}); check MAPBOX_ACCESS_TOKEN "
                "or --token (a valid token with access to this tileset), then rerun priorkit fetch"
            )
        if status == 429 or 500 <= status <= 599:
            raise TransientTileError(
                f"{shown}: HTTP {status}", retry_after_s=parse_retry_after(headers.get("Retry-After")), status=status
            )
        raise FetchError(f"{shown}: unexpected HTTP {status}; check the [satellite] tiles template")


class MBTilesSource:
    """An MBTiles file (sqlite3; rows in TMS order, ``tile_row = 2^z - 1 - y``). Opened lazily, read-only."""

    def __init__(self, spec: TileSpec):
        self.spec = spec
        self.path = Path(spec.template)
        if not self.path.is_file():
            raise ConfigError(f"[satellite] tiles = {spec.name!r}: {self.path} does not exist")
        self._conn: sqlite3.Connection | None = None
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        return {"spec": self.spec, "path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.spec, self.path = state["spec"], state["path"]
        self._conn, self._lock = None, threading.Lock()

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            try:
                self._conn = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, check_same_thread=False)
                self._conn.execute("SELECT 1 FROM tiles LIMIT 1").fetchall()
            except sqlite3.Error as exc:
                self._conn = None
                raise ConfigError(f"{self.path} is not an MBTiles file (sqlite3 with a tiles table): {exc}") from None
        return self._conn

    def metadata(self) -> dict[str, str]:
        """The MBTiles ``metadata`` table (name, format, attribution, ...)."""
        try:
            rows = self._connection().execute("SELECT name, value FROM metadata").fetchall()
        except sqlite3.Error:
            return {}
        return {str(k): str(v) for k, v in rows}

    def read(self, z: int, x: int, y: int) -> bytes | None:
        """The tile at XYZ address (z, x, y), or None."""
        with self._lock:
            row = self._connection().execute(
                "SELECT tile_data FROM tiles WHERE zoom_level=? AND tile_column=? AND tile_row=?",
                (z, x, (1 << z) - 1 - y),
            ).fetchone()
        return None if row is None else bytes(row[0])

    def close(self) -> None:
        """Close the sqlite connection."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None


class DirTileSource:
    """A folder of ``z/x/y.ext`` files (ext: png, jpg, jpeg or webp)."""

    EXTENSIONS = ("png", "jpg", "jpeg", "webp")

    def __init__(self, spec: TileSpec):
        self.spec = spec
        self.root = Path(spec.template)
        if not self.root.is_dir():
            raise ConfigError(f"[satellite] tiles = {spec.name!r}: {self.root} is not a folder")
        self._ext: str | None = None

    def read(self, z: int, x: int, y: int) -> bytes | None:
        """The tile file's bytes, or None when there is no file for that address."""
        exts = (self._ext,) if self._ext else self.EXTENSIONS
        for ext in exts:
            p = self.root / str(z) / str(x) / f"{y}.{ext}"
            try:
                data = p.read_bytes()
            except FileNotFoundError:
                continue
            self._ext = ext
            return data
        return None

    def close(self) -> None:
        """Nothing to close."""


def open_tile_source(
    spec: TileSpec,
    token: str | None = None,
    timeout_s: float = 20.0,
    max_tile_bytes: int = DEFAULT_MAX_TILE_BYTES,
) -> TileSource:
    """The :class:`TileSource` for a spec (HTTP sources need ``token`` if their template has ``{token}``)."""
    if spec.kind == "http":
        return HttpTileSource(spec, token=token, timeout_s=timeout_s, max_tile_bytes=max_tile_bytes)
    if spec.kind == "mbtiles":
        return MBTilesSource(spec)
    return DirTileSource(spec)


# ---------------------------------------------------------------------------------------------- cache


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class TileCache:
    """The on-disk cache of one HTTP tile source (see the module docstring for the layout)."""

    def __init__(self, cache_dir: Path, spec: TileSpec):
        self.spec = spec
        self.root = Path(cache_dir) / "tiles" / _safe(spec.provider) / _safe(spec.tileset)

    def path(self, z: int, x: int, y: int) -> Path:
        """Where tile (z, x, y) lives (its bytes)."""
        name = f"{y}{self.spec.scale}.{self.spec.fmt}"
        return self.root / str(z) / str(x) / name

    def status(self, z: int, x: int, y: int) -> str:
        """"cached", "not_found" (a recorded 404) or "missing", from file presence only (no hashing).

        With ``[cache] dir`` on an object store, an entry the local mirror lacks is looked up in the store's
        listing (nothing downloaded)."""
        p = self.path(z, x, y)
        if p.is_file() and p.with_name(p.name + ".sha256").is_file():
            return "cached"
        if p.with_name(p.name + ".404").is_file():
            return "not_found"
        remote = _remote_cache(p)
        if remote is not None:
            store, key = remote
            if store.has(key) and store.has(key + ".sha256"):
                return "cached"
            if store.has(key + ".404"):
                return "not_found"
        return "missing"

    def lookup(self, z: int, x: int, y: int) -> bytes | str:
        """The cached bytes (sha256-checked), :data:`NOT_FOUND` or :data:`MISSING`.

        Raises:
            CacheError: the entry's bytes do not match its sha256.
        """
        p = self.path(z, x, y)
        remote = _remote_cache(p) if not p.is_file() else None
        if remote is not None:  # the cache on an object store: this entry downloaded once into the mirror
            store, key = remote
            for suffix in (".sha256", "", ".404"):
                store.fetch(key + suffix)
        try:
            data = p.read_bytes()
            digest = p.with_name(p.name + ".sha256").read_text().strip()
        except FileNotFoundError:
            return NOT_FOUND if p.with_name(p.name + ".404").is_file() else MISSING
        except OSError as exc:
            raise CacheError(f"cannot read cached tile {p}: {exc.strerror}") from None
        if _sha256(data) != digest:
            raise CacheError(
                f"cached tile {p} does not match its sha256; delete it and its .sha256 file and rerun priorkit fetch"
            )
        return data

    def put(self, z: int, x: int, y: int, data: bytes) -> Path:
        """Store a tile atomically (bytes first, then the ``.sha256`` that completes the entry)."""
        p = self.path(z, x, y)
        atomic_write(p, data)
        atomic_write(p.with_name(p.name + ".sha256"), (_sha256(data) + "\n").encode())
        with contextlib.suppress(FileNotFoundError):
            p.with_name(p.name + ".404").unlink()
        return p

    def put_not_found(self, z: int, x: int, y: int, url_redacted: str, now: float | None = None) -> Path:
        """Record that the server answered 404 for this tile (no coverage), with the date (UTC, ISO 8601).

        ``priorkit fetch --refresh-missing`` (or ``[satellite] refresh_not_found_after_days``) asks again;
        deleting the file does too.
        """
        p = self.path(z, x, y)
        marker = p.with_name(p.name + ".404")
        when = _dt.datetime.fromtimestamp(time.time() if now is None else now, tz=_dt.timezone.utc)
        record = {"status": 404, "url": url_redacted, "date": when.isoformat(timespec="seconds").replace("+00:00", "Z")}
        atomic_write(marker, (json.dumps(record) + "\n").encode())
        return marker

    def not_found_since(self, z: int, x: int, y: int) -> float | None:
        """When the 404 of this tile was recorded (POSIX seconds), or None: no marker, or one without a
        readable date (markers written before dates were recorded)."""
        p = self.path(z, x, y)
        marker = p.with_name(p.name + ".404")
        try:
            record = json.loads(marker.read_text())
            date = str(record["date"]).replace("Z", "+00:00")
            return _dt.datetime.fromisoformat(date).timestamp()
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def remove_partial(self, tiles: "Iterator[tuple[int, int, int]] | list[tuple[int, int, int]]") -> int:
        """Delete the ``.part`` files a killed fetch left in the folders of ``tiles``; returns how many.

        Only safe while no other fetch of this source is writing (:meth:`fetch_lock` sees to it).
        """
        folders = {self.path(z, x, 0).parent for z, x, _ in tiles}
        removed = 0
        for folder in sorted(folders):
            try:
                names = os.listdir(folder)
            except OSError:
                continue
            for name in names:
                if name.startswith(".") and name.endswith(".part"):
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(folder / name)
                        removed += 1
        return removed

    @contextlib.contextmanager
    def fetch_lock(self, tiles: list[tuple[int, int, int]]) -> Iterator[int | None]:
        """Held by a fetch for its whole run; yields how many ``.part`` files it removed, or None.

        An OS lock (``flock``) on ``<root>/.fetch.lock``, which dies with its process (a kill never leaves
        it behind). A fetch that finds no other fetch of this source running takes it exclusively for a
        moment, removes the ``.part`` files a killed fetch left in the folders of ``tiles`` (no one else
        is writing), then shares it; concurrent fetches share it and remove nothing (None).
        """
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock, no cleanup
            yield None
            return
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / ".fetch.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            removed: int | None = None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fcntl.flock(fd, fcntl.LOCK_SH)
            else:
                removed = self.remove_partial(tiles)
                fcntl.flock(fd, fcntl.LOCK_SH)
            yield removed
        finally:
            os.close(fd)  # releases the lock


def _remote_cache(path: Path) -> Any:
    """(store, key) where ``path`` lies in the local mirror of a cache on an object store, else None."""
    from priorkit.storage import cache_for

    return cache_for(path)


def _safe(part: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", part) or "_"


class _CacheReader:
    """lookup() over the cache of an HTTP source: never touches the network."""

    def __init__(self, cache: TileCache):
        self.cache = cache
        self.spec = cache.spec

    def lookup(self, z: int, x: int, y: int) -> bytes | str:
        return self.cache.lookup(z, x, y)

    def status(self, z: int, x: int, y: int) -> str:
        return self.cache.status(z, x, y)


class _LocalReader:
    """lookup() over a local source (MBTiles, folder): a tile it lacks is no coverage."""

    def __init__(self, source: TileSource):
        self.source = source
        self.spec = source.spec

    def lookup(self, z: int, x: int, y: int) -> bytes | str:
        data = self.source.read(z, x, y)
        return NOT_FOUND if data is None else data

    def status(self, z: int, x: int, y: int) -> str:
        return "not_found" if self.source.read(z, x, y) is None else "cached"


def open_tile_reader(spec: TileSpec, cache_dir: Path) -> _CacheReader | _LocalReader:
    """The offline reader extract uses: the cache for HTTP sources, the file itself for local ones.

    Its ``lookup(z, x, y)`` returns bytes, :data:`NOT_FOUND` or :data:`MISSING`; ``status(z, x, y)``
    returns "cached" | "not_found" | "missing".
    """
    if spec.kind == "http":
        return _CacheReader(TileCache(cache_dir, spec))
    return _LocalReader(open_tile_source(spec))
