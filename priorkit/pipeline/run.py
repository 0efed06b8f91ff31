"""``extract``: every configured log's shards and the manifest, on the local pool or on Ray.

Frames are cut into shards by (log, frame_index // frames_per_shard), so the output does not depend on
the number or kind of workers; the driver records each finished shard in the manifest at once, so a
crash loses nothing finished.
"""

from __future__ import annotations

import logging
import shutil
import time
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
from priorkit.shards.card import write_dataset_card
from priorkit.shards.manifest import MANIFEST_NAME, META_DIR, Manifest, ShardEntry, shard_file_name, shard_stem
from priorkit.sources.logs import LogFrames
from priorkit.sources.osm_log import open_extracts
from priorkit.storage import LOCK_NAME, Location, OutputLock, ensure_inputs, location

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

    out_dir: "Path | str"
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
    out_dir: "Path | str | Location",
    *,
    overwrite: bool = False,
    workers: int = 1,
    executor: str = "local",
    ray_address: str | None = None,
    progress: Callable[[int, int], None] | RunProgress | None = None,
    allow_missing: bool = False,
) -> ExtractReport:
    """Write every configured log's shards and the manifest into ``out_dir`` (a folder or a URI such as
    ``s3://bucket/prefix``: see :mod:`priorkit.storage`).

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
    out = location(out_dir)
    if executor not in ("local", "ray"):
        raise ConfigError(f"executor must be \"local\" or \"ray\", got {executor!r}")
    ensure_inputs(config)
    if config.cache.uri is not None:  # the shared cache on an object store: tiles come on demand, OSM now
        _use_remote_cache(config)
    if config.sd is not None and config.sd.osm is not None:
        # A missing or broken extract fails the run once, up front (and road caches are built once, here).
        open_extracts(config)
    created = not out.exists() if out.is_local else not out.list_files()
    out.ensure()
    try:
        with OutputLock(out, "extract"):
            return _extract_locked(config, out, overwrite, workers, executor, ray_address, progress, allow_missing)
    except MissingFetchError:
        # Refused before writing anything: leave no empty folder (or manifest object) behind.
        if created and out.is_local and {p.name for p in out.local_path.iterdir()} <= {LOCK_NAME, META_DIR}:
            shutil.rmtree(out.local_path, ignore_errors=True)
        elif created and not out.is_local:
            out.delete(MANIFEST_NAME)
        raise


def _extract_locked(
    config: RunConfig,
    out_dir: Location,
    overwrite: bool,
    workers: int,
    executor: str,
    ray_address: str | None,
    progress: Callable[[int, int], None] | None,
    allow_missing: bool,
) -> ExtractReport:
    manifest = prepare_out_dir(out_dir, config, overwrite)
    report = ExtractReport(out_dir=out_dir.local_path if out_dir.is_local else out_dir.display())
    state = _RunState(manifest, report, out_dir, progress, formats=tuple(config.output.format))
    frames_by_log: dict[str, LogFrames] = {}
    entries: dict[str, str] = {}
    tasks: list[tuple[str, int, np.ndarray]] = []
    config_hash = config.config_hash()
    formats = config.output.format
    run_logs: list[str] = []
    # One listing of an object store instead of a request per shard file (adoption looks for unlisted ones).
    present = None if out_dir.is_local else set(out_dir.list_files())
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
        report.adopted += adopt_shards(manifest, out_dir, config_hash, frames.log_id, [i for i, _ in shards], formats, present)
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
            if executor == "ray" and status in ("damaged", "incomplete", "missing"):
                # A Ray task run again adopts the files an earlier attempt finished: leave none of older runs.
                for fmt in ("parquet", "mcap"):
                    for fmts in ((fmt,), ("parquet", fmt)):
                        name = shard_file_name(frames.log_id, shard_index, fmt, fmts)
                        if (present is None and out_dir.is_file(name)) or (present is not None and name in present):
                            out_dir.delete(name)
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
    try:
        if executor == "ray" and tasks:
            from priorkit.executors import run_on_ray

            rows = [
                {"entry": entries[log_id], "log_id": log_id, "shard_index": i, "positions": p.tolist()}
                for log_id, i, p in tasks
            ]
            # Workers on other machines resolve the folder from its URI (a local path: made absolute).
            where = out_dir.uri if not out_dir.is_local or "://" in out_dir.uri else str(out_dir.local_path)
            for row in run_on_ray(rows, ShardWriter, (config, where), workers, ray_address):
                state.record(result_from_row(row))
        elif tasks:
            set_local_writer(ShardWriter(config, out_dir, frames_by_log))  # forked workers inherit it, frames and all
            try:
                for result in run_tasks(local_task, tasks, workers):
                    state.record(result)
            finally:
                set_local_writer(None)
    finally:  # also when interrupted: what finished since the last checkpoint is recorded
        manifest.failures = report.failures
        manifest.save(out_dir)
    report.presence = _presence_over(manifest, set(run_logs))
    write_dataset_card(out_dir)  # __priorkit__/dataset_card.md (issue 13); never fails the run
    return report


def _use_remote_cache(config: RunConfig) -> None:
    """Register the cache on an object store with this process's readers (tiles download as they are
    looked up) and bring its OSM entries (Overpass areas, road caches) into the local mirror."""
    from priorkit.storage import register_cache

    store = config.cache.store()
    register_cache(store)
    store.pull("osm")


def _convert(state: "_RunState", source: ShardEntry, missing: list[str]) -> bool:
    """Write a finished shard's missing formats from its verified file; False (extract it) if that fails."""
    written = []
    try:
        for fmt in missing:
            written.append(write_twin(state.out_dir, source, fmt, state.formats))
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
    """The driver's side of a run: records each finished shard and checkpoints the manifest.

    The manifest is rewritten whole, so saving it after every shard costs O(shards) each time and O(shards²)
    over a run (70 ms a save by the end of a 500-log fleet run, serial in the driver). It is saved at most
    every ``save_interval_s`` instead, and always at the run's end: a shard finished after the last save of
    a killed run is still on disk (or in the store) with its metadata, and the rerun adopts it
    (:func:`~priorkit.pipeline.outdir.adopt_shards`), so nothing finished is lost or redone.
    """

    manifest: Manifest
    report: ExtractReport
    out_dir: Location
    progress: Callable[[int, int], None] | None
    total: int = 0
    formats: tuple[str, ...] = ("parquet",)
    save_interval_s: float = 2.0
    _last_save: float = field(default_factory=time.monotonic)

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
        if time.monotonic() - self._last_save >= self.save_interval_s:
            self.manifest.save(self.out_dir)
            self._last_save = time.monotonic()
        if isinstance(self.progress, RunProgress):
            self.progress.shard_done(result)
        elif self.progress is not None:
            self.progress(result.frames, self.total)
