"""The machine-readable definitions behind priorkit's shards: frame schema, class sets, palettes.

Installed as ``priorkit.schemas``. ``frame.json`` defines schema v1's columns (types, units, meaning) with
a major.minor version; ``classes.json`` defines the 8 SD classes (with the OSM ``highway`` mapping, the
dropped values, the palette and drawing order) and the 3 map-element classes. Everything else in priorkit
(the Arrow schema, the MCAP content, the SD raster colours, the reference docs) is derived from these two
files: they are the one source of truth.
"""

from __future__ import annotations

import enum
import functools
import json
from importlib import resources
from typing import Any

__all__ = [
    "frame_schema_definition",
    "classes_definition",
    "SDClass",
    "ElementClass",
    "SD_CLASS_NAMES",
    "ELEMENT_CLASS_NAMES",
    "SD_PALETTE_RGB",
    "ELEMENT_PALETTE_RGB",
    "SD_DRAW_ORDER",
    "SD_BACKGROUND_RGB",
    "osm_highway_class",
]


@functools.lru_cache(maxsize=None)
def _load(name: str) -> dict[str, Any]:
    return json.loads(resources.files(__name__).joinpath(name).read_text(encoding="utf-8"))


def frame_schema_definition() -> dict[str, Any]:
    """The parsed ``frame.json`` (name, version, columns with type, units, meaning, nullable)."""
    return _load("frame.json")


def classes_definition() -> dict[str, Any]:
    """The parsed ``classes.json``."""
    return _load("classes.json")


_CLASSES = classes_definition()
SD_CLASS_NAMES: tuple[str, ...] = tuple(_CLASSES["sd_classes"]["names"])
ELEMENT_CLASS_NAMES: tuple[str, ...] = tuple(_CLASSES["element_classes"]["names"])

#: The 8 SD classes; the value is the class id written in ``sd_class``.
SDClass = enum.IntEnum("SDClass", {n.upper(): i for i, n in enumerate(SD_CLASS_NAMES)})
#: The 3 map-element classes; the value is the id written in ``hd_class`` / ``gt_class``.
ElementClass = enum.IntEnum("ElementClass", {n.upper(): i for i, n in enumerate(ELEMENT_CLASS_NAMES)})

#: RGB uint8 triple per SD class id.
SD_PALETTE_RGB: tuple[tuple[int, int, int], ...] = tuple(
    tuple(_CLASSES["sd_classes"]["palette_rgb"][n]) for n in SD_CLASS_NAMES
)
#: RGB uint8 triple per map-element class id.
ELEMENT_PALETTE_RGB: tuple[tuple[int, int, int], ...] = tuple(
    tuple(_CLASSES["element_classes"]["palette_rgb"][n]) for n in ELEMENT_CLASS_NAMES
)
#: RGB of SD-raster pixels with no road.
SD_BACKGROUND_RGB: tuple[int, int, int] = tuple(_CLASSES["sd_classes"]["background_rgb"])
#: SD class ids in drawing order (minor classes first, so major roads are drawn on top).
SD_DRAW_ORDER: tuple[int, ...] = tuple(SD_CLASS_NAMES.index(n) for n in _CLASSES["sd_classes"]["draw_order"])

_HIGHWAY_TO_CLASS: dict[str, int] = {
    value: SD_CLASS_NAMES.index(cls)
    for cls, values in _CLASSES["sd_classes"]["osm_highway"].items()
    for value in values
}
_FALLBACK = SD_CLASS_NAMES.index(_CLASSES["sd_classes"]["fallback"])
_DROPPED_HIGHWAY = frozenset(_CLASSES["sd_classes"]["osm_dropped_highway"])
_DROPPED_TAGS: dict[str, frozenset[str]] = {
    k: frozenset(v) for k, v in _CLASSES["sd_classes"]["osm_dropped_tags"].items()
}


def osm_highway_class(highway: str, tags: dict[str, str] | None = None) -> int | None:
    """The SD class id of an OSM way with this ``highway`` value, or None if the way is dropped.

    Dropped: values that are not roads on the ground (proposed, construction, abandoned, razed, platform,
    corridor, elevator, bus_stop) and ``area=yes`` outlines. Unknown values fall back to ``other``.
    """
    if highway in _DROPPED_HIGHWAY:
        return None
    if tags:
        for key, values in _DROPPED_TAGS.items():
            if tags.get(key) in values:
                return None
    return _HIGHWAY_TO_CLASS.get(highway, _FALLBACK)
