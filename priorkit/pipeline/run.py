"""``extract``: every configured log's shards and the manifest, on the local pool or on Ray.

Frames are cut into shards by (log, frame_index // frames_per_shard), so the output does not depend on
the number or kind of workers; the driver records each finished shard in the manifest at once, so a
crash loses nothing finished.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from priorkit.config import RunConfig
from priorkit.errors import ConfigError, PriorkitError
from priorkit.executors import run_tasks
from priorkit.pipeline.frames import iter_entries, shard_tasks
from priorkit.pipeline.outdir import log_inputs, prepare_out_dir, shard_done
from priorkit.pipeline.writer import ShardResult, ShardWriter, local_task, result_from_row, set_local_writer
from priorkit.shards.manifest import Manifest, ShardEntry, shard_stem
from priorkit.sources.logs import LogFrames
from priorkit.sources.osm import read_osm_roads

__all__ = ["extract", "ExtractReport"]

log = logging.getLogger(__name__)


@dataclass
class ExtractReport:
    """The outcome of one extract run."""

    out_dir: Path
    written: list[ShardEntry] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)
    frames_written: int = 0

    @property
    def ok(self) -> bool:
        """True when nothing failed."""
        return not self.failures


def extract(
    config: RunConfig,
    out_dir: Path,
    *,
    overwrite: bool = False,
    workers: int = 1,
    executor: str = "local",
    ray_address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ExtractReport:
    """Write every configured log's shards and the manifest into ``out_dir``.

    A log that cannot be read, or a shard that fails, is reported in the manifest's ``failures`` and in the
    returned report; the rest of the run goes on. A rerun with the same config skips the shards already
    listed; ``overwrite`` redoes everything.

    Args:
        workers: processes (local) or concurrent Ray workers.
        executor: ``"local"`` (this machine: in-process or a pool of forked workers, one log at a time) or
            ``"ray"`` (every shard of every log as one Ray Data job; needs the ``ray`` extra, and ``out_dir``
            on storage every node can write).
        ray_address: the Ray cluster to join (None: a local one, or the one ``RAY_ADDRESS`` names).
        progress: called as ``progress(frames_done_now, frames_total_known)`` after each shard.
    """
    out_dir = Path(out_dir)
    if executor not in ("local", "ray"):
        raise ConfigError(f"executor must be \"local\" or \"ray\", got {executor!r}")
    if config.sd is not None and config.sd.osm is not None:
        read_osm_roads(config.sd.osm)  # a missing or broken extract fails the run once, up front
    manifest = prepare_out_dir(out_dir, config, overwrite)
    report = ExtractReport(out_dir=out_dir)
    state = _RunState(manifest, report, out_dir, progress)
    frames_by_log: dict[str, LogFrames] = {}
    entries: dict[str, str] = {}
    tasks: list[tuple[str, int, np.ndarray]] = []
    for entry, item in iter_entries(config):
        if isinstance(item, PriorkitError):
            log.info("%s", item)  # reported once, by the caller, from report.failures
            report.failures.append({"what": "log", "error": str(item)})
            continue
        frames = item
        if len(frames) == 0:
            report.failures.append(
                {"what": f"log {frames.log_id}", "error": f"{frames.source_path}: no frames at the configured rate"}
            )
            continue
        inputs = log_inputs(frames)
        previous = manifest.logs.get(frames.log_id, {}).get("inputs")
        if previous is not None and previous != inputs:
            report.failures.append(
                {"what": f"log {frames.log_id}", "error": f"its files changed since its shards were written "
                 f"({', '.join(sorted(k for k in set(previous) | set(inputs) if previous.get(k) != inputs.get(k)))}); "
                 "pass --overwrite to redo them"}
            )
            continue
        manifest.logs[frames.log_id] = {
            "source": str(frames.source_path.name),
            "frames": len(frames),
            "crs": frames.crs.to_json(),
            "split": sorted({s for s in frames.split.tolist() if s is not None}),
            "inputs": inputs,
        }
        for shard_index, positions in shard_tasks(frames, config.output.frames_per_shard):
            if shard_done(manifest, out_dir, frames.log_id, shard_index, config.output.format):
                report.skipped.append(shard_stem(frames.log_id, shard_index))
            else:
                tasks.append((frames.log_id, shard_index, positions))
                frames_by_log[frames.log_id] = frames
                entries[frames.log_id] = str(entry)
        state.total = sum(len(p) for _, _, p in tasks)
    if executor == "ray" and tasks:
        from priorkit.executors import run_on_ray

        rows = [
            {"entry": entries[log_id], "log_id": log_id, "shard_index": i, "positions": p.tolist()}
            for log_id, i, p in tasks
        ]
        for row in run_on_ray(rows, ShardWriter, (config, str(out_dir)), workers, ray_address):
            state.record(result_from_row(row))
    elif tasks:
        set_local_writer(ShardWriter(config, out_dir, frames_by_log))  # forked workers inherit it, frames and all
        try:
            for result in run_tasks(local_task, tasks, workers):
                state.record(result)
        finally:
            set_local_writer(None)
    manifest.failures = report.failures
    manifest.save(out_dir)
    return report


@dataclass
class _RunState:
    """The driver's side of a run: records each finished shard and saves the manifest at once."""

    manifest: Manifest
    report: ExtractReport
    out_dir: Path
    progress: Callable[[int, int], None] | None
    total: int = 0

    def record(self, result: ShardResult) -> None:
        name = shard_stem(result.log_id, result.shard_index)
        if result.error is not None:
            log.info("shard %s: %s", name, result.error)
            self.report.failures.append({"what": f"shard {name}", "error": result.error})
        else:
            for entry in result.entries:
                self.manifest.add(entry)
                self.report.written.append(entry)
            self.report.frames_written += result.frames
        self.manifest.failures = self.report.failures
        self.manifest.save(self.out_dir)
        if self.progress is not None:
            self.progress(result.frames, self.total)
