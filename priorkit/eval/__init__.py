"""Evaluation in the paper's metrics (docs/eval.md).

- Map elements: MapTR's vectorised AP, Chamfer distance at 0.5 / 1.0 / 1.5 m, per class, and mAP
  (:func:`evaluate_map`, pure NumPy), scored from a predictions Parquet file against a shard folder's
  ground truth (:func:`evaluate_files`, ``priorkit eval``), optionally per presence subset (the paper's
  powerset table).
- Planning: L2 of planned waypoints at 1 / 2 / 3 s (:func:`planning_l2`, on arrays), and against the shards'
  ``ego_future`` (:func:`evaluate_planning`, ``priorkit eval --planning``).

Needs only the base install (NumPy, pyarrow); no torch.
"""

from __future__ import annotations

from priorkit.eval.errors import EvalError
from priorkit.eval.io import (
    GroundTruth,
    Predictions,
    parse_subset,
    prediction_schema,
    read_ground_truth,
    read_predictions,
    subset_key,
    write_predictions,
)
from priorkit.eval.map_ap import (
    NUM_SAMPLE_POINTS,
    THRESHOLDS_M,
    Elements,
    MapResult,
    Tally,
    average_precision,
    chamfer_matrix,
    evaluate_map,
    frame_tp_fp,
    resample_by_arc_length,
    tally_frames,
)
from priorkit.eval.planning import HORIZONS_S, planning_l2
from priorkit.eval.planning_files import PLAN_COLUMN, evaluate_planning, format_planning
from priorkit.eval.report import check_planning, evaluate_files, format_result, format_subset_table

__all__ = [
    "Elements",
    "EvalError",
    "GroundTruth",
    "HORIZONS_S",
    "MapResult",
    "NUM_SAMPLE_POINTS",
    "Predictions",
    "THRESHOLDS_M",
    "Tally",
    "average_precision",
    "chamfer_matrix",
    "check_planning",
    "evaluate_files",
    "evaluate_map",
    "evaluate_planning",
    "format_planning",
    "PLAN_COLUMN",
    "format_result",
    "format_subset_table",
    "frame_tp_fp",
    "parse_subset",
    "planning_l2",
    "prediction_schema",
    "read_ground_truth",
    "read_predictions",
    "resample_by_arc_length",
    "subset_key",
    "tally_frames",
    "write_predictions",
]
