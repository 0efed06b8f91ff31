"""The satellite prior: the ego window cut out of Web Mercator raster tiles with one affine warp.

Per frame (the design's Satellite convention):

1. The window's four corners go ego → log CRS (``p_log = ego + R(yaw) · p``) → WGS84 (``LogCRS``).
2. Zoom: the coarsest whose ground resolution at the frame's latitude (the corners' mean) is at least as
   fine as the window's resolution (:func:`priorkit.geometry.tiles.choose_zoom`).
3. Tiles: exactly those in the x/y range the corners span, plus one pixel of margin, read from the cache
   (HTTP sources) or the local MBTiles / folder, never from the network. A tile not cached makes the prior
   absent ("tile not cached"); a tile the server answered 404 for, or that a local source lacks, makes it
   absent ("no imagery coverage").
4. The tiles are stitched into a mosaic (kept for the next frames: a drive reuses it), and ONE ``cv2.warpAffine``
   fitted to the corners' positions in the mosaic (with OpenCV's half-pixel shift) produces the
   H x W canvas. Decoded tiles are kept in an LRU cache across frames.
5. The canvas is encoded as JPEG (``jpeg_quality``) or PNG.

Pure given its tile reader: no I/O besides reading cached tiles. :class:`SatellitePrior` is the prior of
one log (the :class:`~priorkit.priors.base.Prior` interface: step 1 for a whole shard's frames in one
projection call, steps 2-5 per frame); :class:`SatelliteRenderer` does steps 2-5 for one pose at a time.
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
from priorkit.geometry.tiles import MAX_LAT_DEG, canvas_corners_uv, choose_zoom, choose_zooms, tiles_in_range, unwrap_lon
from priorkit.priors.base import Absent, EncodedImage, LogContext, Pose, Prior
from priorkit.sources.tiles import (
    MISSING,
    NOT_FOUND,
    MBTilesSource,
    NotAnImageError,
    decode_tile,
    open_tile_reader,
    parse_tile_source,
)

__all__ = ["SatellitePrior", "SatelliteRenderer", "frame_corners_lonlat", "frame_zoom", "log_zooms", "ZOOM_RULE"]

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
    ``(x, y) + R(yaw) · corners_ego()[k]`` in the log CRS, then ``crs.to_lonlat``; a window across the
    antimeridian keeps continuous longitudes (:func:`~priorkit.geometry.tiles.unwrap_lon`).
    """
    x = np.atleast_1d(np.asarray(x_m, dtype=np.float64))
    y = np.atleast_1d(np.asarray(y_m, dtype=np.float64))
    yaw = np.atleast_1d(np.asarray(yaw_rad, dtype=np.float64))
    p = window.corners_ego()
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    cx = x[:, None] + c * p[None, :, 0] - s * p[None, :, 1]
    cy = y[:, None] + s * p[None, :, 0] + c * p[None, :, 1]
    lon, lat = crs.to_lonlat(cx, cy)
    return unwrap_lon(np.asarray(lon).reshape(cx.shape)), np.asarray(lat).reshape(cx.shape)


def frame_zoom(window: EgoWindow, tile_size_px: int, corner_lat_deg: np.ndarray) -> int:
    """The zoom for one frame: :func:`choose_zoom` at the mean latitude of its four corners."""
    return choose_zoom(float(np.mean(corner_lat_deg)), window.resolution_m, tile_size_px)


def log_zooms(window: EgoWindow, tile_size_px: int, lon_deg: np.ndarray, lat_deg: np.ndarray) -> list[int]:
    """The zooms the satellite prior uses over a log's frames (the design's rule at each frame's latitude).

    ``lon_deg``, ``lat_deg``: [F, 4] window corners (:func:`frame_corners_lonlat`).
    """
    lat_mean = np.asarray(lat_deg, dtype=np.float64).reshape(-1, 4).mean(axis=1)
    inside = lat_mean[np.abs(lat_mean) < MAX_LAT_DEG - 0.01]
    return sorted(set(choose_zooms(inside, window.resolution_m, tile_size_px).tolist())) if inside.size else []


