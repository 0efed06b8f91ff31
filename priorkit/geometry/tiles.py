"""Web Mercator (EPSG:3857) tile math: pure NumPy, no I/O.

Web Mercator tiles are only an input: priors are cropped in the log's metric CRS, never in Web Mercator
metres. This module converts WGS84 degrees to *global pixel* coordinates at a zoom level, picks the zoom,
lists the tiles a window needs and fits the one affine warp that produces the canvas.

Conventions (pinned by tests):

- Global pixel coordinates at zoom ``z`` for ``tile_size_px`` T: ``gx = (lon + 180) / 360 · 2^z · T``,
  ``gy = (1 - asinh(tan(lat)) / pi) / 2 · 2^z · T``. Pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)``;
  its centre is at ``(i + 0.5, j + 0.5)``. Tile ``(x, y)`` holds global pixels ``[x·T, (x+1)·T)``.
- Ground resolution: ``156543.034 · cos(lat) / 2^z`` m/px for 256 px tiles, half that for 512 px
  (``@2x``) tiles.
- Zoom: the coarsest zoom whose ground resolution is still at least as fine as the window's resolution.
- OpenCV puts pixel centres at integers, so a mosaic whose pixel (0, 0) is global pixel (ox, oy) has
  OpenCV coordinate ``g - (ox, oy) - 0.5`` for global coordinate ``g``: the fitted affine subtracts that
  half pixel.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "EQUATOR_RES_256_M",
    "MAX_LAT_DEG",
    "MAX_ZOOM",
    "ground_resolution_m",
    "choose_zoom",
    "choose_zooms",
    "unwrap_lon",
    "lonlat_to_global_px",
    "global_px_to_lonlat",
    "tile_range",
    "tiles_in_range",
    "affine_fit",
    "canvas_corners_uv",
]

#: Ground resolution at the equator at zoom 0 for 256 px tiles: 2·pi·6378137 / 256 metres per pixel.
EQUATOR_RES_256_M = 2.0 * math.pi * 6378137.0 / 256.0  # 156543.03392804097

#: Web Mercator's latitude limit, degrees (the square world).
MAX_LAT_DEG = 85.05112877980659

#: The finest zoom any XYZ provider serves; ``choose_zoom`` never returns more.
MAX_ZOOM = 22


def ground_resolution_m(lat_deg: float | np.ndarray, zoom: int, tile_size_px: int = 256) -> float | np.ndarray:
    """Ground metres per global pixel at latitude ``lat_deg`` and ``zoom`` (256 or 512 px tiles)."""
    _check_tile_size(tile_size_px)
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    res = EQUATOR_RES_256_M * np.cos(lat) / (2.0**zoom) * (256.0 / tile_size_px)
    return float(res) if np.ndim(res) == 0 else res


def choose_zoom(lat_deg: float, resolution_m: float, tile_size_px: int = 256, max_zoom: int = MAX_ZOOM) -> int:
    """The coarsest zoom whose ground resolution at ``lat_deg`` is at least as fine as ``resolution_m``.

    Worked example (256 px tiles, 0.3 m): Pittsburgh (40.44°) z 18 = 0.454 m, z 19 = 0.227 m → 19;
    Helsinki (60.17°) z 18 = 0.297 m → 18; the equator z 18 = 0.597 m, z 19 = 0.299 m → 19. 512 px tiles
    are one zoom coarser. Clamped to ``max_zoom``.
    """
    _check_tile_size(tile_size_px)
    if not (math.isfinite(lat_deg) and abs(lat_deg) <= MAX_LAT_DEG):
        raise ValueError(f"latitude {lat_deg!r} is outside Web Mercator's ±{MAX_LAT_DEG:.4f}°")
    if not resolution_m > 0:
        raise ValueError(f"resolution_m must be positive, got {resolution_m!r}")
    zoom0 = EQUATOR_RES_256_M * math.cos(math.radians(lat_deg)) * (256.0 / tile_size_px)
    z = max(0, math.ceil(math.log2(zoom0 / resolution_m)))
    # log2 rounding can be off by one at an exact boundary: settle it on the resolution itself.
    while z > 0 and zoom0 / 2.0 ** (z - 1) <= resolution_m:
        z -= 1
    while zoom0 / 2.0**z > resolution_m:
        z += 1
    return min(z, max_zoom)


def unwrap_lon(lon_deg: np.ndarray) -> np.ndarray:
    """Longitudes [..., K] of one window's corners made continuous across the antimeridian.

    A corner more than 180° from the row's first corner is moved by 360°, so the corners' global pixel
    columns span the window, not the whole world (a tile column is then wrapped modulo 2^zoom). Rows
    that do not cross are returned unchanged, bit for bit.
    """
    lon = np.asarray(lon_deg, dtype=np.float64)
    d = lon - lon[..., :1]
    if not (np.abs(d) > 180.0).any():
        return lon
    return np.where(d > 180.0, lon - 360.0, np.where(d < -180.0, lon + 360.0, lon))


def choose_zooms(lat_deg: np.ndarray, resolution_m: float, tile_size_px: int = 256, max_zoom: int = MAX_ZOOM) -> np.ndarray:
    """:func:`choose_zoom` of every latitude [F] at once (the same rule and boundary checks), [F] int64."""
    _check_tile_size(tile_size_px)
    lat = np.asarray(lat_deg, dtype=np.float64).reshape(-1)
    if not (np.isfinite(lat).all() and (np.abs(lat) <= MAX_LAT_DEG).all()):
        raise ValueError(f"a latitude is outside Web Mercator's ±{MAX_LAT_DEG:.4f}°")
    if not resolution_m > 0:
        raise ValueError(f"resolution_m must be positive, got {resolution_m!r}")
    zoom0 = EQUATOR_RES_256_M * np.cos(np.radians(lat)) * (256.0 / tile_size_px)
    z = np.maximum(0, np.ceil(np.log2(zoom0 / resolution_m))).astype(np.int64)
    while (down := (z > 0) & (zoom0 / 2.0 ** (z - 1) <= resolution_m)).any():
        z -= down
    while (up := zoom0 / 2.0**z > resolution_m).any():
        z += up
    return np.minimum(z, max_zoom)


def lonlat_to_global_px(
    lon_deg: np.ndarray | float, lat_deg: np.ndarray | float, zoom: int, tile_size_px: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 degrees to continuous global pixel coordinates (gx east, gy south) at ``zoom``."""
    _check_tile_size(tile_size_px)
    world = tile_size_px * 2.0**zoom
    lon = np.asarray(lon_deg, dtype=np.float64)
    lat = np.radians(np.clip(np.asarray(lat_deg, dtype=np.float64), -MAX_LAT_DEG, MAX_LAT_DEG))
    gx = (lon + 180.0) / 360.0 * world
    gy = (1.0 - np.arcsinh(np.tan(lat)) / math.pi) / 2.0 * world
    return gx, gy


