"""The evaluation's files: the predictions Parquet (read and write) and the ground truth of the shards.

Predictions: one row per frame (and per presence subset, when the file has a ``subset`` column):

| column | type | meaning |
|---|---|---|
| ``log_id`` | string | the shard's ``log_id`` |
| ``timestamp_ns`` | int64 | the shard's ``timestamp_ns``; with ``log_id`` the frame's key |
| ``pred_points`` | list<list<fixed_size_list<float32, 2>>> | predicted elements, ego-frame metres, >= 2 points each |
| ``pred_class`` | list<int8> | map-element class per element (0 divider, 1 ped_crossing, 2 boundary) |
| ``pred_score`` | list<float32> | score per element (higher = more confident) |
| ``subset`` | string, optional | the priors present when the row was predicted: "hd+sd", "none", ... |

Numeric columns of wider or narrower types (float64 points, int32 classes) are cast. Subsets are names from
(hd, sd, satellite, sd_raster) joined by "+" (any order; written back in that order), or "none".

Ground truth: the Parquet shards listed in the output folder's manifest, columns ``log_id``,
``timestamp_ns``, ``split``, ``present`` and ``gt_points`` / ``gt_class`` (clipped, not resampled: the
metric resamples). Frames whose ground truth is absent (``present.gt`` false) are not scored.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from priorkit.eval.errors import EvalError
from priorkit.eval.map_ap import Elements
from priorkit.priors.base import PRIOR_NAMES
from priorkit.schemas import ELEMENT_CLASS_NAMES

#: Columns every predictions file has; ``subset`` is optional.
PREDICTION_COLUMNS: tuple[str, ...] = ("log_id", "timestamp_ns", "pred_points", "pred_class", "pred_score")


def prediction_schema(with_subset: bool = True) -> Any:
    """The Arrow schema of a predictions file (``pyarrow.Schema``)."""
    import pyarrow as pa

    fields = [
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("pred_points", pa.list_(pa.list_(pa.list_(pa.float32(), 2)))),
        pa.field("pred_class", pa.list_(pa.int8())),
        pa.field("pred_score", pa.list_(pa.float32())),
    ]
    if with_subset:
        fields.append(pa.field("subset", pa.string()))
    return pa.schema(fields)


# ------------------------------------------------------------------------------------------ subsets
def subset_key(present: Sequence[bool] | Iterable[str]) -> str:
    """Canonical subset string: a presence vector [4] (hd, sd, satellite, sd_raster) or prior names ->
    "hd+sd", "none", ..."""
    items = list(present)
    if items and all(isinstance(v, str) for v in items):
        names = set(items)
    else:
        if len(items) != len(PRIOR_NAMES):
            raise ValueError(f"a presence vector has {len(PRIOR_NAMES)} entries, got {len(items)}")
        names = {n for n, on in zip(PRIOR_NAMES, items) if bool(on)}
    return "+".join(n for n in PRIOR_NAMES if n in names) or "none"


def parse_subset(text: str | None, where: str = "") -> str:
    """A subset string from a predictions file, checked and put in canonical order.

    Raises:
        EvalError: an unknown prior name or a repeated one.
    """
    if text is None:
        raise EvalError(f"{where}a row has a null subset; give every row its subset (\"none\" for no prior)")
    raw = text.strip()
    if raw in ("none", ""):
        return "none"
    names = [n.strip() for n in raw.split("+")]
    bad = [n for n in names if n not in PRIOR_NAMES]
    if bad or len(set(names)) != len(names):
        raise EvalError(f"{where}subset {text!r} is not a '+'-joined set of {', '.join(PRIOR_NAMES)} (or 'none')")
    return subset_key(names)


def subset_presence(key: str) -> tuple[bool, bool, bool, bool]:
    """"hd+sd" -> (True, True, False, False)."""
    names = set() if key == "none" else set(key.split("+"))
    return tuple(n in names for n in PRIOR_NAMES)  # type: ignore[return-value]


def subset_sort_key(key: str) -> tuple[int, list[bool]]:
    """Order of the paper's powerset table: by number of priors, then hd before sd before satellite ..."""
    pres = subset_presence(key)
    return (sum(pres), [not v for v in pres])