class SatelliteRenderer:
    """Cuts each frame's ego window out of cached raster tiles (see the module docstring).

    Build it with :meth:`from_config`; it is picklable (a worker reopens its tile reader; the LRUs start
    empty). Not thread-safe: use one instance per worker thread or process. ``interpolation``: an OpenCV flag (``cv2.INTER_LINEAR`` by default; tests use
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
        self._mosaics: OrderedDict[tuple[int, int, int, int, int], np.ndarray] = OrderedDict()
        self.lru_mosaics = 4
        self._zooms: set[int] = set()
        self._setup()

    def _setup(self) -> None:
        w = self.window
        self._size = (w.width_px, w.height_px)
        uv = canvas_corners_uv(w.height_px, w.width_px)
        a = np.concatenate([uv, np.ones((4, 1))], axis=1)
        self._pinv = np.linalg.pinv(a)  # [3, 4]: affine = (pinv @ dst).T, least squares over the corners
        self._corners = w.corners_ego()
        self._px = np.ascontiguousarray(self._corners[:, 0])
        self._py = np.ascontiguousarray(self._corners[:, 1])
        if self.cfg.encoding == "jpeg":
            self._ext, self._params = ".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(self.cfg.jpeg_quality)]
        else:
            self._ext, self._params = ".png", [cv2.IMWRITE_PNG_COMPRESSION, 3]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_lru"] = OrderedDict()
        state["_mosaics"] = OrderedDict()
        return state

    @classmethod
    def from_config(cls, cfg: SatelliteConfig, window: EgoWindow, crs: LogCRS, cache_dir: Path) -> "SatelliteRenderer":
        """The satellite renderer of one log's CRS.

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
            except NotAnImageError as exc:  # incl. a header declaring another size: rejected before decoding
                value = exc.reason
        else:
            value = got
        lru[key] = value
        if len(lru) > self.lru_tiles:
            lru.popitem(last=False)
        return value

    def _mosaic(self, z: int, x0: int, y0: int, x1: int, y1: int) -> np.ndarray | str:
        """The tiles of an inclusive range stitched into one array (kept for the next frames), or a reason."""
        key = (z, x0, y0, x1, y1)
        lru = self._mosaics
        hit = lru.get(key)
        if hit is not None:
            lru.move_to_end(key)
            return hit
        ts = self.spec.tile_size_px
        arrays = []
        for k in tiles_in_range(z, x0, y0, x1, y1):
            t = self._tile(k)
            if isinstance(t, str):
                return t
            arrays.append(t)
        nx = x1 - x0 + 1
        src = np.empty(((y1 - y0 + 1) * ts, nx * ts, 3), dtype=np.uint8)
        for i, t in enumerate(arrays):
            r, c = divmod(i, nx)
            src[r * ts : (r + 1) * ts, c * ts : (c + 1) * ts] = t
        lru[key] = src
        if len(lru) > self.lru_mosaics:
            lru.popitem(last=False)
        return src

    def render(self, pose: Pose) -> np.ndarray | Absent:
        """The frame's canvas as an RGB uint8 array [H, W, 3], or :class:`Absent`."""
        out = self._render_bgr(pose)
        return out if isinstance(out, Absent) else np.ascontiguousarray(out[..., ::-1])

    def _render_bgr(self, pose: Pose) -> np.ndarray | Absent:
        c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
        px, py = self._px, self._py
        lon, lat = self.crs.to_lonlat(pose.x_m + c * px - s * py, pose.y_m + s * px + c * py)
        return self._render_corners_bgr(unwrap_lon(np.asarray(lon)), np.asarray(lat))

    def _render_corners_bgr(self, lon: np.ndarray, lat: np.ndarray) -> np.ndarray | Absent:
        """The canvas (BGR) of the window whose corners are at ``lon``, ``lat`` [4] (WGS84 degrees)."""
        # The per-frame hot path: the same math as geometry.tiles (lonlat_to_global_px, tile_range with
        # a 1 px margin, affine_fit), inlined on four points to keep Python overhead low.
        la = lat.tolist()
        lat_mean = (la[0] + la[1] + la[2] + la[3]) / 4.0
        if not abs(lat_mean) < MAX_LAT_DEG - 0.01:
            return Absent(REASON_OUTSIDE)
        ts = self.spec.tile_size_px
        z = choose_zoom(lat_mean, self.window.resolution_m, ts)
        self._zooms.add(z)
        world = ts * float(1 << z)
        gx = (lon + 180.0) * (world / 360.0)
        gy = (1.0 - np.arcsinh(np.tan(np.radians(lat))) / math.pi) * (world / 2.0)
        gxl, gyl = gx.tolist(), gy.tolist()
        x0 = math.floor((min(gxl) - 1.0) / ts)
        x1 = math.floor((max(gxl) + 1.0) / ts)
        y0 = max(0, math.floor((min(gyl) - 1.0) / ts))
        y1 = min((1 << z) - 1, math.floor((max(gyl) + 1.0) / ts))
        if x0 == x1 and y0 == y1:
            t = self._tile((z, x0 % (1 << z), y0))
            if isinstance(t, str):
                return Absent(t)
            src = t
        else:
            src = self._mosaic(z, x0, y0, x1, y1)
            if isinstance(src, str):
                return Absent(src)
        dst = np.empty((4, 2), dtype=np.float64)
        dst[:, 0] = gx - (x0 * ts + 0.5)  # OpenCV coordinates in the mosaic: pixel centres at integers
        dst[:, 1] = gy - (y0 * ts + 0.5)
        m = (self._pinv @ dst).T
        return cv2.warpAffine(
            src, m, self._size, flags=self.interpolation | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        )

    def encode(self, img_bgr: np.ndarray) -> EncodedImage:
        """Encode a BGR canvas as the configured JPEG / PNG."""
        ok, buf = cv2.imencode(self._ext, img_bgr, self._params)
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
            raise RuntimeError("OpenCV failed to encode the satellite canvas")
        return EncodedImage(data=buf.tobytes(), encoding=self.cfg.encoding)

    def extract_corners(self, lon: np.ndarray, lat: np.ndarray) -> EncodedImage | Absent:
        """The prior of the window whose corners are at ``lon``, ``lat`` [4] (WGS84 degrees)."""
        img = self._render_corners_bgr(lon, lat)
        return img if isinstance(img, Absent) else self.encode(img)

    def extract(self, pose: Pose) -> EncodedImage | Absent:
        """The frame's satellite prior: an encoded H x W x 3 RGB image, or :class:`Absent` with the reason.

        Reasons: "tile not cached" (run ``priorkit fetch``), "no imagery coverage" (the server answered
        404, or a local source lacks the tile), "tile is not a decodable image", "outside Web Mercator's
        latitude range".

        Raises:
            CacheError: a cached tile fails its sha256 check.
        """
        img = self._render_bgr(pose)
        return img if isinstance(img, Absent) else self.encode(img)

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


