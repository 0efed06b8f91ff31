"""OpenStreetMap highways for a bounding box from an Overpass API endpoint, cached on disk.

One query per bbox tile, ``[out:xml]`` ``(way[highway](s,w,n,e);>;);out body;``: the highway ways with all
their nodes, so the merged answer is an ``.osm`` file the OSM source reads unchanged. A bbox larger than
``tile_deg`` is split into equal tiles queried one at a time (the public endpoints' usage policy), each
part cached as it arrives; the parts are then merged (nodes and ways deduplicated by id) into one file.

Cache layout (the key is a sha256 of endpoint, bbox, tiling and query)::

    CACHE/osm/overpass/<key>.osm          the merged answer
    CACHE/osm/overpass/<key>.osm.sha256   its sha256
    CACHE/osm/overpass/<key>.osm.json     the request it answers (endpoint, bbox, query)
    CACHE/osm/overpass/<key>.parts/       per-tile answers while a fetch is under way

429 and 5xx answers (504 is Overpass's "server busy") are retried with exponential backoff and jitter,
honouring ``Retry-After``; a 200 whose body carries an Overpass runtime error is not retried (the query
is too big: lower ``[sd] overpass_tile_deg``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import random
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable

import requests

from priorkit.errors import CacheError, FetchError
from priorkit.sources.tiles import atomic_write, parse_retry_after, url_host, user_agent

__all__ = ["QUERY", "build_query", "split_bbox", "merged_path", "fetch", "merge_osm_xml"]

log = logging.getLogger(__name__)

#: The query, per bbox tile (Overpass bbox order: south, west, north, east).
QUERY = "[out:xml][timeout:{timeout}];(way[highway]({s:.7f},{w:.7f},{n:.7f},{e:.7f});>;);out body;"

Bbox = tuple[float, float, float, float]


def build_query(bbox_lonlat: Bbox, timeout_s: int = 180) -> str:
    """The Overpass QL query for one (min_lon, min_lat, max_lon, max_lat) box."""
    w, s, e, n = bbox_lonlat
    return QUERY.format(timeout=int(timeout_s), s=s, w=w, n=n, e=e)


def _check_bbox(bbox_lonlat: Bbox) -> Bbox:
    try:
        w, s, e, n = (float(v) for v in bbox_lonlat)
    except (TypeError, ValueError):
        raise FetchError(f"bbox {bbox_lonlat!r} must be (min_lon, min_lat, max_lon, max_lat)") from None
    if not (-180 <= w < e <= 180 and -90 <= s < n <= 90):
        raise FetchError(
            f"bbox {bbox_lonlat!r} is not (min_lon, min_lat, max_lon, max_lat) with min < max inside WGS84"
        )
    return w, s, e, n


def split_bbox(bbox_lonlat: Bbox, tile_deg: float) -> list[Bbox]:
    """Split a bbox into equal tiles no larger than ``tile_deg`` on a side, row-major from the south-west."""
    w, s, e, n = _check_bbox(bbox_lonlat)
    if not tile_deg > 0:
        raise FetchError(f"overpass tile size must be positive degrees, got {tile_deg!r}")
    nx = max(1, math.ceil((e - w) / tile_deg - 1e-9))
    ny = max(1, math.ceil((n - s) / tile_deg - 1e-9))
    dx, dy = (e - w) / nx, (n - s) / ny
    out = []
    for j in range(ny):
        for i in range(nx):
            out.append((
                w + i * dx,
                s + j * dy,
                e if i == nx - 1 else w + (i + 1) * dx,
                n if j == ny - 1 else s + (j + 1) * dy,
            ))
    return out


def _key(endpoint: str, bbox: Bbox, tile_deg: float) -> tuple[str, dict]:
    ident = {
        "endpoint": endpoint.strip(),
        "bbox": [round(v, 7) for v in bbox],
        "tile_deg": float(tile_deg),
        "query": QUERY,
    }
    digest = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()
    return digest[:32], ident


def merged_path(endpoint: str, bbox_lonlat: Bbox, cache_dir: Path, tile_deg: float) -> Path:
    """The merged ``.osm`` path for this request (may not exist yet)."""
    bbox = _check_bbox(bbox_lonlat)
    key, _ = _key(endpoint, bbox, tile_deg)
    return Path(cache_dir) / "osm" / "overpass" / f"{key}.osm"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read_verified(path: Path) -> bytes | None:
    """The entry's bytes if it and a matching ``.sha256`` exist; None if incomplete.

    Raises:
        CacheError: the bytes do not match their sha256.
    """
    try:
        data = path.read_bytes()
        digest = path.with_name(path.name + ".sha256").read_text().strip()
    except FileNotFoundError:
        return None
    if _sha256(data) != digest:
        raise CacheError(f"cached OSM file {path} does not match its sha256; delete it and rerun priorkit fetch")
    return data


def _store(path: Path, data: bytes) -> None:
    atomic_write(path, data)
    atomic_write(path.with_name(path.name + ".sha256"), (_sha256(data) + "\n").encode())


def _validate(body: bytes, url: str, bbox: Bbox) -> str | None:
    """None if ``body`` is a complete Overpass XML answer; else why not. Raises FetchError if fatal."""
    try:
        root = ET.fromstring(body)
    except ET.ParseError as exc:
        return f"the answer is not complete XML ({exc}); truncated?"
    if root.tag != "osm":
        return f"the answer's root element is <{root.tag}>, not <osm>"
    for remark in root.iter("remark"):
        text = (remark.text or "").strip()
        if "error" in text.lower():
            raise FetchError(
                f"{url}: Overpass answered for bbox {bbox} with an error: {text[:200]}; lower "
                "[sd] overpass_tile_deg so each query covers less, or use a local .osm.pbf"
            )
    return None


def _request(
    session: requests.Session,
    endpoint: str,
    bbox: Bbox,
    timeout_s: float,
    max_retries: int,
    backoff_base_s: float,
    backoff_max_s: float,
    retry_after_max_s: float,
    rng: random.Random,
) -> bytes:
    query = build_query(bbox, timeout_s=max(1, int(math.ceil(timeout_s))))
    last = "not attempted"
    for attempt in range(max_retries + 1):
        retry_after: float | None = None
        failure: str | None = None
        fatal: str | None = None
        try:
            resp = session.post(endpoint, data={"data": query}, timeout=(timeout_s, timeout_s))
            body = resp.content
        except requests.Timeout:
            failure = f"no answer within {timeout_s:g} s (timeout)"
        except (requests.exceptions.ChunkedEncodingError, requests.exceptions.ContentDecodingError):
            failure = "the answer was cut short (truncated)"
        except requests.RequestException as exc:
            failure = f"connection failed ({type(exc).__name__})"
        else:
            status = resp.status_code
            if status == 200:
                failure = _validate(body, endpoint, bbox)
                if failure is None:
                    return body
            elif status == 429 or 500 <= status <= 599:
                failure = f"HTTP {status}"
                retry_after = parse_retry_after(resp.headers.get("Retry-After"))
            else:
                snippet = body[:200].decode("utf-8", errors="replace").strip().replace("\n", " ")
                fatal = f"{endpoint}: Overpass answered HTTP {status} for bbox {bbox}: {snippet}"
        if fatal is not None:
            raise FetchError(fatal + "; check [sd] overpass (the endpoint URL)")
        last = failure or "unknown failure"
        if attempt == max_retries:
            break
        if retry_after is not None:
            delay = min(retry_after, retry_after_max_s)
        else:
            d = min(backoff_max_s, backoff_base_s * 2.0**attempt)
            delay = d / 2.0 + rng.uniform(0.0, d / 2.0)
        if delay > 5.0:  # a long wait is shown at the default level, naming the host only
            log.warning("waiting %.0f s for %s (Overpass: %s)", delay, url_host(endpoint), last,
                        extra={"priorkit_wait": {"host": url_host(endpoint), "seconds": delay}})
        else:
            log.info("Overpass %s bbox %s: %s; retrying in %.2f s", endpoint, bbox, last, delay)
        time.sleep(delay)
    raise FetchError(
        f"{endpoint}: Overpass failed for bbox {bbox} after {max_retries + 1} attempts ({last}); try again "
        "later, use another endpoint, or a local .osm.pbf in [sd] osm"
    )


def merge_osm_xml(parts: list[bytes], bbox_lonlat: Bbox | None = None) -> bytes:
    """Merge Overpass XML answers: nodes then ways, each deduplicated by id and sorted by id."""
    nodes: dict[int, bytes] = {}
    ways: dict[int, bytes] = {}
    relations: dict[int, bytes] = {}
    for data in parts:
        root = ET.fromstring(data)
        for elem in root:
            target = {"node": nodes, "way": ways, "relation": relations}.get(elem.tag)
            if target is None:
                continue
            elem.tail = None
            target.setdefault(int(elem.get("id")), ET.tostring(elem, encoding="utf-8"))
    out = [b"<?xml version='1.0' encoding='UTF-8'?>\n", b'<osm version="0.6" generator="priorkit overpass merge">\n']
    if bbox_lonlat is not None:
        w, s, e, n = bbox_lonlat
        out.append(f'  <bounds minlat="{s:.7f}" minlon="{w:.7f}" maxlat="{n:.7f}" maxlon="{e:.7f}"/>\n'.encode())
    for table in (nodes, ways, relations):
        for k in sorted(table):
            out.append(b"  " + table[k] + b"\n")
    out.append(b"</osm>\n")
    return b"".join(out)


def fetch(
    endpoint: str,
    bbox_lonlat: Bbox,
    cache_dir: Path,
    tile_deg: float,
    progress: Callable[[int, int, float], None] | None = None,
    *,
    timeout_s: float = 180.0,
    max_retries: int = 5,
    backoff_base_s: float = 5.0,
    backoff_max_s: float = 120.0,
    retry_after_max_s: float = 600.0,
    seed: int | None = None,
) -> Path:
    """Fetch (or reuse) the merged ``.osm`` for a bbox; see the module docstring. Returns its path.

    Raises:
        FetchError: a part failed after its retries, or the endpoint answered with an error.
        CacheError: a cached file fails its sha256 check.
    """
    bbox = _check_bbox(bbox_lonlat)
    if not isinstance(endpoint, str) or not endpoint.startswith(("http://", "https://")):
        raise FetchError(f"[sd] overpass = {endpoint!r} is not an http(s) URL of an Overpass API endpoint")
    out = merged_path(endpoint, bbox, cache_dir, tile_deg)
    if _read_verified(out) is not None:
        log.info("Overpass answer for %s is cached at %s", bbox, out)
        return out
    key, ident = _key(endpoint, bbox, tile_deg)
    parts_dir = out.with_name(f"{key}.parts")
    tiles = split_bbox(bbox, tile_deg)
    rng = random.Random(seed)
    start = time.monotonic()
    bodies: list[bytes] = []
    with requests.Session() as session:
        session.headers["User-Agent"] = user_agent()
        for i, tb in enumerate(tiles):
            part = parts_dir / f"{i:05d}.osm"
            body = _read_verified(part)
            if body is None:
                body = _request(
                    session, endpoint, tb, timeout_s, max_retries, backoff_base_s, backoff_max_s,
                    retry_after_max_s, rng,
                )
                _store(part, body)
            bodies.append(body)
            if progress is not None:
                progress(i + 1, len(tiles), (i + 1) / max(time.monotonic() - start, 1e-9))
    merged = merge_osm_xml(bodies, bbox)
    atomic_write(out.with_name(out.name + ".json"), (json.dumps(ident, indent=1) + "\n").encode())
    _store(out, merged)
    for i in range(len(tiles)):
        for suffix in ("", ".sha256"):
            (parts_dir / f"{i:05d}.osm{suffix}").unlink(missing_ok=True)
    try:
        parts_dir.rmdir()
    except OSError:
        pass
    return out
