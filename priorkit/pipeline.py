"""plan / extract for one run, composed of the sources, priors and shard writers.

Per log, every source is parsed, projected and indexed once (:class:`LogExtractor`; the OSM extract once
per process, its projection once per CRS); per shard, the SD clip and resample run over all its frames at
once; per frame, the rest is an index lookup, a draw and a warp. Frames are cut into shards by
(log, frame_index // frames_per_shard), so the output does not depend on the number or kind of workers
(:class:`ShardWriter` serves both executors); each shard is written under a temporary name and renamed,
and the manifest is saved after every shard.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

import priorkit
from priorkit.config import EgoWindow, RunConfig
from priorkit.errors import ConfigError, InputError, PriorkitError, ShardError
from priorkit.executors import run_tasks
from priorkit.priors.base import NOT_CONFIGURED, Absent
from priorkit.priors.sd_raster import encode_sd_raster
from priorkit.priors.sd_vector import (
    OUTSIDE_COVERAGE,
    batch_segments,
    sd_coverage,
    sd_vector_priors,
    window_corners_world,
)
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import MANIFEST_NAME, Manifest, ShardEntry, load_manifest, shard_index_of, shard_stem
from priorkit.shards.parquet import write_parquet_shard
from priorkit.shards.schema import SCHEMA_VERSION, FrameRecord, arrow_schema, records_to_table, shard_metadata
from priorkit.priors.ground_truth import GroundTruthBuilder
from priorkit.priors.hd_vector import HdPrior
from priorkit.priors.satellite import SatellitePrior
from priorkit.sources.av2 import AV2_ATTRIBUTION, read_av2_log
from priorkit.sources.hd_map import load_hd_map
from priorkit.sources.lanes import lane_frames_jointly, lane_maps_for_log
from priorkit.geometry.projection import LogCRS
from priorkit.sources.logs import LogFrames, read_gps_log
from priorkit.sources.nuscenes import read_nuscenes_scenes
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
    "fetch",
    "align",
]

#: The reason recorded for the HD prior and ground truth when the window holds a cut of the map's crop.
AT_MAP_CROP = "window reaches the HD map's crop edge"

#: The reason recorded for the SD priors when the config names an Overpass endpoint that was not fetched.
OSM_NOT_FETCHED = "OSM not fetched (run priorkit fetch)"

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


def read_log_frames(config: RunConfig, path: Path) -> list[LogFrames]:
    """Read the frames of one configured entry with the configured source and rate.

    Most sources give one log per entry; a nuScenes dataroot gives one per scene. ``lanes`` samples ego
    poses along the HD map of an Argoverse 2 log (frame_source "lanes", split by area).
    """
    frames = config.frames
    rate = frames.effective_rate_hz
    if frames.source == "av2":
        return [read_av2_log(path, rate_hz=rate, city=frames.city)]
    if frames.source == "gps":
        return [read_gps_log(path, rate_hz=rate)]
    if frames.source == "nuscenes":
        corrections = config.hd.corrections if config.hd is not None else {}
        return read_nuscenes_scenes(path, version=frames.nuscenes_version, rate_hz=rate, corrections=corrections)
    if frames.source == "lanes":
        result = _lane_sets(config).get(str(path))
        if result is None:
            raise ConfigError(f"{path} is not in [frames] logs")
        if isinstance(result, PriorkitError):
            raise result
        return [f for f, _ in result]
    raise ConfigError(f"[frames] source = {frames.source!r} is not available")


_LANE_SETS: dict[tuple[str, str], dict[str, Any]] = {}


def _lane_sets(config: RunConfig) -> dict[str, Any]:
    """Lane frames of every entry of a ``lanes`` run, area-split jointly per CRS (cached per process).

    Returns ``{entry: [(LogFrames, split report), ...] or the PriorkitError reading it}``.
    """
    key = (str(config.path), config.config_hash())
    if key not in _LANE_SETS:
        maps_of: dict[str, Any] = {}
        for path in log_paths(config):
            try:
                maps_of[str(path)] = lane_maps_for_log(path, config.frames, config.hd)
            except PriorkitError as exc:
                maps_of[str(path)] = exc
        good = [(p, m) for p, ms in maps_of.items() if not isinstance(ms, PriorkitError) for m in ms]
        sets = lane_frames_jointly([m for _, m in good], config.frames, config.window)
        result: dict[str, Any] = {p: v for p, v in maps_of.items() if isinstance(v, PriorkitError)}
        for (p, _), item in zip(good, sets):
            log.info("lane frames of %s: %s", item[0].log_id, item[1])
            result.setdefault(p, []).append(item)
        _LANE_SETS.clear()
        _LANE_SETS[key] = result
    return _LANE_SETS[key]


def iter_log_frames(config: RunConfig) -> Iterator[LogFrames | PriorkitError]:
    """Every configured log's frames; an entry that cannot be read yields its error instead (never raises)."""
    for _, item in _iter_entries(config):
        yield item