# ------------------------------------------------------------------------------------------ predictions
@dataclass(frozen=True)
class Predictions:
    """A predictions file, indexed: ``rows[(subset, log_id, timestamp_ns)] = Elements`` (with scores);
    ``subsets`` in table order; ``has_subset``: the file has a ``subset`` column."""

    path: str
    rows: dict[tuple[str, str, int], Elements]
    subsets: tuple[str, ...]
    has_subset: bool

    def frame_keys(self) -> set[tuple[str, int]]:
        """Every (log_id, timestamp_ns) with a row."""
        return {(log, ts) for _, log, ts in self.rows}


def _offsets(arr: Any) -> np.ndarray:
    return np.asarray(arr.offsets.to_numpy(zero_copy_only=False), np.int64)


def read_predictions(path: str | Path) -> Predictions:
    """Read and check a predictions Parquet file (see the module doc).

    Raises:
        EvalError: the file is missing or unreadable, a column is missing or of the wrong type, lists
            disagree in length, an element has fewer than 2 points or a non-finite one, a class is outside
            0..2, a score is not finite, a subset is malformed, or a (frame, subset) appears twice.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise EvalError(f"{path}: no such predictions file (a Parquet file with columns {', '.join(PREDICTION_COLUMNS)})")
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for a file that is not Parquet
        raise EvalError(f"{path}: cannot be read as Parquet ({type(exc).__name__}: {exc})") from None
    missing = [c for c in PREDICTION_COLUMNS if c not in table.column_names]
    if missing:
        raise EvalError(f"{path}: missing column(s) {', '.join(missing)}; a predictions file has "
                        f"{', '.join(PREDICTION_COLUMNS)} (and optionally subset)")
    has_subset = "subset" in table.column_names
    schema = prediction_schema(has_subset)
    cols = {}
    for fld in schema:
        col = table.column(fld.name)
        try:
            cols[fld.name] = col.cast(fld.type).combine_chunks() if col.type != fld.type else col.combine_chunks()
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
            raise EvalError(f"{path}: column {fld.name} is {col.type}, expected {fld.type} ({exc})") from None
    n = table.num_rows
    for name in ("log_id", "timestamp_ns", "pred_points", "pred_class", "pred_score"):
        if cols[name].null_count:
            raise EvalError(f"{path}: column {name} has null values; use empty lists for a frame with no element")
    logs = cols["log_id"].to_pylist()
    stamps = cols["timestamp_ns"].to_numpy(zero_copy_only=False).astype(np.int64)
    subsets = [parse_subset(s, f"{path}: ") for s in cols["subset"].to_pylist()] if has_subset else ["none"] * n

    pts = cols["pred_points"]
    row_off = _offsets(pts)
    elems = pts.values
    if elems.null_count:
        raise EvalError(f"{path}: pred_points has a null element; drop it instead")
    el_off = _offsets(elems)
    coords = elems.values.flatten().to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, 2)
    cls_arr, score_arr = cols["pred_class"], cols["pred_score"]
    cls_off, score_off = _offsets(cls_arr), _offsets(score_arr)
    classes = cls_arr.values.to_numpy(zero_copy_only=False).astype(np.int64)
    scores = score_arr.values.to_numpy(zero_copy_only=False).astype(np.float64)

    def where(i: int) -> str:
        sub = f", subset {subsets[i]}" if has_subset else ""
        return f"{path}: row {i} (log {logs[i]}, timestamp_ns {stamps[i]}{sub})"

    counts = np.diff(el_off)
    if not (np.array_equal(row_off, cls_off) and np.array_equal(row_off, score_off)):
        bad = int(np.nonzero((np.diff(row_off) != np.diff(cls_off)) | (np.diff(row_off) != np.diff(score_off)))[0][0])
        raise EvalError(f"{where(bad)}: pred_points, pred_class and pred_score must have one entry per element")
    short = np.nonzero(counts < 2)[0]
    if short.size:
        row = int(np.searchsorted(row_off, short[0], side="right") - 1)
        raise EvalError(f"{where(row)}: a predicted element has {counts[short[0]]} point(s); each needs at least 2")
    if coords.size and not np.isfinite(coords).all():
        vertex = int(np.nonzero(~np.isfinite(coords).all(1))[0][0])
        row = int(np.searchsorted(row_off, np.searchsorted(el_off, vertex, side="right") - 1, side="right") - 1)
        raise EvalError(f"{where(row)}: pred_points holds a non-finite coordinate")
    if classes.size and (classes.min() < 0 or classes.max() >= len(ELEMENT_CLASS_NAMES)):
        e = int(np.nonzero((classes < 0) | (classes >= len(ELEMENT_CLASS_NAMES)))[0][0])
        row = int(np.searchsorted(row_off, e, side="right") - 1)
        raise EvalError(f"{where(row)}: pred_class {classes[e]} is not a map-element class "
                        f"(0 {ELEMENT_CLASS_NAMES[0]}, 1 {ELEMENT_CLASS_NAMES[1]}, 2 {ELEMENT_CLASS_NAMES[2]})")
    if scores.size and not np.isfinite(scores).all():
        e = int(np.nonzero(~np.isfinite(scores))[0][0])
        raise EvalError(f"{where(int(np.searchsorted(row_off, e, side='right') - 1))}: pred_score is not finite")

    rows: dict[tuple[str, str, int], Elements] = {}
    for i in range(n):
        key = (subsets[i], logs[i], int(stamps[i]))
        if key in rows:
            raise EvalError(f"{where(i)}: a second row for this frame" + (" and subset" if has_subset else "")
                            + "; give each frame one row" + (" per subset" if has_subset else ""))
        a, b = row_off[i], row_off[i + 1]
        v0, v1 = el_off[a], el_off[b]
        rows[key] = Elements(coords=coords[v0:v1], offsets=el_off[a:b + 1] - v0, classes=classes[a:b],
                             scores=scores[a:b])
    order = tuple(sorted(set(subsets), key=subset_sort_key))
    return Predictions(path=str(path), rows=rows, subsets=order, has_subset=has_subset)


def write_predictions(path: str | Path, rows: Iterable[Mapping[str, Any]]) -> Path:
    """Write predictions: each row a mapping with ``log_id``, ``timestamp_ns``, ``pred_points`` (a list of
    [K, 2] arrays, metres), ``pred_class`` ([M] ints), ``pred_score`` ([M] floats) and optionally
    ``subset`` (a string, or a presence vector [4]). Returns the path."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = list(rows)
    with_subset = any("subset" in r for r in rows)
    data: dict[str, list[Any]] = {c: [] for c in PREDICTION_COLUMNS}
    if with_subset:
        data["subset"] = []
    for r in rows:
        data["log_id"].append(str(r["log_id"]))
        data["timestamp_ns"].append(int(r["timestamp_ns"]))
        data["pred_points"].append([np.asarray(p, np.float32).reshape(-1, 2).tolist() for p in r["pred_points"]])
        data["pred_class"].append([int(c) for c in r["pred_class"]])
        data["pred_score"].append([float(s) for s in r["pred_score"]])
        if with_subset:
            sub = r.get("subset", "none")
            data["subset"].append(sub if isinstance(sub, str) else subset_key(sub))
    table = pa.Table.from_pydict(data, schema=prediction_schema(with_subset))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return path


