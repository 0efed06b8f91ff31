"""``extract``: every configured log's shards and the manifest, on the local pool or on Ray.

Frames are cut into shards by (log, frame_index // frames_per_shard), so the output does not depend on
the number or kind of workers; the driver records each finished shard in the manifest at once, so a
crash loses nothing finished.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from priorkit.config import RunConfig
from priorkit.errors import ConfigError, MissingFetchError, PriorkitError
from priorkit.executors import run_tasks
from priorkit.pipeline.frames import iter_entries, shard_tasks
from priorkit.pipeline.outdir import (
    FETCH_REASONS,
    adopt_shards,
    ensure_out_dir,
    log_inputs,
    prepare_out_dir,
    shard_status,
    twin_source,
    write_twin,
)
from priorkit.pipeline.progress import RunProgress
from priorkit.pipeline.writer import ShardResult, ShardWriter, local_task, result_from_row, set_local_writer
from priorkit.shards.manifest import MANIFEST_NAME, Manifest, ShardEntry, shard_stem
from priorkit.sources.logs import LogFrames
from priorkit.sources.osm import read_osm_roads
from priorkit.storage import LOCK_NAME, OutputLock

__all__ = ["extract", "ExtractReport"]

log = logging.getLogger(__name__)


@dataclass
class ExtractReport:
    """The outcome of one extract run.

    ``written``: the shard files written now; ``skipped``: shard stems already finished (sha256 checked);
    ``repaired``: stems whose files no longer matched the manifest and were extracted again;
    ``redone_incomplete``: stems extracted again because a prior was missing for want of a fetch;
    ``adopted``: finished files a killed run left unlisted, now listed; ``converted``: files of a format the
    run asks for that a finished shard lacked, written from its verified file in another format (Parquet ->
    MCAP, say) without extracting it again; ``missing_fetch``: what the cache
    lacked at the start (with ``allow_missing``); ``presence``: ``{prior: {"present" or reason: frames}}``
    over every shard of the run's logs in the manifest.
    """

    out_dir: Path
    written: list[ShardEntry] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)
    frames_written: int = 0
    repaired: list[str] = field(default_factory=list)
    redone_incomplete: list[str] = field(default_factory=list)
    adopted: list[str] = field(default_factory=list)
    converted: list[ShardEntry] = field(default_factory=list)
    missing_fetch: dict[str, int] = field(default_factory=dict)
    presence: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when nothing failed."""
        return not self.failures

    @property
    def incomplete_frames(self) -> dict[str, int]:
        """``{"prior: reason": frames}`` absent for a reason that a ``priorkit fetch`` would cure."""
        return {
            f"{prior}: {reason}": n
            for prior, counts in self.presence.items()
            for reason, n in counts.items()
            if reason in FETCH_REASONS
        }


def extract(
    config: RunConfig,
    out_dir: Path,
    *,
    overwrite: bool = False,
    workers: int = 1,
    executor: str = "local",
    ray_address: str | None = None,
    progress: Callable[[int, int], None] | RunProgress | None = None,
    allow_missing: bool = False,
) -> ExtractReport:
    """Write every configured log's shards and the manifest into ``out_dir``.

    The run holds ``out_dir``'s lock throughout (a second run into it fails at once). A log that cannot be
    read, or a shard that fails, is reported in the manifest's ``failures`` and in the returned report; the
    rest of the run goes on. A rerun with the same config skips the shards already listed whose sha256
    still matches; ``overwrite`` redoes everything.

    Args:
        workers: processes (local) or concurrent Ray workers.
        executor: ``"local"`` (this machine: in-process or a pool of forked workers, one log at a time) or
            ``"ray"`` (every shard of every log as one Ray Data job; needs the ``ray`` extra, and ``out_dir``
            on storage every node can write).
        ray_address: the Ray cluster to join (None: a local one, or the one ``RAY_ADDRESS`` names).
        progress: called as ``progress(frames_done_now, frames_total_known)`` after each shard; a
            :class:`~priorkit.pipeline.progress.RunProgress` is told the pending shards and each result.
        allow_missing: go on when the cache lacks tiles or Overpass data that the frames need (those
            frames' priors are absent, "tile not cached"; their shards are marked incomplete and a rerun
            after ``priorkit fetch`` extracts them again). Without it such a run is refused up front.

    Raises:
        LockedError: another run holds ``out_dir``.
        MissingFetchError: the cache lacks fetched inputs (without ``allow_missing``).
        ConfigError: ``out_dir`` holds another config's shards, or is not a folder.
    """
    out_dir = Path(out_dir)
    if executor not in ("local", "ray"):
        raise ConfigError(f"executor must be \"local\" or \"ray\", got {executor!r}")
    if config.sd is not None and config.sd.osm is not None:
        # A missing or broken extract fails the run once, up front.
        read_osm_roads(config.sd.osm, config.sd.max_missing_node_fraction)
    created = not out_dir.exists()
    ensure_out_dir(out_dir)
    try:
        with OutputLock(out_dir, "extract"):
            return _extract_locked(config, out_dir, overwrite, workers, executor, ray_address, progress, allow_missing)
    except MissingFetchError:
        # Refused before writing anything: leave no empty folder behind.
        if created and {p.name for p in out_dir.iterdir()} <= {LOCK_NAME, MANIFEST_NAME}:
            shutil.rmtree(out_dir, ignore_errors=True)
        raise


