"""plan / extract for one run, composed of the sources, priors and shard writers.

Per log, every source is parsed, projected and indexed once (:class:`LogExtractor`); per frame, the work
is an index lookup, a clip, a resample, a draw and a warp. Frames are cut into shards by
(log, frame_index // frames_per_shard), so the output does not depend on the number of workers; each shard
is written under a temporary name and renamed, and the manifest is saved after every shard.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

import priorkit
from priorkit.config import EgoWindow, RunConfig
from priorkit.errors import ConfigError, PriorkitError, ShardError
from priorkit.executors import run_tasks
from priorkit.priors.base import NOT_CONFIGURED, Absent, Pose
from priorkit.priors.sd_raster import draw_sd_raster, encode_png
from priorkit.priors.sd_vector import OUTSIDE_COVERAGE, frame_segments, sd_coverage, sd_vector_prior, window_corners_world
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import MANIFEST_NAME, Manifest, ShardEntry, load_manifest, shard_index_of, shard_stem
from priorkit.shards.parquet import write_parquet_shard
from priorkit.shards.schema import SCHEMA_VERSION, FrameRecord, arrow_schema, records_to_table, shard_metadata
from priorkit.sources.av2 import AV2_ATTRIBUTION, read_av2_log
from priorkit.sources.logs import LogFrames, read_gps_log
from priorkit.sources.osm import OsmRoads, RoadNetwork, project_roads, read_osm_roads

__all__ = [
    "log_paths",
    "read_log_frames",
    "iter_log_frames",
    "log_bbox_lonlat",
    "LogExtractor",
    "ExtractReport",
    "extract",
    "plan",
]

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------ frames


def log_paths(config: RunConfig) -> list[Path]:
    """The configured logs (globs already expanded by the config loader).

    Raises:
        ConfigError: no log is configured.
    """
    if not config.frames.logs:
        raise ConfigError(f"{config.path or 'config'}: [frames] logs is empty; list the logs to extract")
    return list(config.frames.logs)


def read_log_frames(config: RunConfig, path: Path) -> LogFrames:
    """Read one log's frames with the configured source and rate."""
    frames = config.frames
    rate = frames.effective_rate_hz
    if frames.source == "av2":
        return read_av2_log(path, rate_hz=rate, city=frames.city)
    if frames.source == "gps":
        return read_gps_log(path, rate_hz=rate)
    raise ConfigError(f"[frames] source = {frames.source!r} is not available in this build")


def iter_log_frames(config: RunConfig) -> Iterator[LogFrames | PriorkitError]:
    """Every configured log's frames; a log that cannot be read yields its error instead (never raises)."""
    for path in log_paths(config):
        try:
            yield read_log_frames(config, path)
        except PriorkitError as exc:
            yield exc


def log_bbox_lonlat(frames: LogFrames, window: EgoWindow) -> tuple[float, float, float, float]:
    """(min_lon, min_lat, max_lon, max_lat) of every window of a log (ego positions ± half diagonal)."""
    r = window.half_diagonal_m
    xs = np.concatenate([frames.x_m - r, frames.x_m + r, frames.x_m - r, frames.x_m + r])
    ys = np.concatenate([frames.y_m - r, frames.y_m - r, frames.y_m + r, frames.y_m + r])
    lon, lat = frames.crs.to_lonlat(xs, ys)
    return (float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max()))


# ------------------------------------------------------------------------------------------------ per log


def _osm_roads(config: RunConfig) -> OsmRoads | None:
    """The run's OSM extract (parsed once per process), or None where SD is not configured."""
    sd = config.sd
    if sd is None:
        return None
    if sd.osm is not None:
        return read_osm_roads(sd.osm)
    raise ConfigError("[sd] overpass is not available in this build; use [sd] osm = \"extract.osm.pbf\"")


