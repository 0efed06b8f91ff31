"""The coordinate conventions of DESIGN.md, each against an independent computation."""

from __future__ import annotations

import math

import numpy as np
import pyproj
import pytest

from priorkit.config import EgoWindow
from priorkit.geometry.projection import AV2_CITY_ORIGINS, av2_city_crs, transverse_mercator_crs
from priorkit.geometry.se2 import SE2, world_to_ego, yaw_from_quaternion_wxyz
from priorkit.priors.base import Pose
from priorkit.priors.sd_raster import draw_sd_raster
from priorkit.priors.sd_vector import frame_segments, sd_vector_prior, window_corners_world
from priorkit.schemas import SD_PALETTE_RGB, SDClass
from priorkit.sources.osm import OsmRoads, project_roads

WINDOW = EgoWindow()
#: The same window with polylines never cut (the axes are what these tests pin, not the splitting).
WHOLE = EgoWindow(max_polyline_length_m=math.inf)


def _roads_through(crs, lines_xy: list[np.ndarray], classes: list[int]) -> OsmRoads:
    """An OsmRoads holding the given log-CRS lines (converted to lon/lat like a real extract)."""
    lonlat = []
    for line in lines_xy:
        lon, lat = crs.to_lonlat(line[:, 0], line[:, 1])
        lonlat.append(np.column_stack([lon, lat]))
    coords = np.concatenate(lonlat)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in lonlat])])
    return OsmRoads(
        path=__import__("pathlib").Path("synthetic.osm"),
        lonlat=coords,
        offsets=offsets.astype(np.int64),
        sd_class=np.asarray(classes, np.int8),
        way_id=np.arange(len(lines_xy), dtype=np.int64),
        bounds_lonlat=(-180.0, -90.0, 180.0, 90.0),
        bounds_source="header",
        skipped_short=0,
        dropped=0,
        split_missing=0,
    )


def _sd_for(roads: OsmRoads, crs, pose: Pose):
    net = project_roads(roads, crs)
    offsets, chunks = net.query_windows(window_corners_world(WINDOW, np.array([pose.x_m]), np.array([pose.y_m]), np.array([pose.yaw_rad])))
    segs = frame_segments(net, chunks[offsets[0] : offsets[1]], pose)
    return sd_vector_prior(segs, WHOLE, net.sd_class), draw_sd_raster(segs, WINDOW, 1.5)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.4, math.pi / 2])
def test_road_ahead_is_along_plus_x_and_road_on_left_has_positive_y(yaw):
    crs = av2_city_crs("PIT")
    ego = np.array([1200.0, -340.0])
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-math.sin(yaw), math.cos(yaw)])
    ahead = np.stack([ego - 80 * fwd, ego + 80 * fwd])
    on_left = ahead + 6.0 * left
    roads = _roads_through(crs, [ahead, on_left], [int(SDClass.PRIMARY), int(SDClass.SERVICE)])
    pose = Pose(0, 0, float(ego[0]), float(ego[1]), yaw, 0.0, 0.0)
    prior, raster = _sd_for(roads, crs, pose)
    assert prior.count == 2
    by_class = {int(c): p for c, p in zip(prior.classes, prior.points)}
    ahead_pts = by_class[int(SDClass.PRIMARY)]
    np.testing.assert_allclose(ahead_pts[:, 1], 0.0, atol=1e-3)  # centimetre: float32 of ~1e3 m values
    np.testing.assert_allclose(sorted([ahead_pts[0, 0], ahead_pts[-1, 0]]), [-30.0, 30.0], atol=1e-3)
    np.testing.assert_allclose(by_class[int(SDClass.SERVICE)][:, 1], 6.0, atol=1e-3)
    # In the raster forward is up (rows) and left is left (columns): the left road lies left of centre.
    service_cols = np.flatnonzero((raster == SD_PALETTE_RGB[SDClass.SERVICE]).all(axis=-1).any(axis=0))
    primary_cols = np.flatnonzero((raster == SD_PALETTE_RGB[SDClass.PRIMARY]).all(axis=-1).any(axis=0))
    assert service_cols.mean() == pytest.approx(50 - 6.0 / 0.3, abs=0.6)
    assert primary_cols.mean() == pytest.approx(49.5, abs=0.6)


def test_pixel_centre_convention_hand_worked():
    # pixel (r, c) has its centre at x = 30 - (r + .5)·0.3, y = 15 - (c + .5)·0.3
    uv = WINDOW.ego_to_pixel(np.array([[29.85, 14.85], [-29.85, -14.85], [0.0, 0.0]]))
    np.testing.assert_allclose(uv, [[0, 0], [99, 199], [49.5, 99.5]], atol=1e-9)
    centres = WINDOW.pixel_centres_ego()
    assert centres.shape == (200, 100, 2)
    np.testing.assert_allclose(centres[0, 0], [29.85, 14.85])
    np.testing.assert_allclose(centres[199, 99], [-29.85, -14.85])
    np.testing.assert_allclose(WINDOW.ego_to_pixel(centres)[12, 34], [34, 12], atol=1e-9)