# ------------------------------------------------------------------------------------------ ground truth
@dataclass(frozen=True)
class GroundTruth:
    """The scored frames of a shard folder: ``frames[(log_id, timestamp_ns)] = Elements`` (frames with
    ground truth present, of the asked split), ``without_gt``: frames skipped for absent ground truth,
    ``other_split``: frames of other splits, ``columns``: the shards' column names."""

    root: str
    frames: dict[tuple[str, int], Elements]
    without_gt: int
    other_split: int
    columns: tuple[str, ...]
    all_keys: frozenset[tuple[str, int]]


def parquet_shards(shard_dir: str | Path) -> tuple[Path, list[Path]]:
    """(root, the Parquet shard paths of its manifest, in name order).

    Raises:
        EvalError / ShardError: no manifest, or no Parquet shard in it.
    """
    from priorkit.shards.manifest import load_manifest, output_folder

    root = Path(output_folder(Path(shard_dir)))
    manifest = load_manifest(root)
    names = sorted(e.name for e in manifest.shards.values() if e.format == "parquet")
    if not names:
        raise EvalError(f"{root}: the manifest lists no Parquet shard; `priorkit eval` reads Parquet "
                        "(extract with --format parquet or parquet,mcap)")
    paths = [root / name for name in names]
    for p in paths:
        if not p.is_file():
            raise EvalError(f"shard {p} is listed in the manifest but missing; rerun `priorkit extract`")
    return root, paths