def _iter_entries(config: RunConfig) -> Iterator[tuple[Path, LogFrames | PriorkitError]]:
    """(config entry, its frames or the error reading them) for every log; a log id seen twice is an error."""
    seen: dict[str, Path] = {}
    for path in log_paths(config):
        try:
            logs = read_log_frames(config, path)
        except PriorkitError as exc:
            yield path, exc
            continue
        except Exception as exc:  # a reader bug or an input it did not foresee: report it, go on
            log.debug("reading %s failed", path, exc_info=True)
            yield path, InputError(f"{path} cannot be read ({type(exc).__name__}: {exc}); check the file")
            continue
        for frames in logs:
            if frames.log_id in seen:
                yield path, ConfigError(
                    f"log id {frames.log_id!r} of {frames.source_path} is also the id of {seen[frames.log_id]}; "
                    "shards are named by log id, so give the logs distinct names (folder or file stem)"
                )
                continue
            seen[frames.log_id] = frames.source_path
            yield path, frames


def log_bbox_lonlat(frames: LogFrames, window: EgoWindow) -> tuple[float, float, float, float]:
    """(min_lon, min_lat, max_lon, max_lat) of every window of a log (ego positions ± half diagonal)."""
    r = window.half_diagonal_m
    xs = np.concatenate([frames.x_m - r, frames.x_m + r, frames.x_m - r, frames.x_m + r])
    ys = np.concatenate([frames.y_m - r, frames.y_m - r, frames.y_m + r, frames.y_m + r])
    lon, lat = frames.crs.to_lonlat(xs, ys)
    # Rounded outwards to 1e-5 degrees (about a metre): plan, fetch and extract agree on the cache key.
    q = 1e5
    return (
        math.floor(float(lon.min()) * q) / q,
        math.floor(float(lat.min()) * q) / q,
        math.ceil(float(lon.max()) * q) / q,
        math.ceil(float(lat.max()) * q) / q,
    )


# ------------------------------------------------------------------------------------------------ per log


_PROJECTED: dict[tuple[int, LogCRS], tuple[OsmRoads, RoadNetwork]] = {}


def _projected(roads: OsmRoads, crs: LogCRS) -> RoadNetwork:
    """``project_roads`` cached per (extract, CRS): the logs of one city share their projected index.

    The entry holds the extract itself, so its id cannot be reused by another while cached.
    """
    key = (id(roads), crs)
    hit = _PROJECTED.get(key)
    if hit is None or hit[0] is not roads:
        if len(_PROJECTED) >= 2:
            _PROJECTED.pop(next(iter(_PROJECTED)))
        hit = _PROJECTED[key] = (roads, project_roads(roads, crs))
    return hit[1]


def _satellite_zooms(config: RunConfig, frames: LogFrames) -> list[int]:
    """The zooms the satellite prior uses over a log (the design's rule at each frame's latitude)."""
    from priorkit.geometry.tiles import MAX_LAT_DEG
    from priorkit.priors.satellite import frame_corners_lonlat, frame_zoom

    _, lat = frame_corners_lonlat(config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad)
    cfg = config.satellite
    return sorted({frame_zoom(config.window, cfg.tile_size_px, row) for row in lat if abs(row.mean()) < MAX_LAT_DEG - 0.01})


