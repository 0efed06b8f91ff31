"""The UMPE model (paper: "Method"): fuses HD / SD vector and satellite / SD raster priors into BEV tokens.

Needs the ``torch`` extra. Entry points: :class:`UMPE`, :class:`UMPEConfig`, :class:`BevGrid`, and the
host-layout adapter :class:`HostBevLayout` (MapTR on nuScenes: :func:`maptr_nuscenes_layout`).
See docs/model.md.
"""

from __future__ import annotations

from .bev_layout import HostBevLayout, identity_layout, maptr_nuscenes_layout
from .config import MAP_CLASSES, PRIOR_ORDER, PRIORKIT_CANVAS, SD_CLASSES, BevGrid, UMPEConfig
from .fusion import alpha_schedule
from .umpe import PAPER_PARAMS_M, UMPE, UMPEOutput

__all__ = [
    "BevGrid",
    "HostBevLayout",
    "MAP_CLASSES",
    "PAPER_PARAMS_M",
    "PRIORKIT_CANVAS",
    "PRIOR_ORDER",
    "SD_CLASSES",
    "UMPE",
    "UMPEConfig",
    "UMPEOutput",
    "alpha_schedule",
    "identity_layout",
    "maptr_nuscenes_layout",
]
