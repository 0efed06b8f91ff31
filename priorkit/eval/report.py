"""``priorkit eval``: score a predictions file against a shard folder, and print the result.

:func:`evaluate_files` returns one JSON-able dict::

    {"mAP": m, "AP": {"divider": {"0.5": a, "1.0": b, "1.5": c}, "ped_crossing": {...}, "boundary": {...}},
     "num_gt": {...}, "num_pred": {...}, "frames": n, "thresholds_m": [0.5, 1.0, 1.5],
     "frames_with_prediction": k, "frames_without_gt": s, "split": "val" | None, "subsets": [...],
     "predictions": path, "shards": path,
     "by_subset": {"none": {same keys as above}, "hd": {...}, ...}}          # with by_subset only

AP values are fractions in [0, 1]; a class without ground truth is null and mAP averages the others. Every
frame of the shards (of ``split``) whose ground truth is present is scored; one without a prediction row
predicts nothing. With several subsets in the file, ``by_subset`` scores each on its own and the top level
pools every (frame, subset) row, as if each subset's frames were further frames.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from priorkit.eval.errors import EvalError
from priorkit.eval.io import (
    GroundTruth,
    Predictions,
    read_ground_truth,
    read_predictions,
    shard_columns,
    subset_presence,
)
from priorkit.eval.map_ap import Elements, tally_frames
from priorkit.schemas import ELEMENT_CLASS_NAMES

#: Column of the shards that ``--planning`` scores against (schema v1.1).
EGO_FUTURE_COLUMN = "ego_future"
#: The paper's column labels, in its order (ped, div, bou).
PAPER_CLASS_ORDER: tuple[tuple[str, str], ...] = (("ped_crossing", "ped"), ("divider", "div"), ("boundary", "bou"))
PRIOR_LABELS: tuple[str, ...] = ("HD", "SD", "Sat", "SDr")


def check_planning(shard_dir: str | Path) -> None:
    """Raise the one-line reason ``--planning`` cannot run on these shards (none where they carry
    ``ego_future``, schema v1.1).

    Raises:
        EvalError: the shards have no ``ego_future`` column.
    """
    columns = shard_columns(shard_dir)
    if EGO_FUTURE_COLUMN not in columns:
        raise EvalError(f"{shard_dir}: the shards have no {EGO_FUTURE_COLUMN} column (frame schema v1.0), so there "
                        "is no true ego trajectory to score planning L2 against; re-extract them with this priorkit "
                        "or drop --planning")


def _pairs(preds: Predictions, gt: GroundTruth, subsets: Sequence[str]) -> Iterator[tuple[Elements, Elements]]:
    empty = Elements.empty(with_scores=True)
    for sub in subsets:
        for key, truth in gt.frames.items():
            yield preds.rows.get((sub, *key), empty), truth


def evaluate_files(
    predictions: str | Path,
    shard_dir: str | Path,
    *,
    by_subset: bool = False,
    split: str | None = None,
    planning: bool = False,
    frames: Collection[tuple[str, int]] | None = None,
) -> dict[str, Any]:
    """Score ``predictions`` (Parquet, see :mod:`priorkit.eval.io`) against the shards of ``shard_dir``.

    Args:
        by_subset: also score each presence subset on its own (needs the ``subset`` column).
        split: score only the frames of this split ("train", "val", ...); None: every frame.
        planning: also planning L2 of the file's ``pred_ego_future`` against the shards' ``ego_future``
            (:mod:`priorkit.eval.planning_files`; ``result["planning"]``); a file without map predictions
            (no ``pred_points``) is scored on planning alone.
        frames: score only these (log_id, timestamp_ns) frames of the shards (API only: a training script's
            own validation frames where the shards have no split column).

    Raises:
        EvalError: see :func:`~priorkit.eval.io.read_predictions` and
            :func:`~priorkit.eval.io.read_ground_truth`; also a prediction for a frame not in the shards,
            several subsets without ``by_subset``, ``by_subset`` without a subset column, ``planning`` on shards
            without ``ego_future`` or a file without ``pred_ego_future``.
    """
    if planning:
        from priorkit.eval.planning_files import evaluate_planning

        check_planning(shard_dir)
        plan = evaluate_planning(predictions, shard_dir, split)
        if "pred_points" not in shard_columns_of(predictions):  # a planner's file: planning alone
            return {"planning": plan, "split": split, "predictions": str(predictions), "shards": str(shard_dir)}
    preds = read_predictions(predictions)
    gt = read_ground_truth(shard_dir, split)
    if frames is not None:
        wanted = set(frames)
        outside = wanted - gt.all_keys
        if outside:
            log, ts = sorted(outside)[0]
            raise EvalError(f"{gt.root}: {len(outside)} of the frames to score are not in the shards, e.g. log "
                            f"{log} timestamp_ns {ts}")
        gt = replace(gt, frames={k: v for k, v in gt.frames.items() if k in wanted})
    keys = preds.frame_keys()
    unknown = sorted(keys - gt.all_keys)
    if unknown:
        log, ts = unknown[0]
        raise EvalError(f"{predictions}: {len(unknown)} predicted frame(s) are not in {gt.root}, e.g. log {log} "
                        f"timestamp_ns {ts}; predict on the frames of these shards (keyed by log_id, timestamp_ns)")
    if by_subset and not preds.has_subset:
        raise EvalError(f"{predictions}: --by-subset needs a subset column (the priors present for each row, "
                        "e.g. \"hd+sd\" or \"none\")")
    if len(preds.subsets) > 1 and not by_subset:
        raise EvalError(f"{predictions} holds predictions made under {len(preds.subsets)} subsets "
                        f"({', '.join(preds.subsets)}); pass --by-subset to score each")
    if not gt.frames:
        raise EvalError(f"{gt.root}: no frame to score (none has its ground truth present"
                        + (f" in split {split!r}" if split else "") + ")")
    tallies = {sub: tally_frames(_pairs(preds, gt, [sub])) for sub in preds.subsets}
    pooled = None
    for tally in tallies.values():  # the pooled score merges the subsets' tallies: each frame matched once
        pooled = tally if pooled is None else pooled.merge(tally)
    assert pooled is not None
    result: dict[str, Any] = pooled.result().to_json()
    result.update(
        frames_with_prediction=len(keys & set(gt.frames)),
        frames_without_gt=gt.without_gt,
        split=split,
        subsets=list(preds.subsets) if preds.has_subset else None,
        predictions=str(predictions),
        shards=gt.root,
    )
    if by_subset:
        result["by_subset"] = {sub: tally.result().to_json() for sub, tally in tallies.items()}
    if planning:
        result["planning"] = plan
    return result


def shard_columns_of(path: str | Path) -> tuple[str, ...]:
    """The columns of a predictions Parquet file (empty where it cannot be read: the reader says why)."""
    import pyarrow.parquet as pq

    try:
        return tuple(pq.read_schema(path).names)
    except Exception:  # read_predictions / evaluate_planning report an unreadable file
        return ()


def _pct(value: float | None, width: int = 6) -> str:
    return f"{'-':>{width}}" if value is None else f"{100 * value:{width}.1f}"


def format_result(result: dict[str, Any]) -> str:
    """Per-class AP at each threshold and mAP (percent), as text."""
    taus = [f"{t:.1f}" for t in result["thresholds_m"]]
    where = f" (split {result['split']})" if result.get("split") else ""
    subsets = result.get("subsets") or []
    scored = (f"{result['frames']} (frame, subset) pairs of {len(subsets)} subsets" if len(subsets) > 1
              else f"{result['frames']} frame(s)")
    lines = [
        f"{scored}{where} scored, {result['frames_with_prediction']} frame(s) with a prediction row"
        + (f", {result['frames_without_gt']} without ground truth skipped" if result.get("frames_without_gt") else ""),
        f"{'class':14s}" + "".join(f"  AP@{t}" for t in taus) + "    mean     #gt   #pred",
    ]
    for name in ELEMENT_CLASS_NAMES:
        ap = result["AP"][name]
        vals = [None] * len(taus) if ap is None else [ap[t] for t in taus]
        mean = None if ap is None else sum(vals) / len(vals)
        lines.append(f"{name:14s}" + "".join(f"  {_pct(v)}" for v in vals) + f"  {_pct(mean)}"
                     + f"  {result['num_gt'][name]:6d}  {result['num_pred'][name]:6d}")
    lines.append(f"mAP {_pct(result['mAP'], 0).strip()}"
                 + (" (over the classes with ground truth)" if any(v is None for v in result["AP"].values()) else ""))
    return "\n".join(lines)


def _class_mean(result: dict[str, Any], name: str) -> float | None:
    ap = result["AP"][name]
    return None if ap is None else sum(ap.values()) / len(ap)


def format_subset_table(result: dict[str, Any]) -> str:
    """The paper's "effect of combining four map priors" table: one row per subset, AP per class (mean
    over the thresholds) and mAP, in percent."""
    head = " | ".join(f"{p:^3}" for p in PRIOR_LABELS) + " | " + " | ".join(f"{lab:>5}" for _, lab in PAPER_CLASS_ORDER)
    lines = [head + " |  mean", "-" * (len(head) + 8)]
    for sub, res in result["by_subset"].items():
        marks = " | ".join(f"{'x' if on else ' ':^3}" for on in subset_presence(sub))
        vals = " | ".join(_pct(_class_mean(res, name), 5) for name, _ in PAPER_CLASS_ORDER)
        lines.append(f"{marks} | {vals} | {_pct(res['mAP'], 5)}")
    return "\n".join(lines)
