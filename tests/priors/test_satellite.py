"""The satellite prior: pixel-exact warp through the real fetch path, absence reasons, tiles read, encoding."""

from __future__ import annotations

import math
import pickle
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.append(str(Path(__file__).resolve().parents[1]))  # tests/servers.py
from servers import TileServer, decode_coord_image  # noqa: E402

from priorkit.config import EgoWindow, SatelliteConfig  # noqa: E402
from priorkit.errors import CacheError  # noqa: E402
from priorkit.fetch import fetch_tiles, plan_tiles  # noqa: E402
from priorkit.geometry.projection import av2_city_crs, transverse_mercator_crs  # noqa: E402
from priorkit.geometry.tiles import choose_zoom, lonlat_to_global_px  # noqa: E402
from priorkit.priors.base import Absent, EncodedImage, Pose  # noqa: E402
from priorkit.priors.satellite import SatelliteRenderer  # noqa: E402
from priorkit.sources.tiles import TileCache, parse_tile_source  # noqa: E402

WINDOW = EgoWindow()

PLACES = {
    "pittsburgh": (av2_city_crs("PIT"), 40.44),
    "helsinki": (transverse_mercator_crs(60.17, 24.94), 60.17),
    "equator": (transverse_mercator_crs(0.0, 32.58), 0.0),
}


@pytest.fixture(scope="module")
def server():
    with TileServer() as s:
        yield s


def _cfg(server: TileServer, tile: int, encoding: str = "png") -> SatelliteConfig:
    return SatelliteConfig(
        tiles=server.template(), encoding=encoding, tile_size_px=tile, requests_per_second=1000.0, max_concurrency=4
    )


def _pose(crs, lat_target: float, yaw: float, k: int = 0) -> Pose:
    # a pose a little way from the CRS origin, on the target latitude's side
    x, y = 137.3 + 11.1 * k, -52.9 + 7.7 * k
    if crs.name.startswith("av2"):
        # the PIT city frame origin is at 40.4418; move to ~40.44
        x, y = x - 400.0, y - 200.0
    lon, lat = crs.to_lonlat(np.array([x]), np.array([y]))
    return Pose(frame_index=k, timestamp_ns=k, x_m=x, y_m=y, yaw_rad=yaw, lon_deg=float(lon[0]), lat_deg=float(lat[0]))


def _fill_cache(cfg, crs, poses, cache_dir):
    plan = plan_tiles(
        cfg, WINDOW, crs,
        np.array([p.x_m for p in poses]), np.array([p.y_m for p in poses]), np.array([p.yaw_rad for p in poses]),
        cache_dir,
    )
    report = fetch_tiles(cfg, plan, cache_dir, token=None, backoff_base_s=0.01)
    assert report.ok and report.done == plan.missing
    return plan


def _expected_global(crs, pose: Pose, zoom: int, tile: int) -> tuple[np.ndarray, np.ndarray]:
    """Each canvas pixel centre's ground point (design's pixel convention + the log CRS) in global px."""
    p = WINDOW.pixel_centres_ego()
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    lx = pose.x_m + c * p[..., 0] - s * p[..., 1]
    ly = pose.y_m + s * p[..., 0] + c * p[..., 1]
    lon, lat = crs.to_lonlat(lx.ravel(), ly.ravel())
    gx, gy = lonlat_to_global_px(lon, lat, zoom, tile)
    return gx.reshape(p.shape[:2]), gy.reshape(p.shape[:2])


YAWS = [0.0, 0.37, math.pi / 2, 2.2, -math.pi, -1.0]


