"""A picture of one frame, for people: ``priorkit render``.

Panels side by side, each the window's canvas (forward up, left left, ego at the centre) scaled up:
the SD raster (its stored colours) with the resampled SD polylines over it; the HD prior and the ground
truth, each class in its own colour; the satellite image where present. Every panel has the ego marker
and a 10 m scale bar; a legend strip runs below the panels; an absent prior shows its reason. Pure:
returns an RGB array.
"""

from __future__ import annotations

import cv2
import numpy as np

from priorkit.config import EgoWindow
from priorkit.errors import ShardError
from priorkit.priors.base import Absent, ElementSet, EncodedImage, VectorPrior
from priorkit.schemas import ELEMENT_CLASS_NAMES, ELEMENT_PALETTE_RGB, SD_CLASS_NAMES, SD_PALETTE_RGB
from priorkit.shards.schema import FrameRecord

__all__ = ["render_frame", "decode_image"]

_WHITE = (255, 255, 255)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def decode_image(image: EncodedImage) -> np.ndarray:
    """Decode an encoded PNG / JPEG to [H, W, 3] uint8 RGB."""
    bgr = cv2.imdecode(np.frombuffer(image.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ShardError(f"a {image.encoding} image in the shard does not decode; run `priorkit validate` on its folder")
    return bgr[..., ::-1].copy()


def _to_px(window: EgoWindow, xy: np.ndarray, scale: int) -> np.ndarray:
    uv = window.ego_to_pixel(xy)
    return np.round((uv + 0.5) * scale - 0.5).astype(np.int32)


def _decorate(panel: np.ndarray, window: EgoWindow, scale: int, title: str) -> None:
    h, w = panel.shape[:2]
    # Ego marker: a triangle at the window centre pointing forward (up).
    c = _to_px(window, np.array([[0.0, 0.0]]), scale)[0]
    tip = _to_px(window, np.array([[2.5, 0.0]]), scale)[0]
    left = _to_px(window, np.array([[-1.5, 1.2]]), scale)[0]
    right = _to_px(window, np.array([[-1.5, -1.2]]), scale)[0]
    cv2.fillPoly(panel, [np.array([tip, left, right], np.int32)], _WHITE, cv2.LINE_AA)
    cv2.circle(panel, tuple(int(v) for v in c), 2, (0, 0, 0), -1)
    # Scale bar: 10 m along the bottom edge.
    bar_px = int(round(10.0 / window.resolution_m * scale))
    y0 = h - 14
    cv2.rectangle(panel, (8, y0 - 2), (8 + bar_px, y0 + 2), _WHITE, -1)
    cv2.putText(panel, "10 m", (8, y0 - 8), _FONT, 0.45, _WHITE, 1, cv2.LINE_AA)
    cv2.putText(panel, title, (6, 16), _FONT, 0.45, _WHITE, 1, cv2.LINE_AA)
    cv2.putText(panel, "fwd", (w // 2 - 12, 34), _FONT, 0.4, _WHITE, 1, cv2.LINE_AA)


def _legend_strip(width: int, items: list[tuple[str, tuple[int, int, int]]]) -> np.ndarray:
    """A strip below the panels: a swatch and a name per item, wrapped into rows (never over the data)."""
    rows: list[list[tuple[str, tuple[int, int, int]]]] = [[]]
    x = 8
    for name, colour in items:
        item_w = 22 + 8 * len(name) + 14
        if x + item_w > width and rows[-1]:
            rows.append([])
            x = 8
        rows[-1].append((name, colour))
        x += item_w
    strip = np.zeros((10 + 18 * len(rows), width, 3), np.uint8)
    for r, row in enumerate(rows):
        x, y = 8, 18 + 18 * r
        for name, colour in row:
            cv2.rectangle(strip, (x, y - 10), (x + 14, y + 1), colour, -1)
            cv2.putText(strip, name, (x + 20, y), _FONT, 0.42, _WHITE, 1, cv2.LINE_AA)
            x += 22 + 8 * len(name) + 14
    return strip


def _absent(panel: np.ndarray, reason: str) -> None:
    h, w = panel.shape[:2]
    cv2.putText(panel, "absent:", (10, h // 2 - 10), _FONT, 0.5, _WHITE, 1, cv2.LINE_AA)
    cv2.putText(panel, reason[:34], (10, h // 2 + 12), _FONT, 0.45, _WHITE, 1, cv2.LINE_AA)


def _draw_polylines(panel: np.ndarray, window: EgoWindow, scale: int, lines: list[np.ndarray], colours: list, thickness: int) -> None:
    for pts, colour in zip(lines, colours):
        px = _to_px(window, np.asarray(pts, np.float64), scale)
        cv2.polylines(panel, [px], False, colour, thickness, cv2.LINE_AA)
        for p in px:
            cv2.circle(panel, (int(p[0]), int(p[1])), max(1, thickness), colour, -1)


def _sd_panel(record: FrameRecord, window: EgoWindow, scale: int) -> np.ndarray:
    h, w = window.height_px * scale, window.width_px * scale
    if isinstance(record.sd_raster, EncodedImage):
        panel = cv2.resize(decode_image(record.sd_raster), (w, h), interpolation=cv2.INTER_NEAREST)
    else:
        panel = np.zeros((h, w, 3), np.uint8)
    if isinstance(record.sd, VectorPrior):
        _draw_polylines(panel, window, scale, list(record.sd.points), [(0, 0, 0)] * record.sd.count, 1)
        title = f"SD: {record.sd.count} polylines"
    else:
        _absent(panel, record.sd.reason)
        title = "SD"
    _decorate(panel, window, scale, title + " (black: resampled)")
    return panel


def _hd_panel(record: FrameRecord, window: EgoWindow, scale: int) -> np.ndarray:
    h, w = window.height_px * scale, window.width_px * scale
    panel = np.full((h, w, 3), 30, np.uint8)
    parts = []
    if isinstance(record.gt, ElementSet):
        lines = [record.gt.coords[a:b] for a, b in zip(record.gt.offsets[:-1], record.gt.offsets[1:])]
        colours = [ELEMENT_PALETTE_RGB[int(c)] for c in record.gt.classes]
        _draw_polylines(panel, window, scale, lines, colours, 1)
        parts.append(f"GT {record.gt.count}")
    if isinstance(record.hd, VectorPrior):
        _draw_polylines(panel, window, scale, list(record.hd.points), [_WHITE] * record.hd.count, 1)
        parts.append(f"HD {record.hd.count}")
    if not parts:
        _absent(panel, record.hd.reason if isinstance(record.hd, Absent) else "no HD prior")
    _decorate(panel, window, scale, ", ".join(parts) if parts else "HD / GT")
    return panel


def _satellite_panel(record: FrameRecord, window: EgoWindow, scale: int) -> np.ndarray:
    h, w = window.height_px * scale, window.width_px * scale
    if isinstance(record.satellite, EncodedImage):
        panel = cv2.resize(decode_image(record.satellite), (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        panel = np.zeros((h, w, 3), np.uint8)
        _absent(panel, record.satellite.reason)
    _decorate(panel, window, scale, "satellite")
    return panel


def render_frame(record: FrameRecord, window: EgoWindow, scale: int = 3) -> np.ndarray:
    """Draw one frame: SD panel, HD/GT panel, satellite panel; returns [H', W', 3] uint8 RGB."""
    panels = [_sd_panel(record, window, scale), _hd_panel(record, window, scale), _satellite_panel(record, window, scale)]
    gap = np.full((panels[0].shape[0], 4, 3), 90, np.uint8)
    body = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
    header = np.zeros((26, body.shape[1], 3), np.uint8)
    split = record.split if record.split is not None else "-"
    cv2.putText(
        header,
        f"{record.log_id}  frame {record.frame_index}  ({record.frame_source}, split {split})",
        (6, 18), _FONT, 0.5, _WHITE, 1, cv2.LINE_AA,
    )
    legend = _legend_strip(
        body.shape[1],
        [(f"SD {n}", c) for n, c in zip(SD_CLASS_NAMES, SD_PALETTE_RGB)]
        + [(f"GT {n}", c) for n, c in zip(ELEMENT_CLASS_NAMES, ELEMENT_PALETTE_RGB)]
        + [("HD prior", _WHITE)],
    )
    return np.concatenate([header, body, legend], axis=0)
