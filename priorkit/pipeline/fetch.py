"""``fetch`` for a run: fill the cache for every log (OSM from Overpass where configured, the tiles).

The network engine is :mod:`priorkit.fetch`; this module only walks the run's logs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

from priorkit.config import RunConfig
from priorkit.errors import PriorkitError
from priorkit.pipeline.frames import iter_log_frames, log_bbox_lonlat

__all__ = ["fetch", "FetchSummary"]


@dataclass
class FetchSummary:
    """What one fetch run did, per log: the Overpass file (or the local OSM file, which needs no fetch), the
    tiles report (or the satellite prior's reason for having none)."""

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
    store = config.cache.store()
    if store.remote is not None:  # [cache] dir on an object store: what other machines fetched counts
        from priorkit.storage import register_cache

        register_cache(store)
        store.pull("osm")
    try:
        return _fetch(config, token, progress, summary)
    finally:
        if store.remote is not None:  # and share what this fetch added (also after an error: it is whole)
            store.push()


def _fetch(config: RunConfig, token: str | None, progress: Any, summary: "FetchSummary") -> "FetchSummary":
    from priorkit.errors import AuthError
    from priorkit.fetch import fetch_overpass, fetch_tiles, plan_tiles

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
            elif config.sd is not None and config.sd.osm is not None:
                names = [p.name for p in config.sd.osm]  # read by extract as they are
                entry["osm"] = {"file": names[0] if len(names) == 1 else names, "local": True}
            if config.satellite is None:
                entry["satellite"] = {"reason": "not configured"}
            else:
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