def _osm_for_log(config: RunConfig, frames: LogFrames) -> tuple[OsmRoads | None, str | None]:
    """A log's OSM roads (parsed once per file and process), or None with the reason SD is absent."""
    sd = config.sd
    if sd is None:
        return None, NOT_CONFIGURED
    if sd.osm is not None:
        return read_osm_roads(sd.osm), None
    from priorkit.fetch import overpass_osm_path

    path = overpass_osm_path(sd.overpass, log_bbox_lonlat(frames, config.window), config.cache.dir, sd.overpass_tile_deg)
    if not path.exists():
        log.warning("log %s: %s has not been fetched from %s; run `priorkit fetch`", frames.log_id, path.name, sd.overpass)
        return None, OSM_NOT_FETCHED
    return read_osm_roads(path), None


@dataclass
class LogExtractor:
    """Everything needed to extract one log's frames, built once per log.

    ``network``: the OSM roads in the log's CRS (None where SD is absent for the whole log, with
    ``sd_reason``); ``sd_covered`` [F]: whether each frame's window lies inside the extract's coverage;
    ``chunk_offsets`` / ``chunks``: each frame's candidate index chunks; ``hd`` / ``gt``: the HD prior and
    ground truth (None: not configured); ``satellite``: the satellite prior (None: not configured).
    """

    config: RunConfig
    frames: LogFrames
    network: RoadNetwork | None
    sd_reason: str | None
    sd_covered: np.ndarray
    chunk_offsets: np.ndarray
    chunks: np.ndarray
    hd: HdPrior | None = None
    gt: GroundTruthBuilder | None = None
    satellite: SatellitePrior | None = None
    sources: dict[str, Any] = field(default_factory=dict)
    hd_clear: np.ndarray | None = None

    @classmethod
    def for_log(cls, config: RunConfig, frames: LogFrames) -> "LogExtractor":
        """Parse, project and index every configured source for one log.

        Raises:
            PriorkitError: a source file is missing or malformed (the message names it).
        """
        window = config.window
        n = len(frames)
        sources: dict[str, Any] = {
            "frames": {
                "kind": config.frames.source,
                "log": frames.source_path.name,
                "frame_source": frames.frame_source,
                "rate_hz": config.frames.effective_rate_hz,
                "attribution": [AV2_ATTRIBUTION] if config.frames.source in ("av2", "lanes") else [],
            }
        }
        roads, sd_reason = _osm_for_log(config, frames)
        network = None
        covered = np.zeros(n, dtype=bool)
        offsets = np.zeros(n + 1, dtype=np.int64)
        chunks = np.zeros(0, dtype=np.int64)
        if roads is not None:
            network = _projected(roads, frames.crs)
            covered = sd_coverage(roads.bounds_lonlat, window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad)
            if not covered.any():
                log.warning(
                    "log %s: none of its %d frames lies inside the OSM extract %s (bounds %s); its SD priors are "
                    "absent. Check the extract, and that the log's lat/lon are not swapped",
                    frames.log_id, n, roads.path.name, [round(b, 5) for b in roads.bounds_lonlat],
                )
            # Grown by half a line width and a pixel: a road just outside the window still paints its edge.
            margin_m = config.sd.line_width_m / 2.0 + window.resolution_m
            corners = window_corners_world(window, frames.x_m, frames.y_m, frames.yaw_rad, margin_m=margin_m)
            offsets, chunks = network.query_windows(corners)
            sources["sd"] = {**roads.describe(), "line_width_m": config.sd.line_width_m, "antialias": config.sd.antialias}
            if config.sd.overpass is not None:
                sources["sd"]["endpoint"] = config.sd.overpass.split("?", 1)[0]  # never a key in a query
        else:
            sources["sd"] = {"kind": "absent", "reason": sd_reason}
        hd = gt = None
        hd_clear = None
        if config.hd is not None:
            hd_map = load_hd_map(frames, config.hd)
            if hd_map is not None:
                hd_clear = hd_map.windows_clear_of_cuts(
                    frames.x_m, frames.y_m, frames.yaw_rad, window.half_length_m, window.half_width_m
                )
            hd = HdPrior.for_log(hd_map, window, config.hd.perturb)
            gt = GroundTruthBuilder.for_log(hd_map, window)
            sources["hd"] = hd.describe()
            sources["gt"] = gt.describe()
        else:
            sources["hd"] = sources["gt"] = {"kind": "absent", "reason": NOT_CONFIGURED}
        satellite = None
        if config.satellite is not None:
            satellite = SatellitePrior.for_log(config.satellite, window, frames.crs, config.cache.dir)
            sources["satellite_zooms"] = _satellite_zooms(config, frames)
        else:
            sources["satellite"] = {"kind": "absent", "reason": NOT_CONFIGURED}
        return cls(config, frames, network, sd_reason, covered, offsets, chunks, hd, gt, satellite, sources, hd_clear)

    def metadata(self) -> dict[str, Any]:
        """The shard metadata for this log's shards (the satellite's zooms as used so far)."""
        sources = dict(self.sources)
        if self.satellite is not None:
            # The log's zooms, not those this worker happened to use: metadata must not depend on workers.
            sources["satellite"] = {**self.satellite.describe(), "zooms": sources.pop("satellite_zooms")}
        return shard_metadata(
            window_json=self.config.window.to_json(),
            crs_json=self.frames.crs.to_json(),
            sources=sources,
            config_hash=self.config.config_hash(),
            log_id=self.frames.log_id,
            priorkit_version=priorkit.__version__,
        )

    def records(self, positions: np.ndarray) -> list[FrameRecord]:
        """Extract every prior of the frames at ``positions`` (a shard's frames; SD vectorised over them).

        Raises:
            ShardError: a frame's extraction failed for a reason that is not a PriorkitError (the message
                names the log and frame).
        """
        frames = self.frames
        positions = np.asarray(positions, dtype=np.int64)
        try:
            sd_batch = self._sd_batch(positions)
        except PriorkitError:
            raise
        except Exception as exc:
            first, last = int(frames.frame_index[positions[0]]), int(frames.frame_index[positions[-1]])
            raise ShardError(
                f"log {frames.log_id} frames {first}..{last}: SD extraction failed ({type(exc).__name__}: {exc})"
            ) from exc
        out = []
        for k, i in enumerate(positions.tolist()):
            try:
                out.append(self._record(i, sd_batch[k]))
            except PriorkitError:
                raise
            except Exception as exc:  # a bug or a bad value in one frame: name the frame, lose nothing else
                raise ShardError(
                    f"log {frames.log_id} frame {int(frames.frame_index[i])}: extraction failed "
                    f"({type(exc).__name__}: {exc})"
                ) from exc
        return out

    def _record(self, i: int, sd_pair: tuple[Any, Any]) -> FrameRecord:
        frames = self.frames
        pose = frames.pose(i)
        sd, sd_raster = sd_pair
        not_configured = Absent(NOT_CONFIGURED)
        hd, hd_offset = self.hd.extract(pose) if self.hd is not None else (not_configured, None)
        gt = self.gt.extract(pose) if self.gt is not None else not_configured
        if self.hd_clear is not None and not self.hd_clear[i] and not isinstance(hd, Absent):
            # The window holds a point where the map's crop cuts a lane: the road would seem to end there.
            # Absent, not partial (as SD is at the OSM extract's edge).
            hd, hd_offset, gt = Absent(AT_MAP_CROP), None, Absent(AT_MAP_CROP)
        satellite = self.satellite.extract(pose) if self.satellite is not None else not_configured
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
            hd=hd,
            sd=sd,
            satellite=satellite,
            sd_raster=sd_raster,
            gt=gt,
            hd_offset=hd_offset,
        )

    def _sd_batch(self, positions: np.ndarray) -> list[tuple[Any, Any]]:
        """(SD vector prior, SD raster) of each frame at ``positions``, or their Absent reasons."""
        if self.network is None:
            reason = Absent(self.sd_reason or NOT_CONFIGURED)
            return [(reason, reason)] * positions.size
        outside = Absent(OUTSIDE_COVERAGE)
        out: list[tuple[Any, Any]] = [(outside, outside)] * positions.size
        inside = np.flatnonzero(self.sd_covered[positions])
        if inside.size == 0:
            return out
        frames, window, sd_cfg = self.frames, self.config.window, self.config.sd
        batch = batch_segments(
            self.network, self.chunk_offsets, self.chunks, positions[inside], frames.x_m, frames.y_m, frames.yaw_rad
        )
        vectors = sd_vector_priors(batch, window, self.network.sd_class)
        for k, j in enumerate(inside.tolist()):
            raster = encode_sd_raster(batch.of_frame(k), window, sd_cfg.line_width_m, sd_cfg.antialias)
            out[j] = (vectors[k], raster)
        return out


