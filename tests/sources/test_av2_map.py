"""The Argoverse 2 map archive reader on the real demo log, and its errors on malformed archives."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import shapely

from priorkit.errors import MapError
from priorkit.geometry.polylines import piece_lengths
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.av2_map import read_av2_map
from priorkit.sources.hd_loader import load_hd_map
from priorkit.sources.logs import LogFrames

LOG = Path(__file__).resolve().parents[2] / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
ARCHIVE = next((LOG / "map").glob("log_map_archive_*.json"))


@pytest.fixture(scope="module")
def frames() -> LogFrames:
    return read_av2_log(LOG)


@pytest.fixture(scope="module")
def hd(frames):
    return read_av2_map(ARCHIVE, frames.crs)


@pytest.fixture(scope="module")
def raw():
    return json.loads(ARCHIVE.read_text())


def _xy(points):
    return np.array([(p["x"], p["y"]) for p in points])


def test_layers_of_the_demo_map(hd):
    assert hd.dataset == "av2" and hd.crs.name == "av2:PIT"
    s = hd.stats
    assert s["lane_segments"] == 199 and s["drivable_areas"] == 8
    assert s["elements"]["ped_crossing"] == 11
    # The 8 drivable areas merge into one polygon with 7 holes: 8 boundary rings.
    assert s["elements"]["boundary"] == 8
    # 110 distinct painted boundary pieces, merged along successors into 31 lines.
    assert s["painted_boundary_pieces"] == 110
    assert s["elements"]["divider"] == 31
    assert hd.lane_coords.shape[0] > 0 and hd.lane_offsets.shape[0] == 200
    assert not hd.lane_two_way.any()  # Argoverse 2 lane segments are one-way
    assert hd.attribution == ("Argoverse 2 data, CC BY-NC-SA 4.0",)


def test_dividers_are_the_painted_boundaries_once(hd, raw):
    painted = [
        shapely.LineString(_xy(l[f"{side}_lane_boundary"]))
        for l in raw["lane_segments"].values()
        for side in ("left", "right")
        if l[f"{side}_lane_mark_type"] != "NONE"
    ]
    union_length = shapely.union_all(painted).length  # each shared boundary once
    coords, offsets = hd.polylines(0)
    assert piece_lengths(coords, offsets).sum() == pytest.approx(union_length, rel=1e-9)


def test_boundaries_are_the_merged_drivable_outline(hd, raw):
    union = shapely.union_all([shapely.Polygon(_xy(a["area_boundary"])) for a in raw["drivable_areas"].values()])
    coords, offsets = hd.polylines(2)
    assert piece_lengths(coords, offsets).sum() == pytest.approx(union.boundary.length, rel=1e-9)
    # Every ring is closed.
    assert all(np.array_equal(coords[offsets[i]], coords[offsets[i + 1] - 1]) for i in range(len(offsets) - 1))


def test_crossings_are_closed_rings_of_their_edges(hd, raw):
    coords, offsets = hd.polylines(1)
    first = next(iter(raw["pedestrian_crossings"].values()))
    e1, e2 = _xy(first["edge1"]), _xy(first["edge2"])
    ring = coords[offsets[0] : offsets[1]]
    np.testing.assert_allclose(ring, np.vstack([e1, e2[::-1], e1[:1]]))


def test_lane_centrelines_run_between_the_boundaries(hd, raw):
    lane = raw["lane_segments"][str(hd.lane_ids[0])]
    left, right = _xy(lane["left_lane_boundary"]), _xy(lane["right_lane_boundary"])
    c = hd.lane_coords[hd.lane_offsets[0] : hd.lane_offsets[1]]
    np.testing.assert_allclose(c[0], 0.5 * (left[0] + right[0]))
    np.testing.assert_allclose(c[-1], 0.5 * (left[-1] + right[-1]))


def test_road_centrelines_exist_and_avoid_bike_lanes(hd, raw):
    n = hd.road_offsets.shape[0] - 1
    assert n >= 10
    bike_mid = [
        shapely.LineString(0.5 * (_xy(l["left_lane_boundary"])[[0, -1]] + _xy(l["right_lane_boundary"])[[0, -1]]))
        for l in raw["lane_segments"].values()
        if l["lane_type"] == "BIKE"
    ]
    roads = shapely.MultiLineString([hd.road_coords[hd.road_offsets[i] : hd.road_offsets[i + 1]] for i in range(n)])
    # The two-way cycle track's shared boundary is not a road centreline.
    yellow_bike = [
        shapely.LineString(_xy(l["left_lane_boundary"]))
        for l in raw["lane_segments"].values()
        if l["lane_type"] == "BIKE" and l["left_lane_mark_type"] == "DASHED_YELLOW"
    ]
    assert bike_mid and yellow_bike
    covered = [shapely.distance(shapely.points(shapely.get_coordinates(g)), roads).max() < 0.3 for g in yellow_bike]
    assert not any(covered)


def test_parse_is_fast(frames):
    read_av2_map(ARCHIVE, frames.crs)
    t = time.perf_counter()
    read_av2_map(ARCHIVE, frames.crs)
    assert time.perf_counter() - t < 1.0  # the benchmark holds the real target (100 ms)


def test_load_hd_map_dispatch(frames):
    hd = load_hd_map(frames)
    assert hd is not None and hd.log_id == frames.log_id and hd.dataset == "av2"
    assert load_hd_map(frames).elements is hd.elements  # parsed once, cached
    assert hd.contains(frames.x_m, frames.y_m).all()
    no_map = LogFrames(**{**frames.__dict__, "map_path": None})
    assert load_hd_map(no_map) is None


def _write(tmp_path: Path, data) -> Path:
    p = tmp_path / "log_map_archive_x____PIT_city_1.json"
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def test_malformed_archives_name_the_file_and_element(tmp_path, frames, raw):
    with pytest.raises(MapError, match="not valid JSON"):
        read_av2_map(_write(tmp_path, "{not json"), frames.crs)
    with pytest.raises(MapError, match="lane_segments"):
        read_av2_map(_write(tmp_path, {"drivable_areas": {}}), frames.crs)
    bad = json.loads(json.dumps(raw))
    key = next(iter(bad["lane_segments"]))
    del bad["lane_segments"][key]["left_lane_boundary"]
    with pytest.raises(MapError, match=rf"log_map_archive_x.*lane_segments\[{key}\]"):
        read_av2_map(_write(tmp_path, bad), frames.crs)
    bad = json.loads(json.dumps(raw))
    key = next(iter(bad["drivable_areas"]))
    bad["drivable_areas"][key]["area_boundary"] = [{"x": 1.0}]
    with pytest.raises(MapError, match=rf"drivable_areas\[{key}\]\.area_boundary"):
        read_av2_map(_write(tmp_path, bad), frames.crs)
    bad = json.loads(json.dumps(raw))
    key = next(iter(bad["pedestrian_crossings"]))
    bad["pedestrian_crossings"][key]["edge1"] = [{"x": 1.0, "y": float("nan"), "z": 0.0}, {"x": 2.0, "y": 1.0, "z": 0.0}]
    with pytest.raises(MapError, match=rf"pedestrian_crossings\[{key}\]\.edge1"):
        read_av2_map(_write(tmp_path, bad), frames.crs)
    with pytest.raises(MapError, match="does not exist"):
        read_av2_map(tmp_path / "missing.json", frames.crs)