@dataclass
class LogExtractor:
    """Everything needed to extract one log's frames, built once per log.

    ``network``: the OSM roads in the log's CRS (None where SD is absent for the whole log, with
    ``sd_reason``); ``sd_covered`` [F]: whether each frame's window lies inside the extract's coverage;
    ``chunk_offsets`` / ``chunks``: each frame's candidate index chunks.
    """

    config: RunConfig
    frames: LogFrames
    network: RoadNetwork | None
    sd_reason: str | None
    sd_covered: np.ndarray
    chunk_offsets: np.ndarray
    chunks: np.ndarray
    sources: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def for_log(cls, config: RunConfig, frames: LogFrames, roads: OsmRoads | None) -> "LogExtractor":
        """Project and index the sources for one log."""
        window = config.window
        n = len(frames)
        sources: dict[str, Any] = {
            "frames": {
                "kind": config.frames.source,
                "log": frames.source_path.name,
                "frame_source": frames.frame_source,
                "rate_hz": config.frames.effective_rate_hz,
                "attribution": [AV2_ATTRIBUTION] if config.frames.source == "av2" else [],
            }
        }
        network = None
        sd_reason: str | None = NOT_CONFIGURED
        covered = np.zeros(n, dtype=bool)
        offsets = np.zeros(n + 1, dtype=np.int64)
        chunks = np.zeros(0, dtype=np.int64)
        if roads is not None:
            network = project_roads(roads, frames.crs)
            sd_reason = None
            covered = sd_coverage(roads.bounds_lonlat, window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad)
            offsets, chunks = network.query_windows(window_corners_world(window, frames.x_m, frames.y_m, frames.yaw_rad))
            sources["sd"] = {**roads.describe(), "line_width_m": config.sd.line_width_m, "antialias": config.sd.antialias}
        else:
            sources["sd"] = {"kind": "absent", "reason": NOT_CONFIGURED}
        for name in ("hd", "satellite"):
            sources[name] = {"kind": "absent", "reason": NOT_CONFIGURED}
        return cls(config, frames, network, sd_reason, covered, offsets, chunks, sources)

    def metadata(self) -> dict[str, Any]:
        """The shard metadata for this log's shards."""
        return shard_metadata(
            window_json=self.config.window.to_json(),
            crs_json=self.frames.crs.to_json(),
            sources=self.sources,
            config_hash=self.config.config_hash(),
            log_id=self.frames.log_id,
            priorkit_version=priorkit.__version__,
        )

    def record(self, i: int) -> FrameRecord:
        """Extract every prior of the frame at position ``i``."""
        frames, window = self.frames, self.config.window
        pose = frames.pose(i)
        sd, sd_raster = self._sd(i, pose)
        not_configured = Absent(NOT_CONFIGURED)
        return FrameRecord(
            log_id=frames.log_id,
            frame_index=pose.frame_index,
            timestamp_ns=pose.timestamp_ns,
            frame_source=frames.frame_source,
            split=frames.split[i],
            lat=pose.lat_deg,
            lon=pose.lon_deg,
            yaw=pose.yaw_rad,
            ego_x=pose.x_m,
            ego_y=pose.y_m,
            hd=not_configured,
            sd=sd,
            satellite=not_configured,
            sd_raster=sd_raster,
            gt=not_configured,
            hd_offset=None,
        )

    def _sd(self, i: int, pose: Pose) -> tuple[Any, Any]:
        if self.network is None:
            reason = Absent(self.sd_reason or NOT_CONFIGURED)
            return reason, reason
        if not self.sd_covered[i]:
            return Absent(OUTSIDE_COVERAGE), Absent(OUTSIDE_COVERAGE)
        window, sd_cfg = self.config.window, self.config.sd
        segments = frame_segments(self.network, self.chunks[self.chunk_offsets[i] : self.chunk_offsets[i + 1]], pose)
        vector = sd_vector_prior(segments, window, self.network.sd_class)
        raster = encode_png(draw_sd_raster(segments, window, sd_cfg.line_width_m, sd_cfg.antialias))
        return vector, raster

    def shard_tasks(self) -> list[tuple[int, np.ndarray]]:
        """(shard_index, frame positions) for every shard of this log."""
        shard = self.frames.frame_index // self.config.output.frames_per_shard
        return [(int(s), np.flatnonzero(shard == s)) for s in np.unique(shard)]