def shard_tasks(frames: LogFrames, frames_per_shard: int) -> list[tuple[int, np.ndarray]]:
    """(shard_index, frame positions) for every shard of a log: a pure function of the frame indices."""
    shard = shard_index_of(frames.frame_index, frames_per_shard)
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


def _write_shard(extractor: LogExtractor, out_dir: Path, shard_index: int, positions: np.ndarray) -> ShardResult:
    frames = extractor.frames
    config = extractor.config
    try:
        records = extractor.records(positions)
        metadata = extractor.metadata()
        schema = arrow_schema(config.window.points_per_polyline, metadata)
        table = records_to_table(records, schema)
        stem = shard_stem(frames.log_id, shard_index)
        entries = []
        for fmt in config.output.format:
            path = out_dir / f"{stem}.{fmt}"
            if fmt == "parquet":
                write_parquet_shard(table, path)
            else:
                from priorkit.shards.mcap import write_mcap_shard

                write_mcap_shard(table, metadata, path)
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


#: Input files larger than this are fingerprinted by size and mtime rather than read through.
_HASH_LIMIT_BYTES = 4 << 30


def _fingerprint(path: Path) -> str:
    """sha256 of a file (``size:mtime`` for files over 4 GiB, where reading them through costs minutes)."""
    st = path.stat()
    if st.st_size > _HASH_LIMIT_BYTES:
        return f"size:{st.st_size}:mtime_ns:{st.st_mtime_ns}"
    return sha256_of_file(path)


