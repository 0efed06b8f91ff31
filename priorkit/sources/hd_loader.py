"""Load a log's HD map with the reader of its dataset: :func:`load_hd_map`.

The readers (:mod:`priorkit.sources.av2_map`, :mod:`priorkit.sources.nuscenes`) build an
:class:`~priorkit.sources.hd_map.HdMap`; this module picks one from a log's frames and caches parsed maps
per file, so the scenes of one nuScenes location share one parse.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING

from priorkit.errors import MapError
from priorkit.geometry.projection import LogCRS
from priorkit.sources.hd_map import HdMap

if TYPE_CHECKING:
    from priorkit.config import HdConfig
    from priorkit.sources.logs import LogFrames

__all__ = ["load_hd_map", "load_av2_map_file"]


@functools.lru_cache(maxsize=8)
def _nuscenes_map_cached(path_str: str, mtime_ns: int, location: str, crs: LogCRS) -> HdMap:
    from priorkit.sources.nuscenes import read_nuscenes_map

    return read_nuscenes_map(Path(path_str), location, crs)


@functools.lru_cache(maxsize=8)
def _av2_map_cached(path_str: str, mtime_ns: int, crs: LogCRS) -> HdMap:
    from priorkit.sources.av2_map import read_av2_map

    return read_av2_map(Path(path_str), crs)


def load_av2_map_file(path: Path, crs: LogCRS) -> HdMap:
    """An Argoverse 2 map archive in ``crs`` (parsed once per file and CRS, like :func:`load_hd_map`)."""
    return _av2_map_cached(str(path.resolve()), path.stat().st_mtime_ns, crs)


def load_hd_map(frames: "LogFrames", hd_cfg: "HdConfig | None" = None) -> HdMap | None:
    """The HD map of a log's frames, or None when its dataset has none.

    Argoverse 2: the log's ``map/log_map_archive_*.json`` (``frames.map_path``). nuScenes: frames whose
    CRS is ``nuscenes:<location>`` read ``<dataroot>/maps/expansion/<location>.json``, the dataroot being
    ``hd_cfg.dataroot`` or else two folders above the frames' table folder (``frames.map_path`` when the
    reader set it). Parsed maps are cached per file, so the scenes of one location share one parse.

    Raises:
        MapError: the map file is malformed (the message names the file and the element).
    """
    crs: LogCRS = frames.crs
    if crs.name.startswith("nuscenes:"):
        location = crs.name.split(":", 1)[1]
        path = None
        if hd_cfg is not None and getattr(hd_cfg, "dataroot", None) is not None:
            path = Path(hd_cfg.dataroot) / "maps" / "expansion" / f"{location}.json"
        elif frames.map_path is not None:
            path = Path(frames.map_path)
        if path is None or not path.is_file():
            raise MapError(
                f"nuScenes map expansion {path or f'maps/expansion/{location}.json'} not found for log "
                f"{frames.log_id}; install the map expansion under the dataroot or set [hd] dataroot"
            )
        hd = _nuscenes_map_cached(str(path.resolve()), path.stat().st_mtime_ns, location, crs)
        return hd.for_log(frames.log_id)
    if frames.map_path is not None and Path(frames.map_path).name.startswith("log_map_archive_"):
        path = Path(frames.map_path)
        hd = _av2_map_cached(str(path.resolve()), path.stat().st_mtime_ns, crs)
        return hd.for_log(frames.log_id)
    return None
