"""Ground-truth map elements in the ego window: MapTR's three classes from the dataset's HD map.

Dividers (0), pedestrian crossings (1) and boundaries (2), as defined by the map readers (see
docs/hd_map.md), clipped to the window as lines (a polygon's ring is clipped as a line, so the window's
edge never becomes an element) but not resampled: training code resamples as its head needs. An element
that leaves and re-enters the window is several elements. Pure given the indexed map.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from priorkit.config import EgoWindow
from priorkit.priors.base import Absent, ElementSet, Pose
from priorkit.priors.hd_vector import NO_HD_MAP, OUTSIDE_HD_MAP
from priorkit.schemas import ELEMENT_CLASS_NAMES
from priorkit.sources.hd_map import HdMap

__all__ = ["GroundTruthBuilder"]


@dataclass(frozen=True)
class GroundTruthBuilder:
    """The ground truth of one log. Build with :meth:`for_log`, then call :meth:`extract` per frame."""

    hd_map: HdMap | None
    window: EgoWindow

    @classmethod
    def for_log(cls, hd_map: HdMap | None, window: EgoWindow) -> "GroundTruthBuilder":
        """The ground truth of a log whose map is ``hd_map`` (None: absent in every frame)."""
        return cls(hd_map=hd_map, window=window)

    def extract(self, pose: Pose) -> ElementSet | Absent:
        """One frame's elements: coords [V, 2] float32 ego metres, offsets [M + 1] int64, classes [M] int8.

        Elements come in the map's order (dividers, then crossings, then boundaries).
        """
        hd = self.hd_map
        if hd is None:
            return Absent(NO_HD_MAP)
        if not hd.contains(pose.x_m, pose.y_m):
            return Absent(OUTSIDE_HD_MAP)
        w = self.window
        pieces = hd.elements.crop(pose.x_m, pose.y_m, pose.yaw_rad, w.half_length_m, w.half_width_m)
        return ElementSet(
            coords=pieces.coords.astype(np.float32),
            offsets=pieces.offsets.astype(np.int64),
            classes=hd.elements.classes[pieces.parent].astype(np.int8),
        )

    def describe(self) -> dict[str, Any]:
        """JSON-able description for shard metadata."""
        return {
            "kind": "ground-truth",
            "classes": list(ELEMENT_CLASS_NAMES),
            "definition": "see docs/hd_map.md: divider = painted lane boundaries (av2) / road_divider + "
            "lane_divider (nuScenes); ped_crossing = crossing polygon rings; boundary = outline rings of the "
            "merged road polygons; clipped to the window as lines, not resampled",
            "map": None if self.hd_map is None else self.hd_map.describe(),
            "attribution": [] if self.hd_map is None else list(self.hd_map.attribution),
        }
