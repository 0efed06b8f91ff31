"""The satellite prior: the ego window cut out of Web Mercator raster tiles with one affine warp.

Per frame (the design's Satellite convention):

1. The window's four corners go ego → log CRS (``p_log = ego + R(yaw) · p``) → WGS84 (``LogCRS``).
2. Zoom: the coarsest whose ground resolution at the frame's latitude (the corners' mean) is at least as
   fine as the window's resolution (:func:`priorkit.geometry.tiles.choose_zoom`).
3. Tiles: exactly those in the x/y range the corners span, plus one pixel of margin, read from the cache
   (HTTP sources) or the local MBTiles / folder, never from the network. A tile not cached makes the prior
   absent ("tile not cached"); a tile the server answered 404 for, or that a local source lacks, makes it
   absent ("no imagery coverage").
4. The tiles are stitched into a mosaic (only the region the window touches), and ONE ``cv2.warpAffine``
   fitted to the corners' positions in the mosaic (with OpenCV's half-pixel shift) produces the
   H x W canvas. Decoded tiles are kept in an LRU cache across frames.
5. The canvas is encoded as JPEG (``jpeg_quality``) or PNG.

Pure given its tile reader: no I/O besides reading cached tiles.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from priorkit.config import EgoWindow, SatelliteConfig
from priorkit.geometry.projection import LogCRS
from priorkit.geometry.tiles import (
    MAX_LAT_DEG,
    canvas_corners_uv,
    choose_zoom,
    lonlat_to_global_px,
    tile_range,
    tiles_in_range,
)
from priorkit.priors.base import Absent, EncodedImage, Pose
from priorkit.sources.tiles import (
    MISSING,
    NOT_FOUND,
    MBTilesSource,
    NotAnImageError,
    decode_tile,
    open_tile_reader,
    parse_tile_source,
)

__all__ = ["SatellitePrior", "frame_corners_lonlat", "frame_zoom", "ZOOM_RULE"]

#: How the zoom is chosen, as recorded in shard metadata.
ZOOM_RULE = (
    "coarsest zoom whose ground resolution 156543.034*cos(lat)/2^z m/px (256 px tiles; half for 512 px @2x) "
    "at the frame's latitude is <= the window's resolution_m"
)

#: Absent reasons this prior records.
REASON_NOT_CACHED = MISSING
REASON_NO_COVERAGE = NOT_FOUND
REASON_OUTSIDE = "outside Web Mercator's latitude range"
REASON_UNDECODABLE = "tile is not a decodable image"


def frame_corners_lonlat(
    window: EgoWindow, crs: LogCRS, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 (lon, lat) of every frame's window corners, each [F, 4] (order of ``corners_ego()``).

    ``x_m``, ``y_m``, ``yaw_rad``: [F] ego poses in the log CRS. Corner k of frame f is
    ``(x, y) + R(yaw) · corners_ego()[k]`` in the log CRS, then ``crs.to_lonlat``.
    """
    x = np.atleast_1d(np.asarray(x_m, dtype=np.float64))
    y = np.atleast_1d(np.asarray(y_m, dtype=np.float64))
    yaw = np.atleast_1d(np.asarray(yaw_rad, dtype=np.float64))
    p = window.corners_ego()
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    cx = x[:, None] + c * p[None, :, 0] - s * p[None, :, 1]
    cy = y[:, None] + s * p[None, :, 0] + c * p[None, :, 1]
    lon, lat = crs.to_lonlat(cx, cy)
    return np.asarray(lon).reshape(cx.shape), np.asarray(lat).reshape(cx.shape)


def frame_zoom(window: EgoWindow, tile_size_px: int, corner_lat_deg: np.ndarray) -> int:
    """The zoom for one frame: :func:`choose_zoom` at the mean latitude of its four corners."""
    return choose_zoom(float(np.mean(corner_lat_deg)), window.resolution_m, tile_size_px)


