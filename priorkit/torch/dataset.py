"""PyTorch datasets over priorkit shards, the batch collation, and SourceDropout.

- :class:`PriorDataset`: map-style, random access by (shard, row group). ``__init__`` reads only the
  manifest and each shard's footer / summary and keeps plain Python values: nothing unpicklable. Files
  are opened lazily in the process that reads them (each DataLoader worker opens its own; a forked copy
  notices the new pid and reopens), and the last few decoded row groups are cached per process.
- :class:`PriorIterableDataset`: the same samples streamed, the (shard, row group) units split
  deterministically by distributed rank and DataLoader worker, optionally shuffled per epoch.
- :func:`collate_priors`: stacks samples into the batch contract (DESIGN.md), padding polylines and
  ground-truth elements to the batch's largest N / M with masks.
- :class:`SourceDropout`: drops one present source per encoder (vector: hd / sd; raster: satellite /
  sd_raster) with probability p, seeded, updating ``present`` and the masks (the paper's SourceDropout).

One sample (``PriorDataset[i]``) is a dict: ``hd_points`` / ``sd_points`` [N, P, 2] float32 (ego frame,
metres), ``hd_class`` / ``sd_class`` [N] int64, ``hd_mask`` / ``sd_mask`` [N] bool; ``satellite`` /
``sd_raster`` [3, H, W] uint8 (zeros when absent; the encoded bytes or None with
``decode_images=False``); ``present`` [4] bool (hd, sd, satellite, sd_raster); ``gt_points`` [M, Q, 2]
float32 resampled by arc length to Q = ``gt_points`` points, ``gt_class`` [M] int64, ``gt_mask`` [M]
bool, ``gt_present`` [] bool; ``log_id`` str, ``frame_index`` int, ``timestamp_ns`` int, ``split``
str | None; schema v1.1: ``sample_token`` str | None (nuScenes key frames), the ego state
``ego_future`` [K, 2] float32 (ego frame, metres), ``ego_future_valid`` [K] bool, ``ego_velocity`` [2],
``ego_acceleration`` [2] float32 (ego frame), ``ego_yaw_rate`` [] float32 (rad/s), ``command`` str | None,
``ego_present`` [] bool and ``ego_absent_reason`` str | None; ``absent_reason`` {hd, sd, satellite, sd_raster,
gt: str | None} (why each is absent, None where present) (a frame without ego state, or a v1.0 shard:
K = 0, zeros, ``ego_present`` false, the reason). An absent source has N = 0 (so after collation its mask is all false) and ``present`` false.
A prior not in ``priors`` has no data keys and ``present`` false.
"""

from __future__ import annotations

import bisect
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from priorkit.config import EgoWindow
from priorkit.errors import PriorkitError, SchemaError, ShardError
from priorkit.geometry.polylines import resample_pieces
from priorkit.priors.base import PRIOR_NAMES
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import ShardEntry, load_manifest, output_folder
from priorkit.shards.schema import EGO_COLUMNS, NO_EGO_IN_V1_0
from priorkit.storage import Location, ShardCache, is_uri, location

__all__ = ["PriorDataset", "PriorIterableDataset", "collate_priors", "SourceDropout", "ENCODERS"]

#: The sources of each UMPE encoder, as indices into ``present`` (hd, sd, satellite, sd_raster).
ENCODERS: tuple[tuple[int, int], ...] = ((0, 1), (2, 3))
_VECTOR = ("hd", "sd")
_RASTER = ("satellite", "sd_raster")
_BASE_COLUMNS = ["log_id", "frame_index", "timestamp_ns", "split", "present", "absent_reason", "gt_points", "gt_class"]
#: ``absent_reason`` of a prior a dataset was told not to read.
NOT_READ = "not read (not in the reader's priors)"


# ------------------------------------------------------------------------------------------ shards
@dataclass(frozen=True)
class _Shard:
    """One shard as the index knows it (plain values only: picklable)."""

    path: str
    name: str
    format: str
    sha256: str
    rows: tuple[int, ...]  # frames per row group


@dataclass
class _Block:
    """One decoded row group, columnar (numpy), ready to slice per sample."""

    n: int
    log_id: list[str]
    frame_index: np.ndarray
    timestamp_ns: np.ndarray
    split: list[str | None]
    present: np.ndarray  # [n, 5] bool: hd, sd, satellite, sd_raster, gt
    absent_reason: list[dict[str, str | None]]
    vec: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # src -> (row offsets, points [K,P,2], classes [K])
    gt: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # row offsets, points [M,Q,2], classes, valid
    images: dict[str, list[bytes | None]]
    #: schema v1.1 (None-filled for v1.0 shards): per row, the sample token and the ego state columns
    sample_token: list[str | None] | None = None
    ego: dict[str, Any] | None = None
    ego_reason: list[str | None] | None = None