@pytest.mark.parametrize("tile", [256, 512])
@pytest.mark.parametrize("place", list(PLACES))
def test_every_canvas_pixel_lands_on_its_global_pixel(server, tmp_path, place, tile):
    crs, lat0 = PLACES[place]
    cfg = _cfg(server, tile)
    poses = [_pose(crs, lat0, yaw, k) for k, yaw in enumerate(YAWS)]
    assert abs(poses[0].lat_deg - lat0) < 0.01
    _fill_cache(cfg, crs, poses, tmp_path)
    prior = SatelliteRenderer(cfg, WINDOW, crs, tmp_path, interpolation=cv2.INTER_NEAREST)
    for pose in poses:
        out = prior.extract(pose)
        assert isinstance(out, EncodedImage) and out.encoding == "png"
        bgr = cv2.imdecode(np.frombuffer(out.data, np.uint8), cv2.IMREAD_COLOR)
        assert bgr.shape == (WINDOW.height_px, WINDOW.width_px, 3)
        ix, iy = decode_coord_image(bgr[..., ::-1])
        zoom = choose_zoom(pose.lat_deg, WINDOW.resolution_m, tile)
        gx, gy = _expected_global(crs, pose, zoom, tile)
        # offset of the ground point from the centre of the pixel that was sampled, wrapped mod 4096
        dx = (gx - (ix + 0.5) + 2048.0) % 4096.0 - 2048.0
        dy = (gy - (iy + 0.5) + 2048.0) % 4096.0 - 2048.0
        worst = max(np.abs(dx).max(), np.abs(dy).max())
        assert worst <= 0.5 + 0.01, f"{place} {tile}px yaw {pose.yaw_rad}: off by {worst:.3f} px"
        # nearest neighbour picks the pixel containing the point: an off-by-half convention fails this
        assert np.mean((np.abs(dx) <= 0.5) & (np.abs(dy) <= 0.5)) > 0.995
    assert prior.describe()["zooms"] == [choose_zoom(lat0, 0.3, tile)] or place == "helsinki"


def test_forward_is_up_and_left_is_left(server, tmp_path):
    """Yaw 0 in a transverse Mercator at the equator: ego x = east, so canvas row 0 (front) is the east."""
    crs = transverse_mercator_crs(0.0, 32.58)
    cfg = _cfg(server, 256)
    pose = Pose(0, 0, 0.0, 0.0, 0.0, 32.58, 0.0)
    _fill_cache(cfg, crs, [pose], tmp_path)
    img = SatelliteRenderer(cfg, WINDOW, crs, tmp_path, interpolation=cv2.INTER_NEAREST).render(pose)
    ix, iy = decode_coord_image(img)
    # top row (front) further east (larger gx) than bottom row; left column further north (smaller gy)
    east = (int(ix[0, 50]) - int(ix[-1, 50])) % 4096
    south = (int(iy[100, -1]) - int(iy[100, 0])) % 4096
    assert 190 < east < 210  # 60 m at 0.2986 m/px = 201 px, front above rear
    assert 95 < south < 105  # 30 m: the canvas's right column is south of its left column