class SatellitePrior(Prior):
    """The satellite prior of one log: a :class:`SatelliteRenderer` over the log's frames.

    The shard metadata lists the zooms of the whole log (not those one worker's shards used), so it does
    not depend on the number of workers.
    """

    name = "satellite"

    def __init__(self, renderer: SatelliteRenderer, lon_deg: np.ndarray, lat_deg: np.ndarray, zooms: list[int]):
        self.renderer = renderer
        self.lon_deg = lon_deg
        self.lat_deg = lat_deg
        self.zooms = zooms

    @staticmethod
    def configured(config: Any) -> bool:
        return config.satellite is not None

    @classmethod
    def for_log(cls, context: LogContext) -> "SatellitePrior":
        """Open the tile source and place every frame's window corners (WGS84), once per log.

        Raises:
            ConfigError: ``[satellite] tiles`` is not a valid source, or a local source's file is missing.
        """
        config, frames = context.config, context.frames
        renderer = SatelliteRenderer.from_config(config.satellite, config.window, frames.crs, config.cache.dir)
        lon, lat = frame_corners_lonlat(config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad)
        return cls(renderer, lon, lat, log_zooms(config.window, config.satellite.tile_size_px, lon, lat))

    def describe(self) -> dict[str, Any]:
        return {**self.renderer.describe(), "zooms": self.zooms}

    def extract(self, positions: np.ndarray) -> list[EncodedImage | Absent]:
        """Each frame's encoded canvas or :class:`Absent` (see :meth:`SatelliteRenderer.extract`)."""
        r = self.renderer
        return [r.extract_corners(self.lon_deg[i], self.lat_deg[i]) for i in np.asarray(positions, dtype=np.int64).tolist()]