def global_px_to_lonlat(
    gx: np.ndarray | float, gy: np.ndarray | float, zoom: int, tile_size_px: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`lonlat_to_global_px`: global pixel coordinates to WGS84 (lon, lat) degrees."""
    _check_tile_size(tile_size_px)
    world = tile_size_px * 2.0**zoom
    lon = np.asarray(gx, dtype=np.float64) / world * 360.0 - 180.0
    lat = np.degrees(np.arctan(np.sinh(math.pi * (1.0 - 2.0 * np.asarray(gy, dtype=np.float64) / world))))
    return lon, lat


def tile_range(
    gx: np.ndarray, gy: np.ndarray, zoom: int, tile_size_px: int = 256, margin_px: float = 1.0
) -> tuple[int, int, int, int]:
    """Inclusive tile range ``(x0, y0, x1, y1)`` covering global pixel points plus ``margin_px``.

    ``gx``, ``gy``: the window's corners (any number of points). Rows are clamped to the world; columns
    are not (a range may cross the antimeridian: wrap x modulo ``2^zoom`` to address a tile).
    """
    _check_tile_size(tile_size_px)
    gx = np.asarray(gx, dtype=np.float64)
    gy = np.asarray(gy, dtype=np.float64)
    n = 2**zoom
    x0 = math.floor((float(gx.min()) - margin_px) / tile_size_px)
    x1 = math.floor((float(gx.max()) + margin_px) / tile_size_px)
    y0 = max(0, math.floor((float(gy.min()) - margin_px) / tile_size_px))
    y1 = min(n - 1, math.floor((float(gy.max()) + margin_px) / tile_size_px))
    return x0, y0, x1, y1


def tiles_in_range(zoom: int, x0: int, y0: int, x1: int, y1: int) -> list[tuple[int, int, int]]:
    """Tile addresses ``(z, x mod 2^z, y)`` of an inclusive range, row-major."""
    n = 2**zoom
    return [(zoom, x % n, y) for y in range(y0, y1 + 1) for x in range(x0, x1 + 1)]


def canvas_corners_uv(height_px: int, width_px: int) -> np.ndarray:
    """OpenCV coordinates (u = col, v = row) of the canvas's outer corners, [4, 2] float64.

    Same order as ``EgoWindow.corners_ego()``: front-left, front-right, rear-right, rear-left, i.e.
    (-0.5, -0.5), (W - 0.5, -0.5), (W - 0.5, H - 0.5), (-0.5, H - 0.5).
    """
    return np.array(
        [[-0.5, -0.5], [width_px - 0.5, -0.5], [width_px - 0.5, height_px - 0.5], [-0.5, height_px - 0.5]],
        dtype=np.float64,
    )


def affine_fit(src_uv: np.ndarray, dst_global_px: np.ndarray, origin_px: tuple[float, float]) -> np.ndarray:
    """The 2 x 3 affine taking canvas OpenCV coordinates to OpenCV coordinates in a mosaic.

    ``src_uv`` [K, 2] (K >= 3): canvas points in OpenCV coordinates (pixel centres at integers);
    ``dst_global_px`` [K, 2]: the same points in continuous global pixel coordinates; ``origin_px``: the
    global pixel of the mosaic's pixel (0, 0). Least squares over the K points; the result maps canvas
    (u, v) to mosaic ``g - origin - 0.5`` (OpenCV's integer pixel centres), ready for
    ``cv2.warpAffine(..., flags=WARP_INVERSE_MAP)``.
    """
    src = np.asarray(src_uv, dtype=np.float64)
    dst = np.asarray(dst_global_px, dtype=np.float64) - (np.asarray(origin_px, dtype=np.float64) + 0.5)
    a = np.concatenate([src, np.ones((src.shape[0], 1))], axis=1)
    m, *_ = np.linalg.lstsq(a, dst, rcond=None)
    return np.ascontiguousarray(m.T)


def _check_tile_size(tile_size_px: int) -> None:
    if tile_size_px not in (256, 512):
        raise ValueError(f"tile_size_px must be 256 or 512, got {tile_size_px!r}")