@pytest.mark.parametrize("city", sorted(AV2_CITY_ORIGINS))
def test_av2_city_crs_matches_pyproj_utm_to_a_millimetre(city):
    lat0, lon0, zone = AV2_CITY_ORIGINS[city]
    # Independent: a PROJ string (not the EPSG code the implementation uses).
    utm = pyproj.Proj(f"+proj=utm +zone={zone} +datum=WGS84 +units=m")
    e0, n0 = utm(lon0, lat0)
    crs = av2_city_crs(city)
    rng = np.random.default_rng(zone)
    city_xy = rng.uniform(-3000, 3000, (50, 2))
    lon_ref, lat_ref = utm(city_xy[:, 0] + e0, city_xy[:, 1] + n0, inverse=True)
    lon, lat = crs.to_lonlat(city_xy[:, 0], city_xy[:, 1])
    # Compare as ground distance via the UTM of the reference points: < 1 mm.
    x, y = crs.to_metric(lon_ref, lat_ref)
    assert np.abs(x - city_xy[:, 0]).max() < 1e-3
    assert np.abs(y - city_xy[:, 1]).max() < 1e-3
    geod = pyproj.Geod(ellps="WGS84")
    _, _, dist = geod.inv(lon, lat, lon_ref, lat_ref)
    assert np.max(dist) < 1e-3
    # The city origin is (0, 0).
    ox, oy = crs.to_metric(lon0, lat0)
    assert abs(float(ox)) < 1e-3 and abs(float(oy)) < 1e-3


def _quat_to_matrix(qw, qx, qy, qz):
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_yaw_of_known_quaternions():
    # 90° about +z, scalar first: (cos 45°, 0, 0, sin 45°) → yaw +pi/2 (counter-clockwise).
    s = math.sqrt(0.5)
    assert yaw_from_quaternion_wxyz(s, 0, 0, s) == pytest.approx(math.pi / 2)
    assert yaw_from_quaternion_wxyz(1, 0, 0, 0) == pytest.approx(0.0)
    assert abs(yaw_from_quaternion_wxyz(0, 0, 0, 1)) == pytest.approx(math.pi)
    # Scalar-last read as scalar-first would be wrong: (0, 0, s, s) is a different rotation.
    assert yaw_from_quaternion_wxyz(0, 0, s, s) != pytest.approx(math.pi / 2)
    # With roll and pitch: yaw is the heading of the rotated +x axis projected on the ground plane.
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(20, 4)):
        r = _quat_to_matrix(*q)
        assert yaw_from_quaternion_wxyz(*q) == pytest.approx(math.atan2(r[1, 0], r[0, 0]), abs=1e-12)


def test_real_av2_poses_point_along_the_driven_path():
    from pathlib import Path

    from priorkit.sources.av2 import read_av2_log

    frames = read_av2_log(Path(__file__).parents[2] / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76")
    d = np.diff(np.column_stack([frames.x_m, frames.y_m]), axis=0)
    moving = np.linalg.norm(d, axis=1) > 0.2
    heading_of_motion = np.arctan2(d[moving, 1], d[moving, 0])
    diff = np.angle(np.exp(1j * (heading_of_motion - frames.yaw_rad[:-1][moving])))
    assert np.abs(diff).max() < 0.1  # the car drives forward, along +x of its ego frame


@pytest.mark.parametrize("lat0,lon0", [(40.44, -80.0), (60.17, 24.94), (-33.9, 151.2), (0.0, 103.8)])
@pytest.mark.parametrize("heading", [0.0, 37.0, 90.0, 200.0, 315.0])
def test_gps_heading_to_yaw_includes_meridian_convergence(lat0, lon0, heading):
    crs = transverse_mercator_crs(lat0, lon0)
    geod = pyproj.Geod(ellps="WGS84")
    # A fix 25 km east and 10 km north of the CRS centre, where the convergence is not zero.
    lon, lat, _ = geod.fwd(lon0, lat0, 68.2, 26926.0)
    yaw = float(crs.heading_to_yaw(heading, lon, lat))
    # Independent: walk 1 m along the heading on the ellipsoid, project both points, measure the angle.
    lon2, lat2, _ = geod.fwd(lon, lat, heading, 1.0)
    x1, y1 = crs.to_metric(lon, lat)
    x2, y2 = crs.to_metric(lon2, lat2)
    expected = math.atan2(float(y2 - y1), float(x2 - x1))
    assert math.remainder(yaw - expected, 2 * math.pi) == pytest.approx(0.0, abs=2e-5)
    gamma = float(crs.meridian_convergence_rad(lon, lat))
    if lat0 != 0.0:
        assert abs(math.degrees(gamma)) > 0.1  # the case is one where the convergence matters
        naive = math.pi / 2 - math.radians(heading)  # ignoring it would be off by gamma
        assert abs(math.remainder(naive - expected, 2 * math.pi)) == pytest.approx(abs(gamma), abs=2e-5)
    # Sign, against pyproj's get_factors: true north sits at grid azimuth -gamma.
    lonn, latn, _ = geod.fwd(lon, lat, 0.0, 1.0)
    xn, yn = crs.to_metric(lonn, latn)
    grid_azimuth_of_north = math.atan2(float(xn - x1), float(yn - y1))
    assert grid_azimuth_of_north == pytest.approx(-gamma, abs=2e-5)


def test_se2_round_trip_and_world_to_ego():
    city_SE2_ego = SE2(10.0, -4.0, 0.9)
    p_ego = np.array([[3.0, 1.0], [-2.0, 5.0]])
    p_city = city_SE2_ego.transform_points(p_ego)
    np.testing.assert_allclose(city_SE2_ego.inverse().transform_points(p_city), p_ego)
    np.testing.assert_allclose(world_to_ego(p_city, 10.0, -4.0, 0.9), p_ego)
    ident = city_SE2_ego.compose(city_SE2_ego.inverse())
    assert abs(ident.x_m) < 1e-12 and abs(ident.y_m) < 1e-12 and abs(ident.theta_rad) < 1e-12
