"""Ground-truth map elements in the ego window: MapTR's three classes from the dataset's HD map.

Dividers (0), pedestrian crossings (1) and boundaries (2), as defined by the map readers (see
docs/hd_map.md), clipped to the window as lines (a polygon's ring is clipped as a line, so the window's
edge never becomes an element) but not resampled: training code resamples as its head needs. An element
that leaves and re-enters the window is several elements. Pure given the indexed map; a shard's frames
are clipped at once, sharing the HD prior's crop (:class:`~priorkit.priors.hd_vector.HdSource`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from priorkit.config import RunConfig
from priorkit.priors.base import Absent, ElementSet, LogContext, Prior
from priorkit.priors.hd_vector import HdSource
from priorkit.schemas import ELEMENT_CLASS_NAMES

__all__ = ["GroundTruthPrior"]


class GroundTruthPrior(Prior):
    """The ground truth of one log (absent wherever the HD prior is, for the same reason)."""

    name = "gt"

    def __init__(self, source: HdSource):
        self.source = source

    @staticmethod
    def configured(config: RunConfig) -> bool:
        return config.hd is not None

    @classmethod
    def for_log(cls, context: LogContext) -> "GroundTruthPrior":
        return cls(HdSource.for_log(context))

    def extract(self, positions: np.ndarray) -> list[ElementSet | Absent]:
        """Each frame's elements: coords [V, 2] float32 ego metres, offsets [M + 1] int64, classes [M] int8,
        in the map's order (dividers, then crossings, then boundaries)."""
        src = self.source
        positions = np.asarray(positions, dtype=np.int64)
        out, have = src.present(positions)
        if have.size == 0:
            return out
        pieces = src.crop(positions)
        coords32 = pieces.coords.astype(np.float32)
        classes = src.hd_map.elements.classes[pieces.polyline].astype(np.int8)
        fo, po = pieces.frame_offsets, pieces.offsets
        for k in have.tolist():
            a, b = int(fo[k]), int(fo[k + 1])
            va, vb = int(po[a]), int(po[b])
            out[k] = ElementSet(coords=coords32[va:vb], offsets=po[a : b + 1] - va, classes=classes[a:b])
        return out

    def describe(self) -> dict[str, Any]:
        """JSON-able description for shard metadata."""
        hd_map = self.source.hd_map
        return {
            "kind": "ground-truth",
            "classes": list(ELEMENT_CLASS_NAMES),
            "definition": "see docs/hd_map.md: divider = painted lane boundaries (av2) / road_divider + "
            "lane_divider (nuScenes); ped_crossing = crossing polygon rings; boundary = outline rings of the "
            "merged road polygons; clipped to the window as lines, not resampled",
            "map": None if hd_map is None else hd_map.describe(),
            "attribution": [] if hd_map is None else list(hd_map.attribution),
        }
