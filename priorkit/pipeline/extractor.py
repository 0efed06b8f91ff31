"""The per-log extractor: a loop over the configured priors, a shard's frames at a time.

Per log, every configured prior (:data:`priorkit.priors.PRIORS`) is built once from its source (the
sources two priors share are built once for both, through a :class:`~priorkit.priors.base.LogContext`);
per shard, each prior extracts all the shard's frames at once, and the frames' values become
:class:`~priorkit.shards.schema.FrameRecord` rows.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

import priorkit
from priorkit.config import RunConfig
from priorkit.errors import PriorkitError, ShardError
from priorkit.geometry.ego_state import COMMANDS, EgoFrame, ego_frames, ego_state
from priorkit.priors import PRIORS
from priorkit.priors.base import NOT_CONFIGURED, Absent, LogContext, Prior, VectorPrior
from priorkit.shards.schema import FrameRecord, shard_metadata
from priorkit.sources.av2 import AV2_ATTRIBUTION
from priorkit.sources.logs import LogFrames

__all__ = ["LogExtractor", "NO_TRACK_REASON"]

#: Why frames without a recorded drive (the ``lanes`` source) have no ego state.
NO_TRACK_REASON = "the frames are sampled along the map (frame_source lanes), not a recorded drive: no ego state"

log = logging.getLogger(__name__)


@dataclass
class LogExtractor:
    """Everything needed to extract one log's frames, built once per log (:meth:`for_log`).

    ``priors``: the configured priors by name, in registry order; ``registry``: every prior class the
    run knows (the unconfigured ones are absent, "not configured", in every frame).
    """

    config: RunConfig
    frames: LogFrames
    priors: dict[str, Prior]
    registry: tuple[type[Prior], ...] = PRIORS

    @classmethod
    def for_log(cls, config: RunConfig, frames: LogFrames, registry: Sequence[type[Prior]] = PRIORS) -> "LogExtractor":
        """Parse, project and index every configured prior's source for one log.

        Raises:
            PriorkitError: a source file is missing or malformed (the message names it).
        """
        context = LogContext(config, frames)
        priors = {p.name: p.for_log(context) for p in registry if p.configured(config)}
        return cls(config, frames, priors, tuple(registry))

    def metadata(self) -> dict[str, Any]:
        """The shard metadata for this log's shards (the same for every shard and worker)."""
        config, frames = self.config, self.frames
        sources: dict[str, Any] = {
            "frames": {
                "kind": config.frames.source,
                "log": frames.source_path.name,
                "frame_source": frames.frame_source,
                "rate_hz": config.frames.effective_rate_hz,
                "attribution": [AV2_ATTRIBUTION] if config.frames.source in ("av2", "av2-scenario", "lanes") else [],
            }
        }
        for prior_cls in self.registry:
            prior = self.priors.get(prior_cls.name)
            if prior is not None:
                described = prior.describe()
                if described is not None:
                    sources[prior_cls.name] = described
            elif prior_cls.described_by is None:
                sources[prior_cls.name] = {"kind": "absent", "reason": NOT_CONFIGURED}
        md = shard_metadata(
            window_json=config.window.to_json(),
            crs_json=frames.crs.to_json(),
            sources=sources,
            config_hash=config.config_hash(),
            log_id=frames.log_id,
            priorkit_version=priorkit.__version__,
        )
        ego = config.ego
        md["ego_state"] = {
            "future_horizon_s": ego.future_horizon_s,
            "future_rate_hz": ego.future_rate_hz,
            "command_threshold_m": ego.command_threshold_m,
            "difference_step_s": ego.difference_step_s,
            "commands": list(COMMANDS),
            "poses": None if frames.track is None else len(frames.track),
            "absent_reason": NO_TRACK_REASON if frames.track is None else None,
        }
        return md

    def ego(self, positions: np.ndarray) -> list[EgoFrame | Absent]:
        """The ego state of the frames at ``positions`` [F], from the log's full-rate poses
        (:mod:`priorkit.geometry.ego_state`); Absent for frames without a recorded drive."""
        f, cfg = self.frames, self.config.ego
        if f.track is None:
            return [Absent(NO_TRACK_REASON)] * len(positions)
        state = ego_state(
            f.track, f.timestamp_ns[positions], f.x_m[positions], f.y_m[positions], f.yaw_rad[positions],
            horizon_s=cfg.future_horizon_s, rate_hz=cfg.future_rate_hz,
            command_threshold_m=cfg.command_threshold_m, difference_step_s=cfg.difference_step_s,
        )
        return list(ego_frames(state))

    def values(self, positions: np.ndarray) -> dict[str, list[Any]]:
        """Every prior's values of the frames at ``positions`` [F]: ``{name: [value or Absent] * F}``.

        Raises:
            ShardError: a prior failed for a reason that is not a PriorkitError (the message names the
                log, the frames and the prior).
        """
        frames = self.frames
        positions = np.asarray(positions, dtype=np.int64)
        out: dict[str, list[Any]] = {}
        for prior_cls in self.registry:
            name = prior_cls.name
            prior = self.priors.get(name)
            if prior is None:
                out[name] = [Absent(NOT_CONFIGURED)] * positions.size
                continue
            try:
                out[name] = prior.extract(positions)
            except PriorkitError:
                raise
            except Exception as exc:  # a bug or a bad value: name the frames, lose no other shard
                first, last = int(frames.frame_index[positions[0]]), int(frames.frame_index[positions[-1]])
                raise ShardError(
                    f"log {frames.log_id} frames {first}..{last}: the {name} prior failed ({type(exc).__name__}: {exc})"
                ) from exc
        return out

    def records(self, positions: np.ndarray) -> list[FrameRecord]:
        """The frames at ``positions`` (a shard's frames) as records, every prior extracted at once."""
        f = self.frames
        positions = np.asarray(positions, dtype=np.int64)
        values = self.values(positions)
        hd, sd, sat, raster, gt = (values[k] for k in ("hd", "sd", "satellite", "sd_raster", "gt"))
        ego = self.ego(positions)
        tokens = f.sample_token
        out = []
        for k, i in enumerate(positions.tolist()):
            out.append(
                FrameRecord(
                    log_id=f.log_id,
                    frame_index=int(f.frame_index[i]),
                    timestamp_ns=int(f.timestamp_ns[i]),
                    frame_source=f.frame_source,
                    split=f.split[i],
                    lat=float(f.lat_deg[i]),
                    lon=float(f.lon_deg[i]),
                    yaw=float(f.yaw_rad[i]),
                    ego_x=float(f.x_m[i]),
                    ego_y=float(f.y_m[i]),
                    hd=hd[k],
                    sd=sd[k],
                    satellite=sat[k],
                    sd_raster=raster[k],
                    gt=gt[k],
                    hd_offset=hd[k].offset if isinstance(hd[k], VectorPrior) else None,
                    sample_token=None if tokens is None else tokens[i],
                    ego=ego[k],
                )
            )
        return out
