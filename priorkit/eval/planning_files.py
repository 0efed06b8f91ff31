"""``priorkit eval --planning``: planned ego trajectories scored against the shards' ``ego_future``.

Planning predictions are a column of the predictions Parquet (:mod:`priorkit.eval.io`), keyed like the
map predictions by (``log_id``, ``timestamp_ns``):

| column | type | meaning |
|---|---|---|
| ``pred_ego_future`` | list<fixed_size_list<float32, 2>> | planned waypoints, ego-frame metres (x forward, y left), at the shards' ``[ego] future_rate_hz`` (waypoint k at k / rate s), as many as the shards' ``ego_future`` |

The true future is the shards' ``ego_future`` with its validity mask ``ego_future_valid`` (schema v1.1);
frames without an ego state (lane frames) are skipped and counted. L2 follows
:func:`~priorkit.eval.planning.planning_l2` (ST-P3 / VAD "average" and UniAD "at"), at the horizons
1 / 2 / 3 s that fall on a waypoint.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from priorkit.eval.errors import EvalError
from priorkit.eval.io import parquet_shards
from priorkit.eval.planning import HORIZONS_S, planning_l2

__all__ = ["PLAN_COLUMN", "evaluate_planning", "format_planning", "read_ego_futures"]

PLAN_COLUMN = "pred_ego_future"


def read_ego_futures(shard_dir: str | Path, split: str | None = None) -> tuple[dict[tuple[str, int], tuple[np.ndarray, np.ndarray] | None], float]:
    """``{(log_id, timestamp_ns): (ego_future [K, 2], valid [K]) or None (no ego state)}`` of the shards
    (of ``split``), and the waypoint rate (Hz) from their metadata.

    Raises:
        EvalError: a shard without ``ego_future`` (schema v1.0: re-extract), or shards of different rates.
    """
    import pyarrow.parquet as pq

    root, paths = parquet_shards(shard_dir)
    out: dict[tuple[str, int], tuple[np.ndarray, np.ndarray] | None] = {}
    rates = set()
    for path in paths:
        schema = pq.read_schema(path)
        if "ego_future" not in schema.names:
            raise EvalError(f"shard {path} has no ego_future column (frame schema v1.0), so there is no true ego "
                            "trajectory to score planning L2 against; re-extract it with this priorkit (schema v1.1)")
        md = json.loads((schema.metadata or {}).get(b"priorkit", b"{}"))
        rates.add(float((md.get("ego_state") or {}).get("future_rate_hz", 2.0)))
        table = pq.read_table(path, columns=["log_id", "timestamp_ns", "split", "ego_future", "ego_future_valid"])
        for log_id, t, s, fut, valid in zip(*(table.column(c).to_pylist() for c in table.column_names)):
            if split is not None and s != split:
                continue
            out[(log_id, int(t))] = None if fut is None else (
                np.asarray(fut, np.float64).reshape(-1, 2), np.asarray(valid, bool)
            )
    if len(rates) > 1:
        raise EvalError(f"{root}: the shards' ego futures have different rates ({sorted(rates)} Hz); score them apart")
    return out, rates.pop() if rates else 2.0


def evaluate_planning(predictions: str | Path, shard_dir: str | Path, split: str | None = None) -> dict[str, Any]:
    """Planning L2 (m) of ``pred_ego_future`` against the shards' ``ego_future``.

    Returns ``{"L2": {"1s": .., "2s": .., "3s": .., "avg": ..}`` (ST-P3 / VAD), ``"L2_at"`` (UniAD),
    ``"frames"`` scored, ``"frames_without_ego_state"``, ``"rate_hz"``, ``"waypoints"``}.

    Raises:
        EvalError: no ``pred_ego_future`` column, a row for a frame not in the shards, a plan of another
            length than the shards' futures, a non-finite waypoint, or no frame to score.
    """
    import pyarrow.parquet as pq

    path = Path(predictions)
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for a file that is not Parquet
        raise EvalError(f"{path}: cannot be read as Parquet ({type(exc).__name__}: {exc})") from None
    if PLAN_COLUMN not in table.column_names:
        raise EvalError(f"{path}: --planning needs a {PLAN_COLUMN} column (the planned waypoints per frame, "
                        "ego-frame metres at the shards' future rate; docs/eval.md)")
    truth, rate = read_ego_futures(shard_dir, split)
    pred, gt, valid = [], [], []
    without = 0
    seen = set()
    for i, (log_id, t, plan) in enumerate(zip(table.column("log_id").to_pylist(),
                                             table.column("timestamp_ns").to_pylist(),
                                             table.column(PLAN_COLUMN).to_pylist())):
        key = (log_id, int(t))
        if plan is None or key in seen:
            continue
        seen.add(key)
        if key not in truth:
            if split is not None:
                continue
            raise EvalError(f"{path}: row {i} (log {log_id}, timestamp_ns {t}) is not a frame of {shard_dir}")
        if truth[key] is None:
            without += 1
            continue
        fut, ok = truth[key]
        p = np.asarray(plan, np.float64).reshape(-1, 2)
        if p.shape != fut.shape:
            raise EvalError(f"{path}: row {i} plans {p.shape[0]} waypoints, the shards' ego_future has {fut.shape[0]} "
                            f"(at {rate:g} Hz)")
        if not np.isfinite(p).all():
            raise EvalError(f"{path}: row {i} has a non-finite waypoint")
        pred.append(p), gt.append(fut), valid.append(ok)
    if not pred:
        raise EvalError(f"{path}: no frame to score planning on (no row with {PLAN_COLUMN} matches a frame with an ego "
                        f"state{' in split ' + repr(split) if split else ''})")
    k = gt[0].shape[0]
    horizons = tuple(h for h in HORIZONS_S if abs(h * rate - round(h * rate)) < 1e-9 and 1 <= round(h * rate) <= k)
    args = (np.stack(pred), np.stack(gt), np.stack(valid))
    return {
        "L2": planning_l2(*args, rate_hz=rate, horizons_s=horizons, mode="average"),
        "L2_at": planning_l2(*args, rate_hz=rate, horizons_s=horizons, mode="at"),
        "frames": len(pred),
        "frames_without_ego_state": without,
        "rate_hz": rate,
        "waypoints": k,
    }


def format_planning(res: dict[str, Any]) -> str:
    """The planning L2 table, as text."""
    keys = [k for k in res["L2"] if k != "avg"]
    cell = lambda v: f"{'-':>6}" if v is None else f"{v:6.2f}"  # noqa: E731
    lines = [
        f"planning L2 (m) over {res['frames']} frame(s)"
        + (f", {res['frames_without_ego_state']} without ego state skipped" if res["frames_without_ego_state"] else ""),
        f"{'':18s}" + "".join(f"{k:>6}" for k in keys) + "   avg",
        f"{'ST-P3 / VAD (avg)':18s}" + "".join(cell(res["L2"][k]) for k in keys) + cell(res["L2"]["avg"]),
        f"{'UniAD (at t)':18s}" + "".join(cell(res["L2_at"][k]) for k in keys) + cell(res["L2_at"]["avg"]),
    ]
    return "\n".join(lines)