class SatellitePrior:
    """Cuts each frame's ego window out of cached raster tiles (see the module docstring).

    Build it with :meth:`for_log`; it is picklable (a worker reopens its tile reader; the LRU starts
    empty). ``interpolation``: an OpenCV flag (``cv2.INTER_LINEAR`` by default; tests use
    ``cv2.INTER_NEAREST``). ``lru_tiles``: decoded tiles kept across frames.
    """

    def __init__(
        self,
        cfg: SatelliteConfig,
        window: EgoWindow,
        crs: LogCRS,
        cache_dir: Path,
        *,
        base_dir: Path | None = None,
        interpolation: int = cv2.INTER_LINEAR,
        lru_tiles: int = 64,
    ):
        self.cfg = cfg
        self.window = window
        self.crs = crs
        self.cache_dir = Path(cache_dir)
        self.spec = parse_tile_source(cfg.tiles, cfg.tile_size_px, base_dir)
        self.interpolation = int(interpolation)
        self.lru_tiles = max(4, int(lru_tiles))
        self._reader = open_tile_reader(self.spec, self.cache_dir)
        self._lru: OrderedDict[tuple[int, int, int], np.ndarray | str] = OrderedDict()
        self._zooms: set[int] = set()
        self._setup()

    def _setup(self) -> None:
        w = self.window
        self._size = (w.width_px, w.height_px)
        uv = canvas_corners_uv(w.height_px, w.width_px)
        a = np.concatenate([uv, np.ones((4, 1))], axis=1)
        self._pinv = np.linalg.pinv(a)  # [3, 4]: affine = (pinv @ dst).T, least squares over the corners
        self._corners = w.corners_ego()
        if self.cfg.encoding == "jpeg":
            self._ext, self._params = ".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(self.cfg.jpeg_quality)]
        else:
            self._ext, self._params = ".png", [cv2.IMWRITE_PNG_COMPRESSION, 3]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_lru"] = OrderedDict()
        return state

    @classmethod
    def for_log(cls, cfg: SatelliteConfig, window: EgoWindow, crs: LogCRS, cache_dir: Path) -> "SatellitePrior":
        """The satellite prior of one log.

        ``cfg.tiles`` names the source; HTTP sources are read from ``cache_dir`` (filled by
        ``priorkit fetch``), MBTiles / folder sources from their file. Never opens a network connection.

        Raises:
            ConfigError: ``cfg.tiles`` is not a valid source, or a local source's file does not exist.
        """
        return cls(cfg, window, crs, cache_dir)

    # ------------------------------------------------------------------------------------ per frame

    def _tile(self, key: tuple[int, int, int]) -> np.ndarray | str:
        lru = self._lru
        hit = lru.get(key)
        if hit is not None:
            lru.move_to_end(key)
            return hit
        got = self._reader.lookup(*key)
        if isinstance(got, (bytes, bytearray)):
            try:
                value: np.ndarray | str = decode_tile(bytes(got), self.spec.tile_size_px, f"tile {key}")
            except NotAnImageError:
                value = REASON_UNDECODABLE
        else:
            value = got
        lru[key] = value
        if len(lru) > self.lru_tiles:
            lru.popitem(last=False)
        return value

    def render(self, pose: Pose) -> np.ndarray | Absent:
        """The frame's canvas as an RGB uint8 array [H, W, 3], or :class:`Absent`."""
        out = self._render_bgr(pose)
        return out if isinstance(out, Absent) else np.ascontiguousarray(out[..., ::-1])

    def _render_bgr(self, pose: Pose) -> np.ndarray | Absent:
        c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
        p = self._corners
        cx = pose.x_m + c * p[:, 0] - s * p[:, 1]
        cy = pose.y_m + s * p[:, 0] + c * p[:, 1]
        lon, lat = self.crs.to_lonlat(cx, cy)
        lat_mean = float(np.mean(lat))
        if not abs(lat_mean) < MAX_LAT_DEG - 0.01:
            return Absent(REASON_OUTSIDE)
        ts = self.spec.tile_size_px
        z = choose_zoom(lat_mean, self.window.resolution_m, ts)
        self._zooms.add(z)
        gx, gy = lonlat_to_global_px(lon, lat, z, ts)
        x0, y0, x1, y1 = tile_range(gx, gy, z, ts, margin_px=1.0)
        keys = tiles_in_range(z, x0, y0, x1, y1)
        arrays = []
        for key in keys:
            t = self._tile(key)
            if isinstance(t, str):
                return Absent(t)
            arrays.append(t)
        if len(arrays) == 1:
            src, ox, oy = arrays[0], x0 * ts, y0 * ts
        else:
            # Only the region the window touches (plus a pixel for interpolation), copied from each tile.
            rx0 = max(x0 * ts, math.floor(float(gx.min())) - 1)
            rx1 = min((x1 + 1) * ts, math.floor(float(gx.max())) + 2)
            ry0 = max(y0 * ts, math.floor(float(gy.min())) - 1)
            ry1 = min((y1 + 1) * ts, math.floor(float(gy.max())) + 2)
            src = np.empty((ry1 - ry0, rx1 - rx0, 3), dtype=np.uint8)
            i = 0
            for ty in range(y0, y1 + 1):
                for tx in range(x0, x1 + 1):
                    t = arrays[i]
                    i += 1
                    ax0, ax1 = max(rx0, tx * ts), min(rx1, (tx + 1) * ts)
                    ay0, ay1 = max(ry0, ty * ts), min(ry1, (ty + 1) * ts)
                    if ax0 >= ax1 or ay0 >= ay1:
                        continue
                    src[ay0 - ry0 : ay1 - ry0, ax0 - rx0 : ax1 - rx0] = t[
                        ay0 - ty * ts : ay1 - ty * ts, ax0 - tx * ts : ax1 - tx * ts
                    ]
            ox, oy = rx0, ry0
        dst = np.stack([gx - (ox + 0.5), gy - (oy + 0.5)], axis=1)  # OpenCV coordinates in the mosaic
        m = (self._pinv @ dst).T
        return cv2.warpAffine(
            src, m, self._size, flags=self.interpolation | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        )

    def extract(self, pose: Pose) -> EncodedImage | Absent:
        """The frame's satellite prior: an encoded H x W x 3 RGB image, or :class:`Absent` with the reason.

        Reasons: "tile not cached" (run ``priorkit fetch``), "no imagery coverage" (the server answered
        404, or a local source lacks the tile), "tile is not a decodable image", "outside Web Mercator's
        latitude range".

        Raises:
            CacheError: a cached tile fails its sha256 check.
        """
        img = self._render_bgr(pose)
        if isinstance(img, Absent):
            return img
        ok, buf = cv2.imencode(self._ext, img, self._params)
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
            raise RuntimeError("OpenCV failed to encode the satellite canvas")
        return EncodedImage(data=buf.tobytes(), encoding=self.cfg.encoding)

    def describe(self) -> dict[str, Any]:
        """JSON-able description for shard metadata: provider, tileset, tile size, zooms, attribution.

        Never holds a token. ``zooms`` lists the zooms this instance has used so far (sorted).
        """
        d: dict[str, Any] = dict(self.spec.describe())
        if self.spec.kind == "mbtiles":
            source = getattr(self._reader, "source", None)
            if isinstance(source, MBTilesSource):
                meta = source.metadata()
                if meta.get("attribution"):
                    d["attribution"] = meta["attribution"]
            d["source"] = "mbtiles"
        elif self.spec.kind == "dir":
            d["source"] = "dir"
        d.update(
            {
                "zooms": sorted(self._zooms),
                "zoom_rule": ZOOM_RULE,
                "resolution_m": self.window.resolution_m,
                "encoding": self.cfg.encoding,
                "jpeg_quality": self.cfg.jpeg_quality if self.cfg.encoding == "jpeg" else None,
                "warp": "one cv2.warpAffine fitted to the window corners (mosaic pixel centres at +0.5)",
            }
        )
        return d