def _extract_locked(
    config: RunConfig,
    out_dir: Path,
    overwrite: bool,
    workers: int,
    executor: str,
    ray_address: str | None,
    progress: Callable[[int, int], None] | None,
    allow_missing: bool,
) -> ExtractReport:
    manifest = prepare_out_dir(out_dir, config, overwrite)
    report = ExtractReport(out_dir=out_dir)
    state = _RunState(manifest, report, out_dir, progress)
    frames_by_log: dict[str, LogFrames] = {}
    entries: dict[str, str] = {}
    tasks: list[tuple[str, int, np.ndarray]] = []
    config_hash = config.config_hash()
    formats = config.output.format
    run_logs: list[str] = []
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
        run_logs.append(frames.log_id)
        shards = shard_tasks(frames, config.output.frames_per_shard)
        report.adopted += adopt_shards(manifest, out_dir, config_hash, frames.log_id, [i for i, _ in shards], formats)
        pending = False
        for shard_index, positions in shards:
            stem = shard_stem(frames.log_id, shard_index)
            status = shard_status(manifest, out_dir, frames.log_id, shard_index, formats)
            if status == "done":
                report.skipped.append(stem)
                continue
            twin = twin_source(manifest, out_dir, frames.log_id, shard_index, formats) if status == "missing" else None
            if twin is not None and _convert(state, *twin):
                continue
            if status == "damaged":
                log.warning("shard %s no longer matches the sha256 in the manifest (damaged since it was written); "
                            "extracting it again", stem)
                report.repaired.append(stem)
            elif status == "incomplete":
                report.redone_incomplete.append(stem)
            tasks.append((frames.log_id, shard_index, positions))
            pending = True
        if pending:
            frames_by_log[frames.log_id] = frames
            entries[frames.log_id] = str(entry)
        state.total = sum(len(p) for _, _, p in tasks)
    if report.adopted:
        log.warning("adopted %d finished shard file(s) that an interrupted run left out of the manifest", len(report.adopted))
        manifest.save(out_dir)
    _check_fetched(config, [frames_by_log[k] for k in frames_by_log], allow_missing, report)
    if isinstance(progress, RunProgress):
        progress.planned(tasks, frames_by_log)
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
    report.presence = _presence_over(manifest, set(run_logs))
    return report


def _convert(state: "_RunState", source: ShardEntry, missing: list[str]) -> bool:
    """Write a finished shard's missing formats from its verified file; False (extract it) if that fails."""
    written = []
    try:
        for fmt in missing:
            written.append(write_twin(state.out_dir, source, fmt))
    except Exception as exc:  # an unreadable source: extracting the shard again rewrites every format
        log.warning("shard %s: cannot write its %s from %s (%s); extracting it again", source.name.rsplit(".", 1)[0],
                    "/".join(missing), source.name, exc)
        return False
    for entry in written:
        state.manifest.add(entry)
        state.report.converted.append(entry)
    state.manifest.save(state.out_dir)
    return True


def _check_fetched(config: RunConfig, logs: list[LogFrames], allow_missing: bool, report: ExtractReport) -> None:
    """Compare the cache with what the logs' pending shards need; refuse or record what is missing.

    Raises:
        MissingFetchError: something is missing and ``allow_missing`` is false.
    """
    from priorkit.fetch import plan_tiles
    from priorkit.sources.osm_log import log_bbox_lonlat
    from priorkit.sources.overpass import merged_path
    from priorkit.sources.tiles import parse_tile_source

    missing: dict[str, int] = {}
    sat = config.satellite
    http_tiles = sat is not None and parse_tile_source(sat.tiles, sat.tile_size_px, config.path.parent if config.path else None).kind == "http"
    for frames in logs:
        if config.sd is not None and config.sd.overpass is not None:
            path = merged_path(config.sd.overpass, log_bbox_lonlat(frames, config.window), config.cache.dir, config.sd.overpass_tile_deg)
            if not path.exists():
                missing["Overpass area(s)"] = missing.get("Overpass area(s)", 0) + 1
        if http_tiles:
            tile_plan = plan_tiles(sat, config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad, config.cache.dir)
            if tile_plan.missing:
                missing["satellite tile(s)"] = missing.get("satellite tile(s)", 0) + tile_plan.missing
    if not missing:
        return
    report.missing_fetch = missing
    what = " and ".join(f"{n:,} {k}" for k, n in missing.items())
    where = f"priorkit fetch {config.path}" if config.path is not None else "priorkit fetch CONFIG"
    if not allow_missing:
        raise MissingFetchError(
            f"the cache {config.cache.dir} lacks {what} that this extract needs; run `{where}` first, or pass "
            "--allow-missing to extract without them (those frames are marked incomplete and redone by a rerun "
            "after the fetch)"
        )
    log.warning("extracting without %s (--allow-missing): those frames' priors are absent and their shards "
                "are marked incomplete; run `%s`, then extract again to complete them", what, where)


def _presence_over(manifest: Manifest, log_ids: set[str]) -> dict[str, dict[str, int]]:
    """Presence counts over the manifest's shards of the given logs (one format per shard)."""
    out: dict[str, dict[str, int]] = {}
    seen: set[tuple[str, int]] = set()
    for entry in sorted(manifest.shards.values(), key=lambda e: (e.format != "parquet", e.name)):
        key = (entry.log_id, entry.shard_index)
        if entry.log_id not in log_ids or key in seen or entry.presence is None:
            continue
        seen.add(key)
        for prior, counts in entry.presence.items():
            target = out.setdefault(prior, {})
            for reason, n in counts.items():
                target[reason] = target.get(reason, 0) + n
    return out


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
        if isinstance(self.progress, RunProgress):
            self.progress.shard_done(result)
        elif self.progress is not None:
            self.progress(result.frames, self.total)
