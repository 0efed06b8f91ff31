"""A picture of one frame, for people: ``priorkit render``.

Panels side by side, each the window's canvas (forward up, left left, ego at the centre) scaled up:
the SD raster (its stored colours) with the resampled SD polylines over it; the HD prior and the ground
truth, each class in its own colour; the satellite image where present. Every panel has the ego marker
and a 10 m scale bar, and its caption above it (never over the data); a legend strip runs below the
panels; an absent prior shows its reason. Every text is wrapped to fit, at any scale. Pure: returns an
RGB array.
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
_BLACK = (0, 0, 0)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_MARGIN = 6  # pixels left of (and between) texts
_PANEL_GAP = 4


def font_scale(scale: int) -> float:
    """The font size (OpenCV's ``fontScale``) of the labels at ``scale`` screen pixels per canvas pixel."""
    return 0.35 if scale <= 1 else (0.42 if scale == 2 else 0.5)


def text_width(text: str, fs: float) -> int:
    """Width in pixels of ``text`` drawn in the label font at size ``fs``."""
    return cv2.getTextSize(text, _FONT, fs, 1)[0][0]


def _split_word(word: str, room: int, fs: float) -> list[str]:
    """A word too wide for ``room`` pixels in pieces that fit, cut after ``-`` / ``_`` where possible."""
    pieces, cur = [], ""
    for ch in word:
        if cur and text_width(cur + ch, fs) > room:
            cut = max(cur.rfind("-"), cur.rfind("_"))
            if 0 < cut < len(cur) - 1:
                pieces.append(cur[: cut + 1])
                cur = cur[cut + 1 :]
            else:
                pieces.append(cur)
                cur = ""
        cur += ch
    return pieces + [cur]


def fit_text(text: str, width_px: int, fs: float) -> list[str]:
    """``text`` cut into lines that each fit ``width_px`` pixels (less a margin each side) at font size
    ``fs``: at spaces where it can; a word longer than a line after ``-`` / ``_``, or between characters."""
    room = max(width_px - 2 * _MARGIN, 1)
    lines: list[str] = []
    line = ""
    for word in text.split():
        pieces = [word] if text_width(word, fs) <= room else _split_word(word, room, fs)
        for i, piece in enumerate(pieces):
            candidate = (line + (" " if i == 0 else "") + piece) if line else piece
            if text_width(candidate, fs) <= room:
                line = candidate
            else:
                lines.append(line)
                line = piece
    return [*lines, line] if line or not lines else lines


def _line_height(fs: float) -> int:
    (_, h), base = cv2.getTextSize("Ag", _FONT, fs, 1)
    return h + base + 4


def _text_strip(text: str, width: int, fs: float) -> np.ndarray:
    """A black strip holding ``text``, wrapped to ``width``."""
    lines = fit_text(text, width, fs)
    lh = _line_height(fs)
    strip = np.zeros((lh * len(lines) + 4, width, 3), np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(strip, line, (_MARGIN, lh * (i + 1) - 2), _FONT, fs, _WHITE, 1, cv2.LINE_AA)
    return strip


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def decode_image(image: EncodedImage) -> np.ndarray:
    """Decode an encoded PNG / JPEG to [H, W, 3] uint8 RGB."""
    bgr = cv2.imdecode(np.frombuffer(image.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ShardError(f"a {image.encoding} image in the shard does not decode; run `priorkit validate` on its folder")
    return bgr[..., ::-1].copy()


def _to_px(window: EgoWindow, xy: np.ndarray, scale: int) -> np.ndarray:
    uv = window.ego_to_pixel(xy)
    return np.round((uv + 0.5) * scale - 0.5).astype(np.int32)


def _decorate(panel: np.ndarray, window: EgoWindow, scale: int) -> None:
    """The ego marker and a 10 m scale bar (its label above it); titles go in the caption above the panel."""
    h, w = panel.shape[:2]
    fs = font_scale(scale) * 0.9
    # Ego marker: a triangle at the window centre pointing forward (up), outlined so it shows on any colour.
    c = _to_px(window, np.array([[0.0, 0.0]]), scale)[0]
    tip = _to_px(window, np.array([[2.5, 0.0]]), scale)[0]
    left = _to_px(window, np.array([[-1.5, 1.2]]), scale)[0]
    right = _to_px(window, np.array([[-1.5, -1.2]]), scale)[0]
    tri = np.array([tip, left, right], np.int32)
    cv2.fillPoly(panel, [tri], _WHITE, cv2.LINE_AA)
    cv2.polylines(panel, [tri], True, _BLACK, 1, cv2.LINE_AA)
    cv2.circle(panel, tuple(int(v) for v in c), max(1, scale // 2), _BLACK, -1)
    # Scale bar: 10 m along the bottom edge.
    bar_px = int(round(10.0 / window.resolution_m * scale))
    y0 = h - 8
    cv2.rectangle(panel, (4, y0 - 2), (4 + bar_px, y0 + 1), _BLACK, -1)
    cv2.rectangle(panel, (5, y0 - 1), (3 + bar_px, y0), _WHITE, -1)
    label_y = y0 - 6
    cv2.putText(panel, "10 m", (4, label_y), _FONT, fs, _BLACK, 3, cv2.LINE_AA)
    cv2.putText(panel, "10 m", (4, label_y), _FONT, fs, _WHITE, 1, cv2.LINE_AA)


def _legend_strip(width: int, items: list[tuple[str, tuple[int, int, int]]], fs: float) -> np.ndarray:
    """A strip below the panels: a swatch and a name per item, wrapped into rows (never over the data);
    every item fits the width (a name too long for it is cut into lines of its own)."""
    lh = _line_height(fs)
    swatch = max(8, lh - 6)
    placed: list[tuple[int, int, str, tuple[int, int, int] | None]] = []  # (x, row, text, swatch colour)
    x, row = _MARGIN, 0
    for name, colour in items:
        lines = fit_text(name, width - swatch - 6, fs)
        item_w = swatch + 6 + max(text_width(t, fs) for t in lines) + 14
        if x + item_w > width and x > _MARGIN:
            x, row = _MARGIN, row + 1
        for i, line in enumerate(lines):
            placed.append((x, row + i, line, colour if i == 0 else None))
        if len(lines) > 1:
            x, row = _MARGIN, row + len(lines)
        else:
            x += item_w
    rows = max((r for _, r, _, _ in placed), default=0) + 1
    strip = np.zeros((8 + lh * rows, width, 3), np.uint8)
    for x, r, text, colour in placed:
        y = lh * (r + 1)
        if colour is not None:
            cv2.rectangle(strip, (x, y - swatch + 1), (x + swatch, y), colour, -1)
            cv2.rectangle(strip, (x, y - swatch + 1), (x + swatch, y), (128, 128, 128), 1)
        cv2.putText(strip, text, (x + swatch + 6, y - 1), _FONT, fs, _WHITE, 1, cv2.LINE_AA)
    return strip


def _absent(panel: np.ndarray, reason: str, scale: int) -> None:
    h, w = panel.shape[:2]
    fs = font_scale(scale)
    lines = ["absent:", *fit_text(reason, w, fs)]
    lh = _line_height(fs)
    y = h // 4  # above the ego marker at the centre
    for i, line in enumerate(lines):
        cv2.putText(panel, line, (_MARGIN, y + lh * (i + 1)), _FONT, fs, _WHITE, 1, cv2.LINE_AA)


def _draw_polylines(panel: np.ndarray, window: EgoWindow, scale: int, lines: list[np.ndarray], colours: list, thickness: int) -> None:
    for pts, colour in zip(lines, colours):
        px = _to_px(window, np.asarray(pts, np.float64), scale)
        cv2.polylines(panel, [px], False, colour, thickness, cv2.LINE_AA)
        for p in px:
            cv2.circle(panel, (int(p[0]), int(p[1])), max(1, thickness), colour, -1)


def _sd_panel(record: FrameRecord, window: EgoWindow, scale: int) -> tuple[str, np.ndarray]:
    h, w = window.height_px * scale, window.width_px * scale
    if isinstance(record.sd_raster, EncodedImage):
        panel = cv2.resize(decode_image(record.sd_raster), (w, h), interpolation=cv2.INTER_NEAREST)
    else:
        panel = np.zeros((h, w, 3), np.uint8)
    if isinstance(record.sd, VectorPrior):
        _draw_polylines(panel, window, scale, list(record.sd.points), [_BLACK] * record.sd.count, 1)
        title = f"SD raster, {_plural(record.sd.count, 'SD polyline')}"
    else:
        _absent(panel, record.sd.reason, scale)
        title = "SD raster, SD polylines"
    _decorate(panel, window, scale)
    return title, panel


def _hd_panel(record: FrameRecord, window: EgoWindow, scale: int) -> tuple[str, np.ndarray]:
    h, w = window.height_px * scale, window.width_px * scale
    panel = np.full((h, w, 3), 30, np.uint8)
    parts = []
    if isinstance(record.gt, ElementSet):
        lines = [record.gt.coords[a:b] for a, b in zip(record.gt.offsets[:-1], record.gt.offsets[1:])]
        colours = [ELEMENT_PALETTE_RGB[int(c)] for c in record.gt.classes]
        _draw_polylines(panel, window, scale, lines, colours, 1)
        parts.append(f"GT {_plural(record.gt.count, 'element')}")
    if isinstance(record.hd, VectorPrior):
        _draw_polylines(panel, window, scale, list(record.hd.points), [_WHITE] * record.hd.count, 1)
        parts.append(f"HD {_plural(record.hd.count, 'polyline')}")
    if not parts:
        _absent(panel, record.hd.reason if isinstance(record.hd, Absent) else "no HD prior", scale)
    _decorate(panel, window, scale)
    return (", ".join(parts) if parts else "HD prior, GT"), panel


def _satellite_panel(record: FrameRecord, window: EgoWindow, scale: int) -> tuple[str, np.ndarray]:
    h, w = window.height_px * scale, window.width_px * scale
    if isinstance(record.satellite, EncodedImage):
        panel = cv2.resize(decode_image(record.satellite), (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        panel = np.zeros((h, w, 3), np.uint8)
        _absent(panel, record.satellite.reason, scale)
    _decorate(panel, window, scale)
    return "satellite", panel


def render_frame(record: FrameRecord, window: EgoWindow, scale: int = 3) -> np.ndarray:
    """Draw one frame: SD panel, HD/GT panel, satellite panel; returns [H', W', 3] uint8 RGB.

    From the top: a header (log, frame, source, split), a caption above each panel, the panels (only the
    data, the ego marker and the scale bar on them), and the legend. Every text is wrapped to the width it
    has, whatever ``scale`` (screen pixels per canvas pixel, at least 1).

    Raises:
        ValueError: ``scale`` is below 1.
    """
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale!r}")
    scale = int(scale)
    fs = font_scale(scale)
    titled = [_sd_panel(record, window, scale), _hd_panel(record, window, scale), _satellite_panel(record, window, scale)]
    pw = titled[0][1].shape[1]
    captions = [_text_strip(title, pw, fs) for title, _ in titled]
    cap_h = max(c.shape[0] for c in captions)
    columns = [np.concatenate([np.pad(c, ((0, cap_h - c.shape[0]), (0, 0), (0, 0))), panel], axis=0)
               for c, (_, panel) in zip(captions, titled)]
    gap = np.full((columns[0].shape[0], _PANEL_GAP, 3), 90, np.uint8)
    body = np.concatenate([columns[0], gap, columns[1], gap, columns[2]], axis=1)
    split = record.split if record.split is not None else "none"
    header = _text_strip(f"{record.log_id} frame {record.frame_index} ({record.frame_source}, split {split}); forward is up", body.shape[1], fs)
    legend = _legend_strip(
        body.shape[1],
        [(f"SD {n}", c) for n, c in zip(SD_CLASS_NAMES, SD_PALETTE_RGB)]
        + [("SD polyline, resampled", _BLACK)]
        + [(f"GT {n}", c) for n, c in zip(ELEMENT_CLASS_NAMES, ELEMENT_PALETTE_RGB)]
        + [("HD prior", _WHITE)],
        fs,
    )
    return np.concatenate([header, body, legend], axis=0)
