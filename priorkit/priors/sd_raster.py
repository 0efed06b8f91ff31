"""The SD raster prior: the SD roads drawn on the window's canvas, one fixed colour per class.

Drawn with OpenCV (pixel centres at integers, which :meth:`EgoWindow.ego_to_pixel` matches), line width in
metres, minor classes first so major roads lie on top, without anti-aliasing by default so every drawn pixel
has exactly its class's colour. Segments are drawn unclipped: the canvas clips them, so a road just outside
the window still shows its half-width inside.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import cv2
import numpy as np

from priorkit.config import EgoWindow, RunConfig
from priorkit.priors.base import Absent, EncodedImage, LogContext, Prior
from priorkit.priors.sd_vector import EgoSegments, SdSource
from priorkit.schemas import SD_BACKGROUND_RGB, SD_DRAW_ORDER, SD_PALETTE_RGB

__all__ = ["SdRasterPrior", "draw_sd_index", "draw_sd_raster", "encode_sd_raster", "encode_png", "encode_png_indexed", "line_thickness_px"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Index 0 is the background, index c + 1 SD class c.
_PALETTE_LUT = np.array([SD_BACKGROUND_RGB, *SD_PALETTE_RGB], dtype=np.uint8)
_SHIFT = 4  # sub-pixel bits for cv2's fixed-point coordinates
_MAX_PX = 1 << 20  # keep fixed-point coordinates far from int32 overflow


def line_thickness_px(window: EgoWindow, line_width_m: float) -> int:
    """The drawn band's width in pixels for a width in metres: the odd integer ``2·floor(w/2) + 1``.

    The band is symmetric about the centre line, so it spans an odd number of pixels across a road
    aligned with the grid (1.5 m at 0.3 m/px: 5 px).
    """
    return 2 * int(line_width_m / window.resolution_m / 2.0 + 1e-9) + 1


def _cv2_thickness(width_px: int) -> int:
    """The ``thickness`` argument for which OpenCV draws a band ``width_px`` (odd) pixels wide.

    OpenCV's thick lines come out wider than ``thickness``: an even thickness t draws t + 1 pixels
    across, an odd one t + 2 (measured; pinned by a test), so an odd width w needs t = w - 1.
    """
    return 1 if width_px <= 1 else width_px - 1


def _fixed_point_segments(segments: EgoSegments, window: EgoWindow) -> np.ndarray:
    uv0 = window.ego_to_pixel(segments.p0)
    uv1 = window.ego_to_pixel(segments.p1)
    pts = np.stack([uv0, uv1], axis=1)  # [S, 2, 2]
    lim = _MAX_PX * (1 << _SHIFT)
    return np.clip(np.round(pts * (1 << _SHIFT)), -lim, lim).astype(np.int32)


def draw_sd_index(segments: EgoSegments, window: EgoWindow, line_width_m: float) -> np.ndarray:
    """Draw a frame's road segments as class indices: [H, W] uint8, 0 = no road, c + 1 = SD class c.

    No anti-aliasing: every drawn pixel belongs to exactly one class (the last drawn, in draw order).
    """
    if segments.p0.shape[0] == 0:
        return np.zeros((window.height_px, window.width_px), dtype=np.uint8)
    return _draw_index_fixed(_fixed_point_segments(segments, window), segments.sd_class, window, line_width_m)


def _draw_index_fixed(pts: np.ndarray, sd_class: np.ndarray, window: EgoWindow, line_width_m: float) -> np.ndarray:
    """:func:`draw_sd_index` from segments already in OpenCV fixed point ([S, 2, 2] int32)."""
    canvas = np.zeros((window.height_px, window.width_px), dtype=np.uint8)
    if pts.shape[0] == 0:
        return canvas
    thickness = _cv2_thickness(line_thickness_px(window, line_width_m))
    counts = np.bincount(sd_class, minlength=len(_PALETTE_LUT))
    for cls in SD_DRAW_ORDER:
        if counts[cls]:
            cv2.polylines(canvas, pts[sd_class == cls], False, cls + 1, thickness, cv2.LINE_8, _SHIFT)
    return canvas


def draw_sd_raster(segments: EgoSegments, window: EgoWindow, line_width_m: float, antialias: bool = False) -> np.ndarray:
    """Draw a frame's road segments; returns an [H, W, 3] uint8 RGB canvas (background black)."""
    if not antialias:
        return _PALETTE_LUT[draw_sd_index(segments, window, line_width_m)]
    canvas = np.empty((window.height_px, window.width_px, 3), dtype=np.uint8)
    canvas[:] = SD_BACKGROUND_RGB
    if segments.p0.shape[0] == 0:
        return canvas
    thickness = _cv2_thickness(line_thickness_px(window, line_width_m))
    pts = _fixed_point_segments(segments, window)
    for cls in SD_DRAW_ORDER:
        sel = segments.sd_class == cls
        if sel.any():
            cv2.polylines(canvas, pts[sel], False, SD_PALETTE_RGB[cls], thickness, cv2.LINE_AA, _SHIFT)
    return canvas