# ------------------------------------------------------------------------------------------------ extract


@dataclass(frozen=True)
class ShardResult:
    """What a worker returns for one shard: its entries, or the error that stopped it."""

    log_id: str
    shard_index: int
    entries: tuple[ShardEntry, ...] = ()
    error: str | None = None
    frames: int = 0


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


_WORKER: LogExtractor | None = None  # the log a forked worker extracts (set before the pool forks)
_WORKER_OUT: Path | None = None


def _write_shard(extractor: LogExtractor, out_dir: Path, shard_index: int, positions: np.ndarray) -> ShardResult:
    frames = extractor.frames
    config = extractor.config
    records = []
    try:
        for i in positions.tolist():
            try:
                records.append(extractor.record(i))
            except PriorkitError:
                raise
            except Exception as exc:  # a bug or a bad value in one frame: name the frame, lose nothing else
                raise ShardError(
                    f"log {frames.log_id} frame {int(frames.frame_index[i])}: extraction failed "
                    f"({type(exc).__name__}: {exc})"
                ) from exc
        schema = arrow_schema(config.window.points_per_polyline, extractor.metadata())
        table = records_to_table(records, schema)
        stem = shard_stem(frames.log_id, shard_index)
        entries = []
        for fmt in config.output.format:
            path = out_dir / f"{stem}.{fmt}"
            if fmt == "parquet":
                write_parquet_shard(table, path)
            else:
                raise ConfigError(f"[output] format {fmt!r} is not available in this build")
            entries.append(
                ShardEntry(
                    name=path.name,
                    format=fmt,
                    log_id=frames.log_id,
                    shard_index=shard_index,
                    frames=len(records),
                    sha256=sha256_of_file(path),
                    bytes=path.stat().st_size,
                    first_frame_index=records[0].frame_index,
                    last_frame_index=records[-1].frame_index,
                )
            )
        return ShardResult(frames.log_id, shard_index, tuple(entries), frames=len(records))
    except PriorkitError as exc:
        return ShardResult(frames.log_id, shard_index, error=str(exc))
    except Exception as exc:  # never crash the run for one shard
        log.debug("shard %s/%d failed", frames.log_id, shard_index, exc_info=True)
        return ShardResult(frames.log_id, shard_index, error=f"{type(exc).__name__}: {exc}")


def _worker_task(task: tuple[int, np.ndarray]) -> ShardResult:
    assert _WORKER is not None and _WORKER_OUT is not None  # set by extract() before forking
    return _write_shard(_WORKER, _WORKER_OUT, task[0], task[1])


def _prepare_out_dir(out_dir: Path, config: RunConfig, overwrite: bool) -> Manifest:
    out_dir.mkdir(parents=True, exist_ok=True)
    fresh = Manifest(config_hash=config.config_hash(), priorkit_version=priorkit.__version__, schema_version=SCHEMA_VERSION)
    for tmp in out_dir.glob(".*.tmp-*"):
        tmp.unlink()  # leftovers of a killed run: never complete, never listed
    if not (out_dir / MANIFEST_NAME).exists():
        return fresh
    old = load_manifest(out_dir)
    if overwrite:
        for name in old.shards:
            (out_dir / name).unlink(missing_ok=True)
        return fresh
    if old.config_hash != fresh.config_hash:
        raise ConfigError(
            f"{out_dir} holds shards of another config (hash {old.config_hash[:12]}, this one "
            f"{fresh.config_hash[:12]}); pass --overwrite to replace them or choose another --out"
        )
    old.failures = []
    return old


def _done(manifest: Manifest, out_dir: Path, log_id: str, shard_index: int, formats: Sequence[str]) -> bool:
    stem = shard_stem(log_id, shard_index)
    for fmt in formats:
        entry = manifest.shards.get(f"{stem}.{fmt}")
        path = out_dir / f"{stem}.{fmt}"
        if entry is None or not path.exists() or path.stat().st_size != entry.bytes:
            return False
    return True


