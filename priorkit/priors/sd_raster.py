"""The SD raster prior: the SD roads drawn on the window's canvas, one fixed colour per class.

Drawn with OpenCV (pixel centres at integers, which :meth:`EgoWindow.ego_to_pixel` matches), line width in
metres, minor classes first so major roads lie on top, without anti-aliasing by default so every drawn pixel
has exactly its class's colour. Segments are drawn unclipped: the canvas clips them, so a road just outside
the window still shows its half-width inside.
"""

from __future__ import annotations

import cv2
import numpy as np

from priorkit.config import EgoWindow
from priorkit.priors.base import EncodedImage
from priorkit.priors.sd_vector import EgoSegments
from priorkit.schemas import SD_DRAW_ORDER, SD_PALETTE_RGB

__all__ = ["draw_sd_raster", "encode_png", "line_thickness_px"]

_SHIFT = 4  # sub-pixel bits for cv2's fixed-point coordinates
_MAX_PX = 1 << 20  # keep fixed-point coordinates far from int32 overflow


def line_thickness_px(window: EgoWindow, line_width_m: float) -> int:
    """Line width in whole pixels (at least 1) for a width in metres."""
    return max(1, int(round(line_width_m / window.resolution_m)))


def draw_sd_raster(segments: EgoSegments, window: EgoWindow, line_width_m: float, antialias: bool = False) -> np.ndarray:
    """Draw a frame's road segments; returns an [H, W, 3] uint8 RGB canvas (background black)."""
    canvas = np.zeros((window.height_px, window.width_px, 3), dtype=np.uint8)
    if segments.p0.shape[0] == 0:
        return canvas
    thickness = line_thickness_px(window, line_width_m)
    line_type = cv2.LINE_AA if antialias else cv2.LINE_8
    uv0 = window.ego_to_pixel(segments.p0)
    uv1 = window.ego_to_pixel(segments.p1)
    pts = np.stack([uv0, uv1], axis=1)  # [S, 2, 2]
    pts = np.clip(np.round(pts * (1 << _SHIFT)), -_MAX_PX * (1 << _SHIFT), _MAX_PX * (1 << _SHIFT)).astype(np.int32)
    for cls in SD_DRAW_ORDER:
        sel = segments.sd_class == cls
        if sel.any():
            cv2.polylines(canvas, pts[sel], False, SD_PALETTE_RGB[cls], thickness, line_type, _SHIFT)
    return canvas


def encode_png(rgb: np.ndarray) -> EncodedImage:
    """Losslessly encode an [H, W, 3] uint8 RGB image as PNG."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:  # pragma: no cover - cv2 only fails on invalid arrays
        raise ValueError("PNG encoding failed")
    return EncodedImage(data=buf.tobytes(), encoding="png")