def encode_sd_raster(segments: EgoSegments, window: EgoWindow, line_width_m: float, antialias: bool = False) -> EncodedImage:
    """The SD raster prior of a frame as PNG (an 8-bit palette PNG unless anti-aliased).

    Any PNG reader decodes it to the same [H, W, 3] RGB image :func:`draw_sd_raster` returns.
    """
    if antialias:
        return encode_png(draw_sd_raster(segments, window, line_width_m, antialias=True))
    return encode_png_indexed(draw_sd_index(segments, window, line_width_m), _PALETTE_LUT)


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def encode_png_indexed(index: np.ndarray, palette_rgb: np.ndarray, level: int = 1) -> EncodedImage:
    """Losslessly encode an [H, W] uint8 index image with an [K, 3] uint8 RGB palette as an 8-bit palette PNG.

    A third of truecolour's bytes to compress; decoders expand it to [H, W, 3] RGB.
    """
    index = np.asarray(index)
    palette_rgb = np.asarray(palette_rgb, dtype=np.uint8)
    if index.dtype != np.uint8 or index.ndim != 2 or int(index.max(initial=0)) >= palette_rgb.shape[0]:
        raise ValueError("encode_png_indexed needs an [H, W] uint8 image whose values index the palette")
    h, w = index.shape
    raw = np.zeros((h, w + 1), dtype=np.uint8)
    raw[:, 1:] = index
    header = struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0)
    data = (
        _PNG_SIGNATURE
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"PLTE", palette_rgb.tobytes())
        + _png_chunk(b"IDAT", zlib.compress(raw.tobytes(), level))
        + _png_chunk(b"IEND", b"")
    )
    return EncodedImage(data=data, encoding="png")


def encode_png(rgb: np.ndarray, level: int = 1) -> EncodedImage:
    """Losslessly encode an [H, W, 3] uint8 RGB image as PNG (8-bit truecolour, filter 0, zlib ``level``).

    A minimal writer: three times faster than OpenCV's encoder on the mostly-empty SD raster, and any
    PNG reader decodes it (pinned by a test against OpenCV and Pillow).
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"encode_png needs an [H, W, 3] uint8 image, got {rgb.dtype} {rgb.shape}")
    h, w, _ = rgb.shape
    raw = np.zeros((h, 3 * w + 1), dtype=np.uint8)  # each scanline: filter byte 0, then RGB
    raw[:, 1:] = rgb.reshape(h, 3 * w)
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    data = (
        _PNG_SIGNATURE
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(raw.tobytes(), level))
        + _png_chunk(b"IEND", b"")
    )
    return EncodedImage(data=data, encoding="png")


class SdRasterPrior(Prior):
    """The SD raster prior of one log: its SD roads drawn on the window's canvas, a palette PNG per frame.

    Reads the same :class:`~priorkit.priors.sd_vector.SdSource` as the SD vector prior (its metadata is
    that prior's entry, so it adds none of its own).
    """

    name = "sd_raster"
    described_by = "sd"

    def __init__(self, source: SdSource, line_width_m: float, antialias: bool):
        self.source = source
        self.line_width_m = line_width_m
        self.antialias = antialias

    @staticmethod
    def configured(config: RunConfig) -> bool:
        return config.sd is not None

    @classmethod
    def for_log(cls, context: LogContext) -> "SdRasterPrior":
        sd = context.config.sd
        return cls(SdSource.for_log(context), sd.line_width_m, sd.antialias)

    def describe(self) -> None:
        return None

    def extract(self, positions: np.ndarray) -> list[EncodedImage | Absent]:
        """Each frame's encoded PNG (H x W, palette or RGB), or :class:`Absent`."""
        src = self.source
        out: list[Any] = src.absent(len(positions))
        inside, batch = src.segments(positions)
        if batch is None:
            return out
        if self.antialias:
            for k, j in enumerate(inside.tolist()):
                out[j] = encode_sd_raster(batch.of_frame(k), src.window, self.line_width_m, antialias=True)
            return out
        # Every frame's segments to fixed-point pixels in one pass, then one draw per frame.
        pts = _fixed_point_segments(batch.segments, src.window)
        sd_class = batch.segments.sd_class.astype(np.int64)
        bounds = batch.frame_offsets.tolist()
        for k, j in enumerate(inside.tolist()):
            a, b = bounds[k], bounds[k + 1]
            index = _draw_index_fixed(pts[a:b], sd_class[a:b], src.window, self.line_width_m)
            out[j] = encode_png_indexed(index, _PALETTE_LUT)
        return out