def extract(
    config: RunConfig,
    out_dir: Path,
    *,
    overwrite: bool = False,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> ExtractReport:
    """Write every configured log's shards and the manifest into ``out_dir``.

    A log that cannot be read, or a shard that fails, is reported in the manifest's ``failures`` and in the
    returned report; the rest of the run goes on. A rerun with the same config skips the shards already
    listed; ``overwrite`` redoes everything.

    Args:
        progress: called as ``progress(frames_done_now, frames_total_known)`` after each shard.
    """
    global _WORKER, _WORKER_OUT
    out_dir = Path(out_dir)
    manifest = _prepare_out_dir(out_dir, config, overwrite)
    report = ExtractReport(out_dir=out_dir)
    roads = _osm_roads(config)
    total = 0
    for item in iter_log_frames(config):
        if isinstance(item, PriorkitError):
            failure = {"what": "log", "error": str(item)}
            log.error("%s", item)
            report.failures.append(failure)
            continue
        frames = item
        if len(frames) == 0:
            failure = {"what": f"log {frames.log_id}", "error": f"{frames.source_path}: no frames at the configured rate"}
            report.failures.append(failure)
            continue
        extractor = LogExtractor.for_log(config, frames, roads)
        manifest.logs[frames.log_id] = {
            "source": str(frames.source_path.name),
            "frames": len(frames),
            "crs": frames.crs.to_json(),
            "split": sorted({s for s in frames.split.tolist() if s is not None}),
        }
        tasks = []
        for shard_index, positions in extractor.shard_tasks():
            if _done(manifest, out_dir, frames.log_id, shard_index, config.output.format):
                report.skipped.append(shard_stem(frames.log_id, shard_index))
            else:
                tasks.append((shard_index, positions))
        total += sum(len(p) for _, p in tasks)
        _WORKER, _WORKER_OUT = extractor, out_dir
        try:
            for result in run_tasks(_worker_task, tasks, workers):
                if result.error is not None:
                    log.error("shard %s: %s", shard_stem(result.log_id, result.shard_index), result.error)
                    report.failures.append({"what": f"shard {shard_stem(result.log_id, result.shard_index)}", "error": result.error})
                else:
                    for entry in result.entries:
                        manifest.add(entry)
                        report.written.append(entry)
                    report.frames_written += result.frames
                manifest.failures = report.failures
                manifest.save(out_dir)
                if progress is not None:
                    progress(result.frames, total)
        finally:
            _WORKER, _WORKER_OUT = None, None
    manifest.failures = report.failures
    manifest.save(out_dir)
    return report


# ------------------------------------------------------------------------------------------------ plan


def plan(config: RunConfig) -> list[dict[str, Any]]:
    """What an extract would do, per log: frames, CRS, bbox, SD coverage (JSON-able dicts)."""
    roads = _osm_roads(config)
    out: list[dict[str, Any]] = []
    for item in iter_log_frames(config):
        if isinstance(item, PriorkitError):
            out.append({"error": str(item)})
            continue
        frames = item
        entry: dict[str, Any] = {
            "log_id": frames.log_id,
            "source": config.frames.source,
            "frames": len(frames),
            "rate_hz": config.frames.effective_rate_hz,
            "crs": frames.crs.to_json(),
            "bbox_lonlat": list(log_bbox_lonlat(frames, config.window)) if len(frames) else None,
            "shards": len(np.unique(frames.frame_index // config.output.frames_per_shard)),
        }
        if roads is not None and len(frames):
            covered = sd_coverage(roads.bounds_lonlat, config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad)
            entry["sd"] = {"osm": roads.path.name, "ways": roads.count, "frames_in_coverage": int(covered.sum())}
        else:
            entry["sd"] = {"reason": NOT_CONFIGURED if roads is None else "no frames"}
        out.append(entry)
    return out