#: The schema v1.1 columns a sample carries as they are (read where the shard has them).
_V11_COLUMNS = ["sample_token", *EGO_COLUMNS, "ego_absent_reason"]


def _counts_to_offsets(counts: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def _list_lengths(arr: Any) -> np.ndarray:
    return arr.value_lengths().fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)


def _block_from_table(table: Any, p: int, q: int, priors: Sequence[str]) -> _Block:
    """Decode an Arrow table of schema v1 (one row group) into a :class:`_Block`."""
    n = table.num_rows

    def col(name: str) -> Any:
        return table.column(name).combine_chunks()

    present_arr = col("present")
    present = np.stack(
        [present_arr.field(k).to_numpy(zero_copy_only=False) for k in (*PRIOR_NAMES, "gt")], axis=1
    ).astype(bool)
    vec = {}
    for src in _VECTOR:
        if src not in priors:
            continue
        pts_arr, cls_arr = col(f"{src}_points"), col(f"{src}_class")
        offsets = _counts_to_offsets(_list_lengths(pts_arr))
        pts = pts_arr.flatten().flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, p, 2)
        cls = cls_arr.flatten().to_numpy(zero_copy_only=False).astype(np.int64)
        if cls.shape[0] != pts.shape[0] or not np.array_equal(_counts_to_offsets(_list_lengths(cls_arr)), offsets):
            raise ShardError(f"{src}_points and {src}_class disagree in length")
        vec[src] = (offsets, pts, cls)
    gt_arr = col("gt_points")
    row_off = _counts_to_offsets(_list_lengths(gt_arr))
    elems = gt_arr.flatten()
    vcounts = _list_lengths(elems)
    verts = elems.flatten().flatten().to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, 2)
    valid = vcounts > 0
    gt_pts = np.zeros((vcounts.shape[0], q, 2), np.float32)
    if valid.any():
        gt_pts[valid] = resample_pieces(verts, _counts_to_offsets(vcounts[valid]), q).astype(np.float32)
    gt_cls = col("gt_class").flatten().to_numpy(zero_copy_only=False).astype(np.int64)
    if gt_cls.shape[0] != vcounts.shape[0]:
        raise ShardError("gt_points and gt_class disagree in length")
    images = {k: col(k).to_pylist() for k in _RASTER if k in priors}
    names = set(table.column_names)
    ego = _ego_block(col) if "ego_future" in names else None
    return _Block(
        n=n,
        log_id=col("log_id").to_pylist(),
        frame_index=col("frame_index").to_numpy(zero_copy_only=False).astype(np.int64),
        timestamp_ns=col("timestamp_ns").to_numpy(zero_copy_only=False).astype(np.int64),
        split=col("split").to_pylist(),
        present=present,
        absent_reason=col("absent_reason").to_pylist(),
        vec=vec,
        gt=(row_off, gt_pts, gt_cls, valid),
        images=images,
        sample_token=col("sample_token").to_pylist() if "sample_token" in names else None,
        ego=ego,
        ego_reason=col("ego_absent_reason").to_pylist() if "ego_absent_reason" in names else None,
    )


def _ego_block(col: Any) -> dict[str, Any]:
    """The v1.1 ego columns of a row group as arrays: ``has`` [n], ``offsets`` [n + 1] into ``future``
    [W, 2] / ``valid`` [W], ``velocity`` / ``acceleration`` [n, 2] and ``yaw_rate`` [n] (zeros where
    null), ``command`` [n] (list)."""
    fut = col("ego_future")
    has = ~fut.is_null().to_numpy(zero_copy_only=False)
    n = has.shape[0]

    def pairs(name: str) -> np.ndarray:
        out = np.zeros((n, 2), np.float32)
        out[has] = col(name).flatten().to_numpy(zero_copy_only=False).reshape(-1, 2)
        return out

    return {
        "has": has,
        "offsets": _counts_to_offsets(_list_lengths(fut)),
        "future": fut.flatten().flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, 2),
        "valid": col("ego_future_valid").flatten().to_numpy(zero_copy_only=False).astype(bool),
        "velocity": pairs("ego_velocity"),
        "acceleration": pairs("ego_acceleration"),
        "yaw_rate": col("ego_yaw_rate").fill_null(0.0).to_numpy(zero_copy_only=False).astype(np.float32),
        "command": col("command").to_pylist(),
    }