def shard_columns(shard_dir: str | Path) -> tuple[str, ...]:
    """Column names of the folder's first Parquet shard."""
    import pyarrow.parquet as pq

    _, paths = parquet_shards(shard_dir)
    return tuple(pq.read_schema(paths[0]).names)


def read_ground_truth(shard_dir: str | Path, split: str | None = None) -> GroundTruth:
    """The ground truth of every frame of the shards (of ``split`` only, when given).

    Raises:
        EvalError: no Parquet shard, a shard without the ground-truth columns, two frames with one key, or
            ``split`` matching no frame.
    """
    import pyarrow.parquet as pq

    root, paths = parquet_shards(shard_dir)
    wanted = ["log_id", "timestamp_ns", "split", "present", "gt_points", "gt_class"]
    frames: dict[tuple[str, int], Elements] = {}
    all_keys: set[tuple[str, int]] = set()
    without_gt = other_split = 0
    splits_seen: set[str | None] = set()
    columns: tuple[str, ...] = ()
    for path in paths:
        try:
            schema = pq.read_schema(path)
            columns = tuple(schema.names)
            missing = [c for c in wanted if c not in columns]
            if missing:
                raise EvalError(f"shard {path} has no column(s) {', '.join(missing)}; it is not a priorkit shard of schema v1")
            table = pq.read_table(path, columns=wanted)
        except EvalError:
            raise
        except Exception as exc:  # a damaged file can make pyarrow raise anything
            raise EvalError(f"shard {path} cannot be read ({type(exc).__name__}: {exc}); run `priorkit validate {root}`") from None
        logs = table.column("log_id").to_pylist()
        stamps = table.column("timestamp_ns").to_numpy().astype(np.int64)
        split_col = table.column("split").to_pylist()
        gt_present = table.column("present").combine_chunks().field("gt").to_numpy(zero_copy_only=False).astype(bool)
        gt = table.column("gt_points").combine_chunks()
        row_off = _offsets(gt)
        elems = gt.values
        el_off = _offsets(elems)
        coords = elems.values.flatten().to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, 2)
        cls = table.column("gt_class").combine_chunks()
        cls_off = _offsets(cls)
        classes = cls.values.to_numpy(zero_copy_only=False).astype(np.int64)
        if not np.array_equal(row_off, cls_off):
            raise EvalError(f"shard {path}: gt_points and gt_class disagree in length; run `priorkit validate {root}`")
        for i, (log, ts) in enumerate(zip(logs, stamps)):
            key = (log, int(ts))
            if key in all_keys:
                raise EvalError(f"{root}: two frames of log {log} have timestamp_ns {ts}; frames are keyed by "
                                "(log_id, timestamp_ns), so the shards cannot be scored")
            all_keys.add(key)
            splits_seen.add(split_col[i])
            if split is not None and split_col[i] != split:
                other_split += 1
                continue
            if not gt_present[i]:
                without_gt += 1
                continue
            a, b = row_off[i], row_off[i + 1]
            v0, v1 = el_off[a], el_off[b]
            keep = np.diff(el_off[a:b + 1]) > 0  # an empty element (no vertex) is no element
            offs = el_off[a:b + 1] - v0
            if not keep.all():
                counts = np.diff(offs)[keep]
                offs = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
            frames[key] = Elements(coords=coords[v0:v1], offsets=offs, classes=classes[a:b][keep])
    if split is not None and split not in splits_seen:
        seen = ", ".join(sorted(str(s) for s in splits_seen))
        raise EvalError(f"{root}: no frame has split {split!r} (the shards have: {seen})")
    return GroundTruth(root=str(root), frames=frames, without_gt=without_gt, other_split=other_split,
                       columns=columns, all_keys=frozenset(all_keys))
