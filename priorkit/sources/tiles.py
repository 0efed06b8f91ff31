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
    CACHE/tiles/<provider>/<tileset>/<z>/<x>/<y><scale>.<format>.404      the server has no tile there

Every file is written to a temporary name and renamed; the ``.sha256`` file is written last, so an entry
without it is incomplete and is fetched again.
"""

from __future__ import annotations

import contextlib
import email.utils
import hashlib
import json
import logging
import os
import re
import sqlite3
import tempfile
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Protocol, runtime_checkable

import cv2
import numpy as np
import requests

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
    "NotAnImageError",
    "NOT_FOUND",
    "MISSING",
    "parse_tile_source",
    "open_tile_source",
    "open_tile_reader",
    "decode_tile",
    "redact",
    "secret_registered",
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


class NotAnImageError(FetchError):
    """A tile body that does not decode as an image of the expected size (never cached, never retried)."""


def decode_tile(data: bytes, tile_size_px: int, where: str = "tile") -> np.ndarray:
    """Decode tile bytes to a BGR uint8 array [T, T, 3] (alpha and 16-bit depth dropped).

    Raises:
        NotAnImageError: the bytes are not an image, or not ``tile_size_px`` square.
    """
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
    if arr is None:
        head = data[:40].decode("latin-1", errors="replace").replace("\n", " ")
        raise NotAnImageError(f"{where}: the body ({len(data)} bytes, starting {head!r}) is not an image")
    if arr.shape[0] != tile_size_px or arr.shape[1] != tile_size_px:
        raise NotAnImageError(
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


class HttpTileSource:
    """An XYZ tile server. ``read`` sends exactly one GET (the fetch engine retries and rate-limits).

    One ``requests.Session`` per thread, with an identifying User-Agent.
    """

    def __init__(self, spec: TileSpec, token: str | None = None, timeout_s: float = 20.0):
        if spec.kind != "http":
            raise ValueError(f"{spec.name} is not an HTTP tile source")
        if spec.needs_token and not token:
            raise AuthError(
                f"tiles = {spec.name!r} needs an access token: set MAPBOX_ACCESS_TOKEN or pass --token"
            )
        self.spec = spec
        self._token = token
        self.timeout_s = timeout_s
        self._local = threading.local()
        self._sessions: list[requests.Session] = []
        self._lock = threading.Lock()

    def __repr__(self) -> str:  # never show the token
        return f"HttpTileSource({self.spec.name!r}, provider={self.spec.provider!r})"

    def _session(self) -> requests.Session:
        s = getattr(self._local, "session", None)
        if s is None:
            s = requests.Session()
            s.headers["User-Agent"] = user_agent()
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
        """GET one tile.

        Returns the body (200, complete), or None (404: no coverage).

        Raises:
            AuthError: 401 / 403.
            TransientTileError: 429, 5xx, timeout, connection error, truncated body.
            FetchError: any other status.
        """
        url = self.spec.url(z, x, y, self._token)
        shown = self.redacted_url(z, x, y)
        failure: Exception | None = None
        try:
            resp = self._session().get(url, timeout=(self.timeout_s, self.timeout_s))
            body = resp.content
        except requests.Timeout:
            failure = TransientTileError(f"{shown}: no answer within {self.timeout_s:g} s (timeout)")
        except (requests.exceptions.ChunkedEncodingError, requests.exceptions.ContentDecodingError):
            failure = TransientTileError(f"{shown}: the response body was cut short (truncated)")
        except requests.RequestException as exc:
            failure = TransientTileError(f"{shown}: connection failed ({redact(type(exc).__name__, self._token)})")
        if failure is not None:  # raised outside the except block: no chained exception holds the URL
            raise failure
        status = resp.status_code
        if status == 200:
            expected = resp.headers.get("Content-Length")
            if expected is not None and expected.isdigit() and int(expected) != len(body) and not resp.headers.get(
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
                f"{shown}: HTTP {status}", retry_after_s=parse_retry_after(resp.headers.get("Retry-After")), status=status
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


def open_tile_source(spec: TileSpec, token: str | None = None, timeout_s: float = 20.0) -> TileSource:
    """The :class:`TileSource` for a spec (HTTP sources need ``token`` if their template has ``{token}``)."""
    if spec.kind == "http":
        return HttpTileSource(spec, token=token, timeout_s=timeout_s)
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
        """"cached", "not_found" (a recorded 404) or "missing", from file presence only (no hashing)."""
        p = self.path(z, x, y)
        if p.is_file() and p.with_name(p.name + ".sha256").is_file():
            return "cached"
        if p.with_name(p.name + ".404").is_file():
            return "not_found"
        return "missing"

    def lookup(self, z: int, x: int, y: int) -> bytes | str:
        """The cached bytes (sha256-checked), :data:`NOT_FOUND` or :data:`MISSING`.

        Raises:
            CacheError: the entry's bytes do not match its sha256.
        """
        p = self.path(z, x, y)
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

    def put_not_found(self, z: int, x: int, y: int, url_redacted: str) -> Path:
        """Record that the server answered 404 for this tile (no coverage). Delete the file to ask again."""
        p = self.path(z, x, y)
        marker = p.with_name(p.name + ".404")
        atomic_write(marker, (json.dumps({"status": 404, "url": url_redacted}) + "\n").encode())
        return marker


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