def _run_inputs(config: RunConfig) -> dict[str, str]:
    """Fingerprints of the run-level input files (a local OSM extract)."""
    if config.sd is not None and config.sd.osm is not None:
        return {f"osm:{config.sd.osm.name}": _fingerprint(config.sd.osm)}
    return {}


def _log_inputs(frames: LogFrames) -> dict[str, str]:
    """Fingerprints of a log's own files: its pose file (or GPS log) and its HD map file."""
    from priorkit.sources.av2 import POSE_FILE

    files = []
    src = frames.source_path
    if src.is_file():
        files.append(src)
    elif (src / POSE_FILE).is_file():
        files.append(src / POSE_FILE)
    if frames.map_path is not None and Path(frames.map_path).is_file() and Path(frames.map_path) not in files:
        files.append(Path(frames.map_path))
    return {f.name: _fingerprint(f) for f in files}


def _prepare_out_dir(out_dir: Path, config: RunConfig, overwrite: bool) -> Manifest:
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} is a file; pass a folder (it is created if missing)")
    out_dir.mkdir(parents=True, exist_ok=True)
    fresh = Manifest(
        config_hash=config.config_hash(),
        priorkit_version=priorkit.__version__,
        schema_version=SCHEMA_VERSION,
        inputs=_run_inputs(config),
    )
    for tmp in out_dir.glob(".*.tmp-*"):
        tmp.unlink()  # leftovers of a killed run: never complete, never listed
    if not (out_dir / MANIFEST_NAME).exists():
        return fresh
    if overwrite:
        try:
            old_names = list(load_manifest(out_dir).shards)
        except ShardError:
            log.warning("%s: the old manifest is unreadable; its shards are replaced as they are rewritten", out_dir)
            old_names = []
        for name in old_names:
            (out_dir / name).unlink(missing_ok=True)
        fresh.save(out_dir)  # never a manifest listing shards that are gone
        return fresh
    old = load_manifest(out_dir)
    if old.schema_version.split(".")[0] != SCHEMA_VERSION.split(".")[0] or old.priorkit_version != fresh.priorkit_version:
        raise ConfigError(
            f"{out_dir} was written by priorkit {old.priorkit_version} (schema v{old.schema_version}); this is "
            f"priorkit {fresh.priorkit_version} (schema v{SCHEMA_VERSION}): pass --overwrite to redo its shards"
        )
    if old.config_hash != fresh.config_hash:
        raise ConfigError(
            f"{out_dir} holds shards of another config (hash {old.config_hash[:12]}, this one "
            f"{fresh.config_hash[:12]}); pass --overwrite to replace them or choose another --out"
        )
    changed = sorted(k for k in set(old.inputs) | set(fresh.inputs) if old.inputs.get(k) != fresh.inputs.get(k))
    if changed:
        raise ConfigError(
            f"{out_dir} holds shards made from other input files ({', '.join(changed)} changed since); "
            "pass --overwrite to redo them or choose another --out"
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
    manifest = _prepare_out_dir(out_dir, config, overwrite)
    report = ExtractReport(out_dir=out_dir)
    state = _RunState(manifest, report, out_dir, progress)
    frames_by_log: dict[str, LogFrames] = {}
    entries: dict[str, str] = {}
    tasks: list[tuple[str, int, np.ndarray]] = []
    for entry, item in _iter_entries(config):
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
        inputs = _log_inputs(frames)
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
            if _done(manifest, out_dir, frames.log_id, shard_index, config.output.format):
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
            state.record(_result_from_row(row))
    elif tasks:
        global _WRITER
        _WRITER = ShardWriter(config, out_dir, frames_by_log)  # forked workers inherit it, frames and all
        try:
            for result in run_tasks(_local_task, tasks, workers):
                state.record(result)
        finally:
            _WRITER = None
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


class ShardWriter:
    """Writes shards of any log: builds a log's sources once and keeps them while its shards come.

    The one worker behind both executors. Locally it is created in the driver with every log's frames
    (forked workers inherit them); on Ray each worker actor creates its own and reads a log's frames
    from its config entry when it first meets the log. A log whose sources cannot be built fails each of
    its shards with that error, built once.
    """

    def __init__(self, config: RunConfig, out_dir: str | Path, frames_by_log: dict[str, LogFrames] | None = None) -> None:
        self.config = config
        self.out_dir = Path(out_dir)
        self.frames_by_log = dict(frames_by_log or {})
        self._log_id: str | None = None
        self._extractor: LogExtractor | PriorkitError | None = None

    def _frames(self, log_id: str, entry: str | None) -> LogFrames:
        if log_id not in self.frames_by_log:
            if entry is None:
                raise ShardError(f"log {log_id}: its frames are not known to this worker")
            found = {f.log_id: f for f in read_log_frames(self.config, Path(entry))}
            if log_id not in found:
                raise ShardError(f"log {log_id} is no longer in {entry}; rerun extract")
            self.frames_by_log = found  # one entry's logs at a time
        return self.frames_by_log[log_id]

    def _extractor_for(self, log_id: str, entry: str | None) -> LogExtractor:
        if self._log_id != log_id:
            self._log_id = log_id
            try:
                self._extractor = LogExtractor.for_log(self.config, self._frames(log_id, entry))
            except PriorkitError as exc:
                self._extractor = exc
        if isinstance(self._extractor, PriorkitError):
            raise self._extractor
        assert self._extractor is not None
        return self._extractor

    def write(self, log_id: str, shard_index: int, positions: np.ndarray, entry: str | None = None) -> ShardResult:
        """Write one shard; never raises (the error is in the result)."""
        try:
            extractor = self._extractor_for(log_id, entry)
        except PriorkitError as exc:
            return ShardResult(log_id, shard_index, error=str(exc))
        except Exception as exc:  # reported by the driver, never lost
            log.debug("log %s: building its sources failed", log_id, exc_info=True)
            return ShardResult(log_id, shard_index, error=f"{type(exc).__name__}: {exc}")
        return _write_shard(extractor, self.out_dir, shard_index, np.asarray(positions, dtype=np.int64))

    def __call__(self, row: dict[str, Any]) -> dict[str, Any]:
        """The Ray Data map function: a task row in, a JSON result row out."""
        result = self.write(row["log_id"], int(row["shard_index"]), row["positions"], row["entry"])
        return {"result": json.dumps(_result_to_json(result))}


_WRITER: ShardWriter | None = None  # the driver's writer, inherited by forked local workers


def _local_task(task: tuple[str, int, np.ndarray]) -> ShardResult:
    if _WRITER is None:  # pragma: no cover - extract() sets it before any task runs
        raise RuntimeError("no shard writer: tasks run only inside extract()")
    return _WRITER.write(*task)


def _result_to_json(result: ShardResult) -> dict[str, Any]:
    return {
        "log_id": result.log_id,
        "shard_index": result.shard_index,
        "entries": [dataclasses.asdict(e) for e in result.entries],
        "error": result.error,
        "frames": result.frames,
    }


def _result_from_row(row: dict[str, Any]) -> ShardResult:
    data = json.loads(row["result"])
    return ShardResult(
        log_id=data["log_id"],
        shard_index=data["shard_index"],
        entries=tuple(ShardEntry(**e) for e in data["entries"]),
        error=data["error"],
        frames=data["frames"],
    )


# ------------------------------------------------------------------------------------------------ plan


def plan(config: RunConfig) -> list[dict[str, Any]]:
    """What fetch and extract would do, per log (JSON-able dicts; reads only local files and the cache).

    Per log: frames, CRS, bbox; SD: the extract, or the Overpass request and whether it is cached, and
    how many frames lie inside the coverage; HD: the map and how many frames it covers; satellite: zooms,
    tiles needed, cached, missing and the requests a fetch would send (token redacted).
    """
    from priorkit.fetch import overpass_osm_path, plan_tiles

    out: list[dict[str, Any]] = []
    split_reports: dict[str, dict[str, Any]] = {}
    if config.frames.source == "lanes":
        for result in _lane_sets(config).values():
            if not isinstance(result, PriorkitError):
                split_reports.update({f.log_id: r for f, r in result})
    for item in iter_log_frames(config):
        if isinstance(item, PriorkitError):
            out.append({"error": str(item)})
            continue
        frames = item
        entry: dict[str, Any] = {
            "log_id": frames.log_id,
            "source": config.frames.source,
            "frame_source": frames.frame_source,
            "frames": len(frames),
            "rate_hz": config.frames.effective_rate_hz,
            "crs": frames.crs.to_json(),
            "bbox_lonlat": list(log_bbox_lonlat(frames, config.window)) if len(frames) else None,
            "shards": len(shard_tasks(frames, config.output.frames_per_shard)),
        }
        splits = [s for s in frames.split.tolist() if s is not None]
        if splits:
            entry["splits"] = {k: splits.count(k) for k in sorted(set(splits))}
        if frames.log_id in split_reports:
            entry["area_split"] = split_reports[frames.log_id]
        if not len(frames):
            out.append(entry)
            continue
        try:
            if config.sd is None:
                entry["sd"] = {"reason": NOT_CONFIGURED}
            else:
                sd: dict[str, Any] = {}
                if config.sd.overpass is not None:
                    bbox = log_bbox_lonlat(frames, config.window)
                    path = overpass_osm_path(config.sd.overpass, bbox, config.cache.dir, config.sd.overpass_tile_deg)
                    sd.update({"overpass": config.sd.overpass, "cached": path.exists(), "cache_file": path.name})
                roads, reason = _osm_for_log(config, frames)
                if roads is not None:
                    covered = sd_coverage(roads.bounds_lonlat, config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad)
                    sd.update({"osm": roads.path.name, "ways": roads.count, "frames_in_coverage": int(covered.sum())})
                else:
                    sd["reason"] = reason
                entry["sd"] = sd
            if config.hd is None:
                entry["hd"] = {"reason": NOT_CONFIGURED}
            else:
                hd_map = load_hd_map(frames, config.hd)
                entry["hd"] = (
                    {"reason": "no HD map for this log"}
                    if hd_map is None
                    else {**hd_map.describe(), "frames_in_map": int(np.sum(hd_map.contains(frames.x_m, frames.y_m)))}
                )
            if config.satellite is None:
                entry["satellite"] = {"reason": NOT_CONFIGURED}
            else:
                tiles = plan_tiles(
                    config.satellite, config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad, config.cache.dir
                )
                entry["satellite"] = tiles.to_json()
        except PriorkitError as exc:
            entry["error"] = str(exc)
        out.append(entry)
    return out


# ------------------------------------------------------------------------------------------------ fetch


@dataclass
class FetchSummary:
    """What one fetch run did, per log: the Overpass file and the tiles report."""

    logs: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when everything needed is now in the cache (or known to have no coverage)."""
        return not self.failures


def fetch(
    config: RunConfig,
    token: str | None = None,
    progress: Callable[[str, int, int, float], None] | None = None,
) -> FetchSummary:
    """Fill the cache for every log: OSM from Overpass (where configured) and the satellite tiles.

    The only stage that talks to a network. ``token``: the tile provider's access token (from
    ``MAPBOX_ACCESS_TOKEN`` or ``--token``; never stored). ``progress(what, done, total, per_s)``.

    Raises:
        AuthError: the tile server refused the token (nothing is retried; what was fetched stays cached).
    """
    from priorkit.errors import AuthError
    from priorkit.fetch import fetch_overpass, fetch_tiles, plan_tiles

    summary = FetchSummary()
    for item in iter_log_frames(config):
        if isinstance(item, PriorkitError):
            summary.failures.append({"what": "log", "error": str(item)})
            continue
        frames = item
        entry: dict[str, Any] = {"log_id": frames.log_id}
        if not len(frames):
            summary.logs.append(entry)
            continue
        try:
            if config.sd is not None and config.sd.overpass is not None:
                bbox = log_bbox_lonlat(frames, config.window)
                path = fetch_overpass(
                    config.sd.overpass,
                    bbox,
                    config.cache.dir,
                    config.sd.overpass_tile_deg,
                    progress=(lambda d, t, r: progress("osm", d, t, r)) if progress else None,
                )
                entry["osm"] = {"endpoint": config.sd.overpass, "bbox_lonlat": list(bbox), "file": path.name}
            if config.satellite is not None:
                tile_plan = plan_tiles(
                    config.satellite, config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad, config.cache.dir
                )
                report = fetch_tiles(
                    config.satellite,
                    tile_plan,
                    config.cache.dir,
                    token,
                    progress=(lambda d, t, r: progress("tiles", d, t, r)) if progress else None,
                )
                entry["tiles"] = report.to_json()
                if not report.ok:
                    summary.failures.append(
                        {"what": f"tiles of log {frames.log_id}", "error": f"{len(report.failed)} tile(s) failed, "
                         f"{report.cancelled} not attempted; rerun `priorkit fetch` to retry them"}
                    )
        except AuthError:
            raise
        except PriorkitError as exc:
            summary.failures.append({"what": f"log {frames.log_id}", "error": str(exc)})
        summary.logs.append(entry)
    return summary


# ------------------------------------------------------------------------------------------------ align


def align(config: RunConfig) -> list[dict[str, Any]]:
    """The rigid OSM ↔ HD-map offset of every log's map area (JSON-able dicts, one per log).

    OSM road centrelines are matched against the HD map's road centrelines (not lane centrelines), over
    the whole map of the log; see :func:`priorkit.align.estimate_offset`.
    """
    from priorkit.align import estimate_offset

    if config.sd is None:
        raise ConfigError(f"{config.path or 'config'}: align needs an [sd] section (the OSM roads)")
    results: list[dict[str, Any]] = []
    for item in iter_log_frames(config):
        if isinstance(item, PriorkitError):
            results.append({"error": str(item)})
            continue
        frames = item
        try:
            hd_map = load_hd_map(frames, config.hd)
            if hd_map is None:
                results.append({
                    "log_id": frames.log_id,
                    "error": "no HD map for this log; align compares OSM with a dataset's own map "
                    "(Argoverse 2 or nuScenes logs)",
                })
                continue
            roads, reason = _osm_for_log(config, frames)
            if roads is None:
                results.append({"log_id": frames.log_id, "error": f"no OSM roads: {reason}"})
                continue
            result = estimate_offset(project_roads(roads, frames.crs), hd_map)
            entry = {"log_id": frames.log_id, **result.to_json()}
            if frames.crs.name.startswith("nuscenes:"):
                location = frames.crs.name.split(":", 1)[1]
                previous = tuple(config.hd.corrections.get(location, (0.0, 0.0, 0.0))) if config.hd else (0.0, 0.0, 0.0)
                entry["corrections_entry"] = {location: list(result.as_correction(previous))}
            results.append(entry)
        except PriorkitError as exc:
            results.append({"log_id": frames.log_id, "error": str(exc)})
    return results