def _decode_image(data: bytes, h: int, w: int, where: str) -> torch.Tensor:
    """PNG / JPEG bytes -> [3, H, W] uint8 RGB (a channel-first view of the decoded HWC array)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), _IMREAD_RGB)
    if img is None or img.shape != (h, w, 3):
        got = "undecodable" if img is None else "x".join(map(str, img.shape))
        raise ShardError(f"{where}: image is {got}, not a {w}x{h} RGB PNG/JPEG; re-extract the shard")
    if _IMREAD_RGB == 1:  # older OpenCV: BGR
        img = img[:, :, ::-1]
    return torch.from_numpy(np.ascontiguousarray(img) if _IMREAD_RGB == 1 else img).permute(2, 0, 1)


def _imread_rgb() -> int:
    try:
        import cv2

        return int(getattr(cv2, "IMREAD_COLOR_RGB", cv2.IMREAD_COLOR))
    except ImportError:  # pragma: no cover - opencv is a base dependency
        return 1


_IMREAD_RGB = _imread_rgb()


def _nearest_first(points: np.ndarray, keep: int) -> np.ndarray:
    """Indices (in their original order) of the ``keep`` polylines nearest to the ego."""
    dist = np.linalg.norm(points, axis=-1).min(axis=-1)
    return np.sort(np.argsort(dist, kind="stable")[:keep])


class _Local:
    """Per-process state: open files and decoded row groups (never pickled)."""

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.files: OrderedDict[str, Any] = OrderedDict()
        self.blocks: OrderedDict[tuple[int, int], _Block] = OrderedDict()
        self.verified: set[str] = set()


# ------------------------------------------------------------------------------------------ dataset
class PriorDataset(Dataset):
    """Map-style dataset over the shards of an output folder: one sample per frame (see module doc).

    Args:
        root_or_manifest: the output folder of ``priorkit extract``, or its ``__priorkit__/manifest.json``.
        priors: which priors to read, a subset of ("hd", "sd", "satellite", "sd_raster"); the others are
            not read and are reported absent.
        max_polylines: keep at most this many polylines per vector prior (the ones nearest to the ego,
            in their stored order); None keeps all.
        decode_images: decode the rasters to [3, H, W] uint8 tensors (RGB); else return the encoded bytes.
        gt_points: Q, the points each ground-truth element is resampled to (by arc length).
        skip_corrupt: a shard or row group that cannot be read is skipped and counted (:attr:`skipped`)
            instead of raising; a skipped sample is replaced by one of the next readable row group.
        format: "parquet" or "mcap" to read that format; None prefers Parquet where a shard has both.
        verify_sha256: check each shard's sha256 against the manifest the first time a process opens it
            (catches damage that decodes without error).
        cache_row_groups: decoded row groups kept per process.
        shard_cache_dir, shard_cache_bytes: for a folder on an object store (``s3://...``), where downloaded
            shards are kept (default ``~/.cache/priorkit/shards``) and how many bytes at most (least recently
            used evicted): each shard is downloaded once, sha256-checked, then read locally.

    Raises:
        ShardError: no manifest, no shard, or (without ``skip_corrupt``) a shard whose footer cannot be read.
        SchemaError: a shard of another major schema version, or shards of different windows.
    """

    #: Parquet files kept open per process (least recently used closed first); PriorStore sets its own.
    _max_open_files: int = 16

    def __init__(
        self,
        root_or_manifest: str | Path,
        priors: Sequence[str] = PRIOR_NAMES,
        max_polylines: int | None = None,
        decode_images: bool = True,
        gt_points: int = 20,
        skip_corrupt: bool = False,
        format: str | None = None,
        verify_sha256: bool = True,
        cache_row_groups: int = 8,
        shard_cache_dir: str | Path | None = None,
        shard_cache_bytes: int = 4 << 30,
    ) -> None:
        if is_uri(str(root_or_manifest)):  # a folder on an object store: shards are downloaded as needed
            root = output_folder(str(root_or_manifest))
        else:
            path = Path(root_or_manifest)
            root = output_folder(path)
            if root == path and path.is_file():  # a file beside the manifest (as before): its folder
                root = path.parent
        self._folder = location(str(root))
        self._shard_cache = ShardCache(self._folder, Path(shard_cache_dir) if shard_cache_dir else None, shard_cache_bytes)
        priors = tuple(priors)
        unknown = [p for p in priors if p not in PRIOR_NAMES]
        if unknown:
            raise ValueError(f"priors {unknown} are not among {PRIOR_NAMES}")
        if max_polylines is not None and max_polylines < 0:
            raise ValueError(f"max_polylines must be >= 0 or None, got {max_polylines}")
        if gt_points < 2:
            raise ValueError(f"gt_points must be >= 2, got {gt_points}")
        if format not in (None, "parquet", "mcap"):
            raise ValueError(f"format must be 'parquet', 'mcap' or None, got {format!r}")
        self.root = self._folder.display()
        self.priors = priors
        self.max_polylines = max_polylines
        self.decode_images = decode_images
        self.gt_points = gt_points
        self.skip_corrupt = skip_corrupt
        self.verify_sha256 = verify_sha256
        self.cache_row_groups = max(1, cache_row_groups)
        #: (shard name, row group or None, reason) of everything skipped in this process.
        self.skipped: list[tuple[str, int | None, str]] = []
        manifest = load_manifest(root)
        entries = self._choose(list(manifest.shards.values()), format)
        if not entries:
            raise ShardError(f"{root} lists no {format or 'Parquet or MCAP'} shard; run `priorkit extract` first")
        self.shards: list[_Shard] = []
        window: dict[str, Any] | None = None
        for entry in entries:
            try:
                shard, md = self._open_layout(self._folder, entry)
            except PriorkitError as exc:
                if self.skip_corrupt and not isinstance(exc, SchemaError):
                    self.skipped.append((entry.name, None, str(exc)))
                    continue
                raise
            w = {k: md["window"][k] for k in ("length_m", "width_m", "resolution_m", "points_per_polyline")}
            if window is not None and w != window:
                raise SchemaError(f"shard {shard.path} has window {w}, the others {window}; read them separately")
            window = w
            self.shards.append(shard)
        if not self.shards:
            raise ShardError(f"no readable shard in {root}: {self.skipped}")
        assert window is not None
        win = EgoWindow(**window)
        self.points_per_polyline, self.height, self.width = win.points_per_polyline, win.height_px, win.width_px
        units = [(s, g, rows) for s, shard in enumerate(self.shards) for g, rows in enumerate(shard.rows)]
        self._units: list[tuple[int, int]] = [(s, g) for s, g, _ in units]
        self._unit_rows: list[int] = [rows for _, _, rows in units]
        self._starts: list[int] = list(np.concatenate([[0], np.cumsum(self._unit_rows)]).astype(int))
        self._local: _Local | None = None
        self._splits: list[str | None] | None = None

    # ---------------------------------------------------------------------------------- index
    @staticmethod
    def _choose(entries: list[ShardEntry], fmt: str | None) -> list[ShardEntry]:
        by_stem: dict[str, dict[str, ShardEntry]] = {}
        for e in entries:
            by_stem.setdefault(e.name.rsplit("/", 1)[-1].rsplit(".", 1)[0], {})[e.format] = e
        out = []
        for stem in sorted(by_stem):
            formats = by_stem[stem]
            pick = formats.get(fmt) if fmt else formats.get("parquet") or formats.get("mcap")
            if pick is not None:
                out.append(pick)
        return out

    @staticmethod
    def _open_layout(where: Location, entry: ShardEntry) -> tuple[_Shard, dict[str, Any]]:
        root = where.display()
        path = where.display(entry.name)
        if not where.is_file(entry.name):
            raise ShardError(f"shard {path} is listed in the manifest but missing; rerun `priorkit extract`")
        if entry.format == "mcap":
            from priorkit.shards.mcap import read_mcap_layout

            source = where.source(entry.name)
            try:
                layout = read_mcap_layout(source, where=path)
            finally:
                if not isinstance(source, str):
                    source.close()
            md, rows = layout.metadata, layout.rows
        else:
            import pyarrow.parquet as pq

            from priorkit.shards.schema import read_metadata

            try:
                source = where.source(entry.name)
                try:
                    meta = pq.read_metadata(source)
                finally:
                    if not isinstance(source, str):
                        source.close()
                rows = tuple(meta.row_group(g).num_rows for g in range(meta.num_row_groups))
                md = read_metadata(meta.schema.to_arrow_schema(), str(path))
            except PriorkitError:
                raise
            except Exception as exc:  # a truncated footer can make pyarrow raise various errors
                raise ShardError(
                    f"shard {path} cannot be opened ({type(exc).__name__}: {exc}); it is truncated or corrupt: "
                    f"run `priorkit validate {root}`"
                ) from None
        if sum(rows) != entry.frames:
            raise ShardError(
                f"shard {path} holds {sum(rows)} frames, the manifest says {entry.frames}; run `priorkit validate {root}`"
            )
        return _Shard(str(path), entry.name, entry.format, entry.sha256, tuple(rows)), md

    def __len__(self) -> int:
        return self._starts[-1]

    @property
    def units(self) -> list[tuple[int, int]]:
        """The (shard, row group) units of random access, in order."""
        return list(self._units)

    def unit_rows(self, unit: int) -> int:
        """Frames in a unit."""
        return self._unit_rows[unit]

    def locate(self, index: int) -> tuple[int, int]:
        """(unit, row within it) of sample ``index``."""
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} out of range for {len(self)} frames")
        unit = bisect.bisect_right(self._starts, index) - 1
        return unit, index - self._starts[unit]

    @property
    def splits(self) -> list[str | None]:
        """The ``split`` of every sample, in order (reads only that column, once)."""
        if self._splits is None:
            import pyarrow.parquet as pq

            out: list[str | None] = []
            for s, shard in enumerate(self.shards):
                if shard.format == "parquet":
                    try:
                        out.extend(pq.read_table(self._source(shard), columns=["split"]).column("split").to_pylist())
                    except Exception as exc:  # a damaged file can make pyarrow raise anything
                        raise ShardError(f"shard {shard.path}: its split column cannot be read ({exc}); "
                                         f"run `priorkit validate {self.root}`") from None
                else:
                    for u, (s2, _g) in enumerate(self._units):
                        if s2 == s:
                            out.extend(self._block(u).split)
            self._splits = out
        return self._splits

    @property
    def skip_count(self) -> int:
        """Shards and row groups skipped so far in this process."""
        return len(self.skipped)

    # ---------------------------------------------------------------------------------- reading
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_local"] = None  # open files and caches stay in their process
        return state

    def _state(self) -> _Local:
        if self._local is None or self._local.pid != os.getpid():
            self._local = _Local()
        return self._local

    def _where(self, unit: int) -> str:
        s, g = self._units[unit]
        return f"shard {self.shards[s].path} row group {g}"

    def _read_table(self, unit: int) -> Any:
        s, g = self._units[unit]
        shard = self.shards[s]
        local = self._state()
        file = self._local_file(shard)
        if self.verify_sha256 and shard.path not in local.verified:
            if file != shard.path:  # downloaded into the shard cache: checked against the sha256 as it came
                pass
            elif sha256_of_file(Path(file)) != shard.sha256:
                raise ShardError(
                    f"{self._where(unit)}: the shard's sha256 does not match the manifest (the file is damaged); "
                    f"run `priorkit validate {self.root}` and re-extract it"
                )
            local.verified.add(shard.path)
        if shard.format == "mcap":
            from priorkit.shards.mcap import read_mcap_shard

            return read_mcap_shard(Path(file), row_group=g)[0]
        import pyarrow.parquet as pq

        pf = local.files.get(shard.path)
        if pf is None:
            pf = pq.ParquetFile(file, page_checksum_verification=True)
            local.files[shard.path] = pf
            while len(local.files) > self._max_open_files:
                local.files.popitem(last=False)
        else:
            local.files.move_to_end(shard.path)
        columns = list(_BASE_COLUMNS)
        for src in self.priors:
            columns += [f"{src}_points", f"{src}_class"] if src in _VECTOR else [src]
        names = set(pf.schema_arrow.names)
        columns += [c for c in _V11_COLUMNS if c in names]  # schema v1.1; a v1.0 shard has none
        return pf.read_row_group(g, columns=columns)

    def _local_file(self, shard: _Shard) -> str:
        """The local file of a shard: its own path, or its copy in the bounded shard cache (downloaded and
        sha256-checked the first time, for a folder on an object store)."""
        if self._folder.is_local:
            return shard.path
        return str(self._shard_cache.fetch(shard.name, shard.sha256, shard.format))

    def _source(self, shard: _Shard) -> Any:
        """What pyarrow opens to read a few columns of a shard: its path, or the remote object (range reads)."""
        return shard.path if self._folder.is_local else self._folder.open_input(shard.name)

    def _block(self, unit: int) -> _Block:
        """The decoded row group ``unit`` (cached); ShardError naming shard and row group on failure."""
        local = self._state()
        block = local.blocks.get(self._units[unit])
        if block is not None:
            local.blocks.move_to_end(self._units[unit])
            return block
        try:
            table = self._read_table(unit)
            block = _block_from_table(table, self.points_per_polyline, self.gt_points, self.priors)
        except ShardError as exc:
            msg = str(exc)
            raise ShardError(msg if "row group" in msg else f"{self._where(unit)}: {msg}") from None
        except Exception as exc:  # a damaged file can make the readers raise anything
            raise ShardError(
                f"{self._where(unit)} cannot be read ({type(exc).__name__}: {exc}); the file is truncated or "
                f"corrupt: run `priorkit validate {self.root}` and re-extract it"
            ) from None
        if block.n != self._unit_rows[unit]:
            raise ShardError(f"{self._where(unit)} holds {block.n} frames, its footer says {self._unit_rows[unit]}")
        local.blocks[self._units[unit]] = block
        while len(local.blocks) > self.cache_row_groups:
            local.blocks.popitem(last=False)
        return block

    def _skip(self, unit: int, exc: ShardError) -> None:
        s, g = self._units[unit]
        key = (self.shards[s].name, g, str(exc))
        if key not in self.skipped:
            self.skipped.append(key)

    def __getitem__(self, index: int) -> dict[str, Any]:
        unit, row = self.locate(index)
        try:
            return self.sample(unit, row)
        except ShardError as exc:
            if not self.skip_corrupt:
                raise
            self._skip(unit, exc)
        for step in range(1, len(self._units)):  # the next readable row group stands in
            other = (unit + step) % len(self._units)
            try:
                return self.sample(other, row % self._unit_rows[other])
            except ShardError as exc:
                self._skip(other, exc)
        raise ShardError(f"no readable row group left in {self.root}; run `priorkit validate {self.root}`")

    def sample(self, unit: int, row: int) -> dict[str, Any]:
        """The sample at ``row`` of unit ``unit`` (see the module doc for its keys)."""
        block = self._block(unit)
        pres = block.present[row]
        out: dict[str, Any] = {}
        present = np.zeros(4, bool)
        for j, src in enumerate(PRIOR_NAMES):
            if src not in self.priors:
                continue
            present[j] = pres[j]
            if src in _VECTOR:
                offsets, pts, cls = block.vec[src]
                a, b = offsets[row], offsets[row + 1]
                p_, c_ = pts[a:b], cls[a:b]
                if self.max_polylines is not None and p_.shape[0] > self.max_polylines:
                    keep = _nearest_first(p_, self.max_polylines)
                    p_, c_ = p_[keep], c_[keep]
                out[f"{src}_points"] = torch.from_numpy(p_.copy())
                out[f"{src}_class"] = torch.from_numpy(c_.copy())
                out[f"{src}_mask"] = torch.from_numpy(np.full(p_.shape[0], bool(pres[j])))
            else:
                data = block.images[src][row]
                if not self.decode_images:
                    out[src] = data if pres[j] else None
                elif pres[j] and data:
                    out[src] = _decode_image(data, self.height, self.width, f"{self._where(unit)} frame row {row} {src}")
                else:
                    out[src] = torch.from_numpy(np.zeros((3, self.height, self.width), np.uint8))
        row_off, gt_pts, gt_cls, valid = block.gt
        a, b = row_off[row], row_off[row + 1]
        out["gt_points"] = torch.from_numpy(gt_pts[a:b].copy())
        out["gt_class"] = torch.from_numpy(gt_cls[a:b].copy())
        out["gt_mask"] = torch.from_numpy(valid[a:b] & bool(pres[4]))
        out["gt_present"] = torch.tensor(bool(pres[4]))
        out["present"] = torch.from_numpy(present)
        reasons = block.absent_reason[row]
        out["absent_reason"] = {
            k: (reasons.get(k) if k in self.priors or k == "gt" else NOT_READ) for k in (*PRIOR_NAMES, "gt")
        }
        out["log_id"] = block.log_id[row]
        out["frame_index"] = int(block.frame_index[row])
        out["timestamp_ns"] = int(block.timestamp_ns[row])
        out["split"] = block.split[row]
        out["sample_token"] = None if block.sample_token is None else block.sample_token[row]
        out.update(_ego_item(block, row))
        return out


def _ego_item(block: _Block, row: int) -> dict[str, Any]:
    """The ego-state keys of a sample (zeros, K = 0 and ``ego_present`` false where the frame has none)."""
    ego = block.ego
    if ego is None or not ego["has"][row]:
        reason = NO_EGO_IN_V1_0 if block.ego_reason is None else block.ego_reason[row]
        return {
            "ego_future": torch.zeros((0, 2), dtype=torch.float32),
            "ego_future_valid": torch.zeros(0, dtype=torch.bool),
            "ego_velocity": torch.zeros(2, dtype=torch.float32),
            "ego_acceleration": torch.zeros(2, dtype=torch.float32),
            "ego_yaw_rate": torch.tensor(0.0, dtype=torch.float32),
            "command": None,
            "ego_present": torch.tensor(False),
            "ego_absent_reason": reason,
        }
    a, b = ego["offsets"][row], ego["offsets"][row + 1]
    return {
        "ego_future": torch.from_numpy(ego["future"][a:b].copy()),
        "ego_future_valid": torch.from_numpy(ego["valid"][a:b].copy()),
        "ego_velocity": torch.from_numpy(ego["velocity"][row].copy()),
        "ego_acceleration": torch.from_numpy(ego["acceleration"][row].copy()),
        "ego_yaw_rate": torch.tensor(float(ego["yaw_rate"][row]), dtype=torch.float32),
        "command": ego["command"][row],
        "ego_present": torch.tensor(True),
        "ego_absent_reason": None,
    }


# ------------------------------------------------------------------------------------------ iterable
def _distributed() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class PriorIterableDataset(IterableDataset):
    """The samples of :class:`PriorDataset` streamed by (shard, row group) unit.

    The units are split round-robin over ``world_size x num_workers`` readers (rank-major), after an
    optional per-epoch shuffle seeded by ``seed + epoch``: every reader gets a disjoint, deterministic
    share, and together they read every frame once. Rank and world size come from the arguments, else
    ``torch.distributed`` when initialised, else the ``RANK`` / ``WORLD_SIZE`` environment variables.
    A unreadable unit raises (ShardError naming shard and row group) or, with ``skip_corrupt``, is
    skipped and counted in :attr:`skipped` (per process).

    ``even``: for DistributedDataParallel, every reader yields the same number of samples this epoch (the
    smallest share of any reader; the few samples beyond it wait for another epoch's shuffle), so no rank
    waits for another at the end of an epoch. Off by default: then every frame is read once.

    Other keyword arguments are those of :class:`PriorDataset`.
    """

    def __init__(
        self,
        root_or_manifest: str | Path,
        *,
        shuffle: bool = False,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
        even: bool = False,
        **kwargs: Any,
    ) -> None:
        self.dataset = PriorDataset(root_or_manifest, **kwargs)
        self.shuffle, self.seed, self.epoch = shuffle, seed, 0
        self.rank, self.world_size = rank, world_size
        self.even = even

    @property
    def skipped(self) -> list[tuple[str, int | None, str]]:
        """What was skipped in this process."""
        return self.dataset.skipped

    def set_epoch(self, epoch: int) -> None:
        """Reshuffle for this epoch (call before iterating, as with DistributedSampler)."""
        self.epoch = int(epoch)

    def units_for(self, rank: int, world_size: int, worker: int, num_workers: int) -> list[int]:
        """The units reader (rank, worker) reads this epoch, in order."""
        order = np.arange(len(self.dataset.units))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(order)
        reader, readers = rank * num_workers + worker, world_size * num_workers
        return [int(u) for u in order[reader::readers]]

    def samples_per_reader(self, world_size: int, num_workers: int) -> int:
        """With ``even``: the samples each reader yields this epoch (the smallest reader's share)."""
        ds = self.dataset
        shares = [
            sum(ds.unit_rows(u) for u in self.units_for(r, world_size, w, num_workers))
            for r in range(world_size)
            for w in range(num_workers)
        ]
        return min(shares) if shares else 0

    def __iter__(self) -> Iterator[dict[str, Any]]:
        rank, world_size = _distributed()
        rank = self.rank if self.rank is not None else rank
        world_size = self.world_size if self.world_size is not None else world_size
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        samples = self._samples(rank, world_size, worker, num_workers)
        if not self.even:
            yield from samples
            return
        quota = self.samples_per_reader(world_size, num_workers)
        for k, sample in enumerate(samples):
            if k >= quota:
                return
            yield sample

    def _samples(self, rank: int, world_size: int, worker: int, num_workers: int) -> Iterator[dict[str, Any]]:
        ds = self.dataset
        for unit in self.units_for(rank, world_size, worker, num_workers):
            rows = np.arange(ds.unit_rows(unit))
            if self.shuffle:
                rows = np.random.default_rng([self.seed, self.epoch, unit]).permutation(rows)
            try:
                ds._block(unit)
            except ShardError as exc:
                if not ds.skip_corrupt:
                    raise
                ds._skip(unit, exc)
                continue
            for row in rows:
                yield ds.sample(unit, int(row))


# ------------------------------------------------------------------------------------------ collate
def _pad(items: list[torch.Tensor], tail: tuple[int, ...], dtype: np.dtype) -> torch.Tensor:
    """Pad [n_i, *tail] tensors to [B, max n_i, *tail] (zeros / false). numpy underneath: no intra-op
    thread pool for these small copies."""
    arrays = [t.numpy() if isinstance(t, torch.Tensor) else np.asarray(t) for t in items]
    n = max((a.shape[0] for a in arrays), default=0)
    out = np.zeros((len(arrays), n, *tail), dtype=dtype)
    for i, a in enumerate(arrays):
        if a.shape[0]:
            out[i, : a.shape[0]] = a
    return torch.from_numpy(out)


def _stack(items: list[torch.Tensor]) -> torch.Tensor:
    """Stack same-shape CPU tensors (views of any strides) into one C-contiguous tensor."""
    first = items[0].numpy()
    out = np.empty((len(items), *first.shape), dtype=first.dtype)
    for i, t in enumerate(items):
        out[i] = t.numpy()
    return torch.from_numpy(out)


def collate_priors(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack samples of :class:`PriorDataset` into the batch contract.

    Polylines are padded to the batch's largest N (``*_points`` zeros, ``*_class`` zeros, ``*_mask``
    false), ground-truth elements to the largest M; rasters, ``present`` [B, 4] and ``gt_present`` [B] are
    stacked; ``frame_index`` / ``timestamp_ns`` become int64 [B]; strings and undecoded images stay lists.
    ``ego_future`` [B, K, 2] / ``ego_future_valid`` [B, K] are padded to the batch's largest K (zeros /
    false); ``ego_velocity`` / ``ego_acceleration`` [B, 2], ``ego_yaw_rate`` / ``ego_present`` [B] are
    stacked; ``command``, ``sample_token`` and ``ego_absent_reason`` stay lists.
    """
    if not samples:
        raise ValueError("collate_priors needs at least one sample")
    first = samples[0]
    out: dict[str, Any] = {}
    for key in first:
        values = [s[key] for s in samples]
        if key == "ego_future":  # [K, 2]: K = 0 where a sample has no ego state
            out[key] = _pad(values, (2,), np.float32)
        elif key == "ego_future_valid":
            out[key] = _pad(values, (), np.bool_)
        elif key.endswith("_points"):
            out[key] = _pad(values, tuple(values[0].shape[1:]), np.float32)
        elif key.endswith("_class"):
            out[key] = _pad(values, (), np.int64)
        elif key.endswith("_mask"):
            out[key] = _pad(values, (), np.bool_)
        elif key in ("frame_index", "timestamp_ns"):
            out[key] = torch.tensor(values, dtype=torch.int64)
        elif all(isinstance(v, torch.Tensor) and v.device.type == "cpu" for v in values) and (
            len({(tuple(v.shape), v.dtype) for v in values}) == 1
        ):
            out[key] = _stack(values)
        elif all(isinstance(v, torch.Tensor) for v in values) and len({tuple(v.shape) for v in values}) == 1:
            out[key] = torch.stack(values)
        else:
            out[key] = list(values)
    return out


# ------------------------------------------------------------------------------------------ dropout
class SourceDropout:
    """Drop one present source per encoder with probability ``p`` (the paper uses 0.3).

    Per sample and per encoder (vector: hd, sd; raster: satellite, sd_raster): with probability ``p``,
    one of the encoder's present sources, chosen uniformly, is marked absent (``present`` false, and for a
    vector source its mask all false). With ``keep_one``, an encoder's only present source is never
    dropped. Works on a sample (``present`` [4]) or a batch (``present`` [B, 4]) and returns a new dict
    (the input is not modified; image values are left as they are, the model never reads an absent one).

    Seeded: the same seed gives the same decisions for the same sequence of calls; two draws per sample
    and encoder are made whatever is present, so one sample's presence never shifts another's decisions.
    Inside a DataLoader worker the stream is seeded with (seed, worker id), so workers do not repeat each
    other.
    """

    def __init__(self, p: float = 0.3, seed: int | None = None, keep_one: bool = False) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"SourceDropout p must be in [0, 1], got {p}")
        self.p, self.seed, self.keep_one = float(p), seed, keep_one
        self._rng: np.random.Generator | None = None
        self._worker: int | None = None

    def _generator(self) -> np.random.Generator:
        info = get_worker_info()
        worker = info.id if info is not None else None
        if self._rng is None or worker != self._worker:
            entropy = None if self.seed is None else ([self.seed] if worker is None else [self.seed, worker])
            self._rng = np.random.default_rng(entropy)
            self._worker = worker
        return self._rng

    def __call__(self, batch_or_sample: Mapping[str, Any]) -> dict[str, Any]:
        present = batch_or_sample["present"]
        single = present.dim() == 1
        pres = present.detach().reshape(-1, 4).cpu().numpy().astype(bool).copy()
        b = pres.shape[0]
        rng = self._generator()
        draw = rng.random((b, len(ENCODERS)))
        pick = rng.random((b, len(ENCODERS)))
        for e, (i, j) in enumerate(ENCODERS):
            both = pres[:, i] & pres[:, j]
            one = pres[:, i] ^ pres[:, j]
            fire = draw[:, e] < self.p
            if self.keep_one:
                fire &= both
            drop_i = fire & ((both & (pick[:, e] < 0.5)) | (one & pres[:, i]))
            drop_j = fire & ((both & (pick[:, e] >= 0.5)) | (one & pres[:, j]))
            pres[drop_i, i] = False
            pres[drop_j, j] = False
        out = dict(batch_or_sample)
        new_present = torch.from_numpy(pres).to(present.device)
        out["present"] = new_present[0] if single else new_present
        for k, src in enumerate(_VECTOR):
            key = f"{src}_mask"
            if key in out:
                keep = new_present[:, k]
                out[key] = out[key] & (keep[0] if single else keep[:, None])
        return out