def test_reads_exactly_the_corner_range_plus_margin(server, tmp_path):
    crs, lat0 = PLACES["pittsburgh"]
    cfg = _cfg(server, 256)
    pose = _pose(crs, lat0, 0.9)
    plan = _fill_cache(cfg, crs, [pose], tmp_path)
    prior = SatelliteRenderer(cfg, WINDOW, crs, tmp_path)
    assert isinstance(prior.extract(pose), EncodedImage)
    # independent: the corners' global pixels, +-1 px, floor-divided by the tile size
    z = choose_zoom(pose.lat_deg, 0.3, 256)
    p = WINDOW.corners_ego()
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    lon, lat = crs.to_lonlat(pose.x_m + c * p[:, 0] - s * p[:, 1], pose.y_m + s * p[:, 0] + c * p[:, 1])
    gx, gy = lonlat_to_global_px(lon, lat, z, 256)
    xs = range(int((gx.min() - 1) // 256), int((gx.max() + 1) // 256) + 1)
    ys = range(int((gy.min() - 1) // 256), int((gy.max() + 1) // 256) + 1)
    expected = sorted((z, x, y) for x in xs for y in ys)
    assert list(plan.tiles) == expected == sorted(plan.tiles_for_frame(0))
    # every one of them is needed: remove any and the prior is absent (fresh prior: empty LRU)
    cache = TileCache(tmp_path, parse_tile_source(cfg.tiles, 256))
    for t in expected:
        path = cache.path(*t)
        data = path.read_bytes()
        path.unlink()
        got = SatelliteRenderer(cfg, WINDOW, crs, tmp_path).extract(pose)
        assert got == Absent("tile not cached")
        path.write_bytes(data)


def test_absent_reasons_and_no_network(tmp_path):
    crs, lat0 = PLACES["helsinki"]
    with TileServer() as server:
        cfg = _cfg(server, 512)
        pose = _pose(crs, lat0, 0.2)
        prior = SatelliteRenderer(cfg, WINDOW, crs, tmp_path)
        assert prior.extract(pose) == Absent("tile not cached")
        assert server.log == []  # extract never calls the network
        plan = plan_tiles(cfg, WINDOW, crs, np.array([pose.x_m]), np.array([pose.y_m]), np.array([0.2]), tmp_path)
        server.no_coverage.add(plan.tiles[0])
        report = fetch_tiles(cfg, plan, tmp_path, None, backoff_base_s=0.01)
        assert report.not_found == 1 and report.done == len(plan.tiles) - 1
        assert SatelliteRenderer(cfg, WINDOW, crs, tmp_path).extract(pose) == Absent("no imagery coverage")


def test_corrupt_cache_entry_is_an_error_naming_the_file(server, tmp_path):
    crs, lat0 = PLACES["equator"]
    cfg = _cfg(server, 256)
    pose = _pose(crs, lat0, 0.0)
    plan = _fill_cache(cfg, crs, [pose], tmp_path)
    path = TileCache(tmp_path, parse_tile_source(cfg.tiles, 256)).path(*plan.tiles[0])
    path.write_bytes(path.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(CacheError, match=str(path.name)):
        SatelliteRenderer(cfg, WINDOW, crs, tmp_path).extract(pose)


def test_jpeg_output_quality_and_determinism(server, tmp_path):
    crs, lat0 = PLACES["pittsburgh"]
    pose = _pose(crs, lat0, 1.3)
    _fill_cache(_cfg(server, 512), crs, [pose], tmp_path)
    hi = SatelliteRenderer(_cfg(server, 512, "jpeg"), WINDOW, crs, tmp_path).extract(pose)
    lo_cfg = SatelliteConfig(tiles=server.template(), encoding="jpeg", jpeg_quality=20, tile_size_px=512)
    lo = SatelliteRenderer(lo_cfg, WINDOW, crs, tmp_path).extract(pose)
    assert hi.encoding == "jpeg" and hi.data[:3] == b"\xff\xd8\xff"
    assert len(lo.data) < len(hi.data)
    prior = SatelliteRenderer(_cfg(server, 512, "jpeg"), WINDOW, crs, tmp_path)
    assert prior.extract(pose).data == prior.extract(pose).data == hi.data
    # picklable for worker processes, same output after the round trip
    clone = pickle.loads(pickle.dumps(prior))
    assert clone.extract(pose).data == hi.data
    img = cv2.imdecode(np.frombuffer(hi.data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (200, 100, 3)


def test_describe_has_provider_tileset_zoom_attribution(server, tmp_path):
    crs, lat0 = PLACES["pittsburgh"]
    cfg = SatelliteConfig(tiles="mapbox-satellite", tile_size_px=512)
    prior = SatelliteRenderer.from_config(cfg, WINDOW, crs, tmp_path)
    prior.extract(_pose(crs, lat0, 0.0))
    d = prior.describe()
    assert d["provider"] == "mapbox" and d["tileset"] == "mapbox.satellite"
    assert d["tile_size_px"] == 512 and d["scale"] == "@2x" and d["zooms"] == [18]
    assert "Mapbox" in d["attribution"] and "OpenStreetMap" in d["attribution"]
    import json

    json.dumps(d)


@pytest.mark.parametrize("tile", [256, 512])
def test_plan_and_extract_agree_on_the_tiles_for_random_poses(tmp_path, tile):
    """A folder holding exactly the plan's tiles serves every frame: extract never needs one more."""
    from servers import coord_tile_png

    rng = np.random.default_rng(tile)
    crs = PLACES["helsinki"][0]
    n = 40
    x, y = rng.uniform(-3000, 3000, n), rng.uniform(-3000, 3000, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    cfg = SatelliteConfig(tiles=f"dir:{tmp_path / 'tiles'}", encoding="png", tile_size_px=tile)
    (tmp_path / "tiles").mkdir()
    plan = plan_tiles(cfg, WINDOW, crs, x, y, yaw, tmp_path)
    assert plan.cached == 0 and plan.not_found == len(plan.tiles) and plan.requests == ()
    for z, tx, ty in plan.tiles:
        p = tmp_path / "tiles" / str(z) / str(tx) / f"{ty}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(coord_tile_png(z, tx, ty, tile))
    prior = SatelliteRenderer(cfg, WINDOW, crs, tmp_path, lru_tiles=8)
    lon, lat = crs.to_lonlat(x, y)
    for i in range(n):
        pose = Pose(i, i, float(x[i]), float(y[i]), float(yaw[i]), float(lon[i]), float(lat[i]))
        assert isinstance(prior.extract(pose), EncodedImage), i
    assert plan_tiles(cfg, WINDOW, crs, x, y, yaw, tmp_path).cached == len(plan.tiles)
