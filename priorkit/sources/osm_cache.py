"""A road-only, tiled cache of an OSM extract of any size: read once, streaming; a log loads its tiles.

:func:`ensure_road_cache` reads an extract once with pyosmium (its ``highway`` key filter and its
node-location index, disk-backed for large extracts), splits and classifies the road ways exactly as the
direct read does (:class:`~priorkit.sources.osm.RoadScan`), and streams them in batches of
:data:`BATCH_PIECES` way pieces into a Parquet dataset partitioned by Web Mercator tile at
:data:`TILE_ZOOM` (pyarrow's ``write_dataset``)::

    CACHE/osm/roads/<stem>-<fingerprint[:16]>-v<CACHE_FORMAT_VERSION>/
        meta.json              what the extract holds: coverage, counts, tiles, every file's sha256
        tiles/<x>/<y>/*.parquet  one row per (way piece, tile it touches): piece, way_id, sd_class, lon, lat

A piece is written into every tile one of its segments' bounding boxes touches, so a query box sees every
piece with a segment in it; ``piece`` (the piece's ordinal in the extract) dedupes and orders the pieces
of several tiles, so the roads of a box come back in the extract's order, exactly as the direct read
gives them. Memory is bounded by a batch and the pyarrow writer's open files, not the extract.

The folder is keyed by the extract's fingerprint (:func:`extract_fingerprint`: size, mtime and the
sha256 of its first and last MiB) and the format version, so a changed extract or a new format is a new
folder. It is built under an exclusive lock (``<folder>.lock``; a second builder waits, then reuses it)
into a temporary folder renamed into place when complete, so no reader ever sees half a cache. Every
tile file is checked against its sha256 in ``meta.json`` when a process first loads it: a damaged tile is
an error naming the file, never wrong roads.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import shutil
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import osmium.version
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from priorkit.errors import OsmError
from priorkit.geometry.tiles import lonlat_to_global_px
from priorkit.sources.osm import OsmRoads, RoadScan, check_path, header_box, road_ways, unreadable

__all__ = [
    "CACHE_FORMAT_VERSION",
    "TILE_ZOOM",
    "RoadCache",
    "ensure_road_cache",
    "extract_fingerprint",
    "cache_folder",
    "tiles_of_bbox",
    "tiles_of_boxes",
]

log = logging.getLogger(__name__)

#: Bump when the layout or the meaning of a column changes: older folders are then ignored.
CACHE_FORMAT_VERSION = 1

#: Web Mercator zoom of the tiles (about 9.8 km at the equator, 7.5 km at Pittsburgh's latitude).
TILE_ZOOM = 12

#: Way pieces per streamed batch: the build's memory is about this many pieces, whatever the extract.
BATCH_PIECES = 20_000

#: Extracts at least this large get a disk-backed node-location index (``sparse_file_array``), and at
#: least :data:`DENSE_INDEX_BYTES` a ``dense_file_array`` (the planet); smaller ones pyosmium's
#: ``flex_mem``.
FILE_INDEX_BYTES = 512 << 20
DENSE_INDEX_BYTES = 8 << 30

#: The most vertices of loaded tiles a process keeps (about 16 bytes each), least recently used dropped.
MAX_CACHED_VERTICES = 8_000_000

#: Files the tile writer keeps open (each holds its unfinished row group in memory).
MAX_OPEN_FILES = 64

_FINGERPRINT_SPAN = 1 << 20

_SCHEMA = pa.schema(
    [
        ("piece", pa.int64()),
        ("way_id", pa.int64()),
        ("sd_class", pa.int8()),
        ("lon", pa.list_(pa.float64())),
        ("lat", pa.list_(pa.float64())),
        ("tx", pa.int32()),
        ("ty", pa.int32()),
    ]
)
_PARTITIONING = ds.partitioning(pa.schema([("tx", pa.int32()), ("ty", pa.int32())]))
_STATS = ("skipped_short", "dropped", "split_missing", "way_node_refs", "missing_node_refs", "missing_nodes", "hole_node_refs")


_FINGERPRINTS: dict[tuple[str, int, int], str] = {}


def extract_fingerprint(path: Path) -> str:
    """sha256 (hex) of an extract's size, mtime (ns) and its first and last MiB.

    Cheap for any size (2 MiB read), and it changes with any edit a tool makes (new mtime) and with any
    other file of the same name; a full hash would cost minutes on the planet. Memoized per process.
    """
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    hit = _FINGERPRINTS.get(key)
    if hit is not None:
        return hit
    h = hashlib.sha256(f"{st.st_size}:{st.st_mtime_ns}:".encode())
    with path.open("rb") as f:
        h.update(f.read(_FINGERPRINT_SPAN))
        if st.st_size > _FINGERPRINT_SPAN:
            f.seek(max(_FINGERPRINT_SPAN, st.st_size - _FINGERPRINT_SPAN))
            h.update(f.read(_FINGERPRINT_SPAN))
    _FINGERPRINTS[key] = digest = h.hexdigest()
    return digest


def cache_folder(path: Path, cache_dir: Path) -> Path:
    """Where the road cache of an extract lives (it may not exist yet)."""
    stem = path.name.split(".")[0] or "extract"
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in stem)[:64]
    return Path(cache_dir) / "osm" / "roads" / f"{safe}-{extract_fingerprint(path)[:16]}-v{CACHE_FORMAT_VERSION}"


def _tile_xy(lon: np.ndarray, lat: np.ndarray, zoom: int = TILE_ZOOM) -> tuple[np.ndarray, np.ndarray]:
    """Web Mercator tile (x, y) of points at ``zoom`` (clipped to the world), int32 arrays."""
    gx, gy = lonlat_to_global_px(lon, lat, zoom, 256)
    n = (1 << zoom) - 1
    tx = np.clip(np.floor(np.asarray(gx) / 256.0), 0, n).astype(np.int32)
    ty = np.clip(np.floor(np.asarray(gy) / 256.0), 0, n).astype(np.int32)
    return tx, ty


def tiles_of_bbox(bbox_lonlat: tuple[float, float, float, float], zoom: int = TILE_ZOOM) -> list[tuple[int, int]]:
    """Every tile (x, y) at ``zoom`` that a (min_lon, min_lat, max_lon, max_lat) box touches."""
    min_lon, min_lat, max_lon, max_lat = bbox_lonlat
    x0, y1 = _tile_xy(np.array([min_lon]), np.array([min_lat]), zoom)
    x1, y0 = _tile_xy(np.array([max_lon]), np.array([max_lat]), zoom)
    return [(x, y) for x in range(int(x0[0]), int(x1[0]) + 1) for y in range(int(y0[0]), int(y1[0]) + 1)]


def tiles_of_boxes(boxes_lonlat: np.ndarray, zoom: int = TILE_ZOOM) -> set[tuple[int, int]]:
    """Every tile (x, y) that one of the boxes [F, 4] (min_lon, min_lat, max_lon, max_lat) touches."""
    x0, y1 = _tile_xy(boxes_lonlat[:, 0], boxes_lonlat[:, 1], zoom)
    x1, y0 = _tile_xy(boxes_lonlat[:, 2], boxes_lonlat[:, 3], zoom)
    out: set[tuple[int, int]] = set()
    for a, b, c, d in set(zip(x0.tolist(), x1.tolist(), y0.tolist(), y1.tolist())):
        out.update((x, y) for x in range(a, b + 1) for y in range(c, d + 1))
    return out


def _piece_tiles(lon: np.ndarray, lat: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(piece, tx, ty) [R]: every tile each piece's segment boxes touch, unique, ordered by piece.

    ``lon``, ``lat`` [V]; ``offsets`` [N + 1] (every piece has >= 2 vertices).
    """
    tx, ty = _tile_xy(lon, lat)
    n = offsets.shape[0] - 1
    counts = np.diff(offsets) - 1
    seg_piece = np.repeat(np.arange(n, dtype=np.int64), counts)
    start = np.repeat(offsets[:-1] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(seg_piece.size)
    x0, x1 = np.minimum(tx[start], tx[start + 1]), np.maximum(tx[start], tx[start + 1])
    y0, y1 = np.minimum(ty[start], ty[start + 1]), np.maximum(ty[start], ty[start + 1])
    single = (x0 == x1) & (y0 == y1)
    piece, px, py = [seg_piece[single]], [x0[single]], [y0[single]]
    for k in np.flatnonzero(~single).tolist():  # a segment across tile edges: every tile of its box
        xs, ys = np.meshgrid(np.arange(x0[k], x1[k] + 1), np.arange(y0[k], y1[k] + 1))
        piece.append(np.full(xs.size, seg_piece[k]))
        px.append(xs.ravel().astype(np.int32))
        py.append(ys.ravel().astype(np.int32))
    keys = np.unique(
        np.column_stack([np.concatenate(piece), np.concatenate(px).astype(np.int64), np.concatenate(py).astype(np.int64)]),
        axis=0,
    )
    return keys[:, 0], keys[:, 1].astype(np.int32), keys[:, 2].astype(np.int32)


class _Batcher:
    """Collects the pieces RoadScan emits and hands out Arrow batches of rows, one per (piece, tile)."""

    def __init__(self) -> None:
        self.next_piece = 0
        self.bounds = [math.inf, math.inf, -math.inf, -math.inf]
        self._reset()

    def _reset(self) -> None:
        self.lon: list[float] = []
        self.lat: list[float] = []
        self.counts: list[int] = []
        self.classes: list[int] = []
        self.way_ids: list[int] = []

    def emit(self, cls: int, way_id: int, lon: list[float], lat: list[float]) -> None:
        self.lon.extend(lon)
        self.lat.extend(lat)
        self.counts.append(len(lon))
        self.classes.append(cls)
        self.way_ids.append(way_id)

    def __len__(self) -> int:
        return len(self.counts)

    def flush(self) -> pa.RecordBatch | None:
        if not self.counts:
            return None
        lon = np.asarray(self.lon, dtype=np.float64)
        lat = np.asarray(self.lat, dtype=np.float64)
        offsets = np.concatenate([[0], np.cumsum(np.asarray(self.counts, dtype=np.int64))])
        way_id = np.asarray(self.way_ids, dtype=np.int64)
        classes = np.asarray(self.classes, dtype=np.int8)
        first = self.next_piece
        self.next_piece += len(self.counts)
        self.bounds = [
            min(self.bounds[0], float(lon.min())), min(self.bounds[1], float(lat.min())),
            max(self.bounds[2], float(lon.max())), max(self.bounds[3], float(lat.max())),
        ]
        self._reset()
        piece, tx, ty = _piece_tiles(lon, lat, offsets)
        off = pa.array(offsets.astype(np.int32))  # a batch's vertices stay far below 2**31
        take = pa.array(piece)
        return pa.RecordBatch.from_arrays(
            [
                pa.array(piece + first),
                pa.array(way_id[piece]),
                pa.array(classes[piece]),
                pa.ListArray.from_arrays(off, pa.array(lon)).take(take),
                pa.ListArray.from_arrays(off, pa.array(lat)).take(take),
                pa.array(tx),
                pa.array(ty),
            ],
            schema=_SCHEMA,
        )


def _location_index(path: Path, work: Path) -> str:
    """pyosmium's node-location index for an extract: in memory, or a file in ``work`` for large ones."""
    size = path.stat().st_size
    if size >= DENSE_INDEX_BYTES:
        return f"dense_file_array,{work / 'nodes.idx'}"
    if size >= FILE_INDEX_BYTES:
        return f"sparse_file_array,{work / 'nodes.idx'}"
    return "flex_mem"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _build(path: Path, work: Path) -> dict[str, Any]:
    """Stream the extract's road ways into ``work/tiles``; returns the meta (written by the caller)."""
    t0 = time.perf_counter()
    scan = RoadScan()
    batcher = _Batcher()
    index = _location_index(path, work)

    def batches() -> Iterator[pa.RecordBatch]:
        for way in road_ways(path, index):
            scan.add_way(way, batcher.emit)
            if len(batcher) >= BATCH_PIECES:
                batch = batcher.flush()
                if batch is not None:
                    yield batch
        batch = batcher.flush()
        if batch is not None:
            yield batch

    try:
        box = header_box(path)
        ds.write_dataset(
            batches(),
            work / "tiles",
            schema=_SCHEMA,
            format="parquet",
            partitioning=_PARTITIONING,
            basename_template="part-{i}.parquet",
            max_partitions=1 << 24,
            max_open_files=MAX_OPEN_FILES,
            existing_data_behavior="error",
            file_options=ds.ParquetFileFormat().make_write_options(compression="zstd"),
            use_threads=False,  # rows keep their order within a tile
        )
    except OsmError:
        raise
    except Exception as exc:  # libosmium's errors: a bad file
        raise unreadable(path, exc) from None
    finally:
        (work / "nodes.idx").unlink(missing_ok=True)
    pieces = batcher.next_piece
    if box is not None:
        bounds, source = list(box), "header"
    elif pieces:
        bounds, source = batcher.bounds, "nodes"
    else:
        raise OsmError(f"OSM extract {path} holds no road ways and no bounding box; check that it is the right file")
    tiles_dir = work / "tiles"
    files = {p.relative_to(work).as_posix(): _sha256(p) for p in sorted(tiles_dir.rglob("*.parquet"))} if tiles_dir.exists() else {}
    tiles = sorted({tuple(int(v) for v in rel.split("/")[1:3]) for rel in files})
    scan.log_summary(path, pieces)
    st = path.stat()
    return {
        "format_version": CACHE_FORMAT_VERSION,
        "fingerprint": extract_fingerprint(path),
        "extract": path.name,
        "size": st.st_size,
        "mtime_ns": st.st_mtime_ns,
        "zoom": TILE_ZOOM,
        "bounds_lonlat": bounds,
        "bounds_source": source,
        "pieces": pieces,
        "skipped_short": scan.skipped,
        "dropped": scan.dropped,
        "split_missing": scan.split,
        "way_node_refs": scan.refs,
        "missing_node_refs": scan.missing_refs,
        "missing_nodes": len(scan.missing_ids),
        "hole_node_refs": scan.holes,
        "road_ways": scan.road_ways,
        "node_index": index.split(",")[0],
        "tiles": [list(t) for t in tiles],
        "files": files,
        "reader": f"pyosmium {osmium.version.pyosmium_release}",
        "build_s": round(time.perf_counter() - t0, 3),
    }


def _read_meta(folder: Path) -> dict[str, Any] | None:
    """A complete cache folder's meta, or None where there is none (yet)."""
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise OsmError(
            f"OSM road cache {folder}/meta.json cannot be read ({exc}); delete the folder {folder} to rebuild it"
        ) from None
    if meta.get("format_version") != CACHE_FORMAT_VERSION:
        return None
    return meta


@contextlib.contextmanager
def _build_lock(folder: Path) -> Iterator[None]:
    """An exclusive OS lock beside the cache folder (waits for another builder; dies with the process)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    lock_path = folder.parent / f"{folder.name}.lock"
    with lock_path.open("a") as f:
        try:
            import fcntl
        except ImportError:  # no POSIX locks: the atomic rename alone keeps readers safe
            yield
            return
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def ensure_road_cache(path: str | Path, cache_dir: str | Path) -> "RoadCache":
    """The road cache of an extract, built first if it is not there (see the module docstring).

    Raises:
        OsmError: the extract is missing, empty or unreadable, or the cache's meta is damaged.
    """
    path = Path(path)
    check_path(path)
    folder = cache_folder(path, Path(cache_dir))
    meta = _read_meta(folder)
    if meta is None:
        with _build_lock(folder):
            meta = _read_meta(folder)  # another process may have built it while we waited
            if meta is None:
                if folder.exists():  # a folder without meta: not ours to trust
                    shutil.rmtree(folder)
                work = folder.parent / f".tmp-{folder.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
                work.mkdir(parents=True)
                try:
                    log.info("building the OSM road cache of %s in %s (read once)", path.name, folder)
                    meta = _build(path, work)
                    (work / "meta.json").write_text(json.dumps(meta, indent=1))
                    os.rename(work, folder)
                except BaseException:
                    shutil.rmtree(work, ignore_errors=True)
                    raise
                log.info(
                    "OSM road cache of %s: %d way pieces in %d tiles, built in %.1f s",
                    path.name, meta["pieces"], len(meta["tiles"]), meta["build_s"],
                )
    files: dict[tuple[int, int], list[str]] = {}
    for name in sorted(meta["files"]):
        parts = name.split("/")
        files.setdefault((int(parts[1]), int(parts[2])), []).append(name)
    return RoadCache(path=path, folder=folder, meta=meta, tiles=frozenset(tuple(t) for t in meta["tiles"]), files=files)


@dataclass(frozen=True)
class _Tile:
    piece: np.ndarray
    way_id: np.ndarray
    sd_class: np.ndarray
    offsets: np.ndarray
    lonlat: np.ndarray


_TILES: "OrderedDict[tuple[str, int, int], _Tile]" = OrderedDict()
_TILE_VERTICES = [0]


@dataclass(frozen=True)
class RoadCache:
    """A built road cache: the extract's coverage and counts (``meta``) and its tiles on disk."""

    path: Path
    folder: Path
    meta: dict[str, Any]
    tiles: frozenset[tuple[int, int]]
    files: dict[tuple[int, int], list[str]]  # each tile's files (relative to ``folder``)

    @property
    def bounds_lonlat(self) -> tuple[float, float, float, float]:
        b = self.meta["bounds_lonlat"]
        return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))

    def roads(
        self, bbox_lonlat: tuple[float, float, float, float] | None, tiles: "set[tuple[int, int]] | None" = None
    ) -> OsmRoads:
        """The way pieces in the tiles a box touches (None: no piece), or in ``tiles`` where given, deduped
        and in the extract's order, with the whole extract's coverage and counts.

        Raises:
            OsmError: a tile file is missing or fails its sha256 (the message names it).
        """
        if tiles is not None:
            wanted = sorted(tiles)
        else:
            wanted = list(tiles_of_bbox(bbox_lonlat)) if bbox_lonlat is not None else []
        loaded = [self._tile(t) for t in wanted if t in self.tiles]
        if loaded:
            piece = np.concatenate([t.piece for t in loaded])
            counts = np.concatenate([np.diff(t.offsets) for t in loaded])
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
            all_lonlat = np.concatenate([t.lonlat for t in loaded])
            _, rows = np.unique(piece, return_index=True)  # ascending piece ordinal: the extract's order
            way_id = np.concatenate([t.way_id for t in loaded])[rows]
            sd_class = np.concatenate([t.sd_class for t in loaded])[rows].astype(np.int8)
            c = counts[rows]
            idx = np.repeat(starts[rows] - np.concatenate([[0], np.cumsum(c)[:-1]]), c) + np.arange(int(c.sum()))
            lonlat = all_lonlat[idx]
            offsets = np.concatenate([[0], np.cumsum(c)]).astype(np.int64)
        else:
            way_id = np.zeros(0, np.int64)
            sd_class = np.zeros(0, np.int8)
            lonlat = np.zeros((0, 2))
            offsets = np.zeros(1, np.int64)
        m = self.meta
        return OsmRoads(
            path=self.path,
            lonlat=lonlat,
            offsets=offsets,
            sd_class=sd_class,
            way_id=way_id,
            bounds_lonlat=self.bounds_lonlat,
            bounds_source=m["bounds_source"],
            skipped_short=m["skipped_short"],
            dropped=m["dropped"],
            split_missing=m["split_missing"],
            way_node_refs=m["way_node_refs"],
            missing_node_refs=m["missing_node_refs"],
            missing_nodes=m["missing_nodes"],
            hole_node_refs=m["hole_node_refs"],
            extract_ways=int(m["pieces"]),
        )

    def _tile(self, tile: tuple[int, int]) -> _Tile:
        key = (str(self.folder), tile[0], tile[1])
        hit = _TILES.get(key)
        if hit is not None:
            _TILES.move_to_end(key)
            return hit
        prefix = f"tiles/{tile[0]}/{tile[1]}/"
        names = self.files.get(tile, [])
        tables = []
        for name in names:
            file = self.folder / name
            try:
                ok = _sha256(file) == self.meta["files"][name]
            except OSError:
                ok = False
            if not ok:
                raise OsmError(
                    f"OSM road cache file {file} is missing or damaged (its sha256 does not match {self.folder}/meta.json); "
                    f"delete the folder {self.folder} and rerun to rebuild it from {self.path.name}"
                )
            try:
                tables.append(pq.read_table(file, columns=["piece", "way_id", "sd_class", "lon", "lat"]))
            except Exception as exc:  # pyarrow's errors on a file that passed its sha256: a bug, named
                raise OsmError(f"OSM road cache file {file} cannot be read ({exc}); delete the folder {self.folder} to rebuild it") from None
        table = pa.concat_tables(tables) if tables else pa.table({"piece": pa.array([], pa.int64())})
        if table.num_rows:
            lon = table.column("lon").combine_chunks()
            lat = table.column("lat").combine_chunks()
            offsets = lon.offsets.to_numpy().astype(np.int64)
            if not np.array_equal(offsets, lat.offsets.to_numpy()):
                raise OsmError(f"OSM road cache tile {prefix} in {self.folder} is inconsistent; delete the folder to rebuild it")
            item = _Tile(
                piece=table.column("piece").to_numpy(),
                way_id=table.column("way_id").to_numpy(),
                sd_class=table.column("sd_class").to_numpy().astype(np.int8),
                offsets=offsets - offsets[0],
                lonlat=np.column_stack([lon.flatten().to_numpy(), lat.flatten().to_numpy()]),
            )
        else:
            item = _Tile(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros(1, np.int64), np.zeros((0, 2)))
        _TILES[key] = item
        _TILE_VERTICES[0] += item.lonlat.shape[0]
        while _TILE_VERTICES[0] > MAX_CACHED_VERTICES and len(_TILES) > 1:
            _, old = _TILES.popitem(last=False)
            _TILE_VERTICES[0] -= old.lonlat.shape[0]
        return item
