"""The job, as data flows: plan, fetch, extract (the per-log extractor and the shard writer), align.

One module per stage: :mod:`~priorkit.pipeline.frames` (a run's logs and their frames),
:mod:`~priorkit.pipeline.plan`, :mod:`~priorkit.pipeline.fetch`, :mod:`~priorkit.pipeline.extractor`
(the per-log loop over the priors), :mod:`~priorkit.pipeline.writer` (one shard, behind both
executors), :mod:`~priorkit.pipeline.outdir` (the manifest's bookkeeping), :mod:`~priorkit.pipeline.run`
(``extract``) and :mod:`~priorkit.pipeline.align`.
"""

from __future__ import annotations

from priorkit.pipeline.align import align
from priorkit.pipeline.extractor import LogExtractor
from priorkit.pipeline.fetch import FetchSummary, fetch
from priorkit.pipeline.frames import iter_log_frames, log_bbox_lonlat, log_paths, read_log_frames, shard_tasks
from priorkit.pipeline.plan import plan
from priorkit.pipeline.run import ExtractReport, extract
from priorkit.pipeline.writer import ShardResult, ShardWriter

__all__ = [
    "log_paths",
    "read_log_frames",
    "iter_log_frames",
    "log_bbox_lonlat",
    "shard_tasks",
    "LogExtractor",
    "ShardWriter",
    "ShardResult",
    "ExtractReport",
    "FetchSummary",
    "extract",
    "plan",
    "fetch",
    "align",
]
