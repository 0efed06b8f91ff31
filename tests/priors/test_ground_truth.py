"""Ground truth on the real Argoverse 2 demo log: definitions pinned against shapely on the raw JSON."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely

from priorkit.config import EgoWindow
from priorkit.geometry.polylines import piece_lengths
from priorkit.priors.base import Absent, Pose
from priorkit.schemas import ELEMENT_CLASS_NAMES, ELEMENT_PALETTE_RGB
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.hd_loader import load_hd_map

sys.path.append(str(Path(__file__).resolve().parent))
from one_frame import gt_many, gt_one, gt_prior, hd_one  # noqa: E402

LOG = Path(__file__).resolve().parents[2] / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
WINDOW = EgoWindow()

#: Hand-checked counts (divider, ped_crossing, boundary) around the ego, looked at in a rendered picture
#: (frames 0 and 120: the ego approaches, then stands at, the crossing-framed intersection).
HAND_CHECKED = {0: (5, 3, 2), 80: (5, 3, 2), 120: (9, 4, 4), 159: (9, 4, 4)}


@pytest.fixture(scope="module")
def log():
    frames = read_av2_log(LOG)
    return frames, load_hd_map(frames)


@pytest.fixture(scope="module")
def raw():
    path = next((LOG / "map").glob("log_map_archive_*.json"))
    return json.loads(path.read_text())


def _xy(points):
    return np.array([(p["x"], p["y"]) for p in points])


def _window_polygon(pose: Pose) -> shapely.Polygon:
    c, s = np.cos(pose.yaw_rad), np.sin(pose.yaw_rad)
    corners = WINDOW.corners_ego() @ np.array([[c, -s], [s, c]]).T + [pose.x_m, pose.y_m]
    return shapely.Polygon(corners)


def _parts(geom) -> tuple[int, float]:
    """Number of maximal lines and their total length of a clipped linework."""
    lines = [g for g in shapely.get_parts(geom) if g.geom_type in ("LineString", "LinearRing") and g.length > 1e-6]
    if not lines:
        return 0, 0.0
    merged = [g for g in shapely.get_parts(shapely.line_merge(shapely.union_all(lines))) if g.length > 1e-6]
    return len(merged), float(sum(g.length for g in merged))


def _reference(raw, pose: Pose) -> list[tuple[int, float]]:
    """Counts and lengths per class computed independently with shapely from the raw archive."""
    win = _window_polygon(pose)
    painted = [
        shapely.LineString(_xy(lane[f"{side}_lane_boundary"]))
        for lane in raw["lane_segments"].values()
        for side in ("left", "right")
        if lane[f"{side}_lane_mark_type"] != "NONE"
    ]
    dividers = _parts(shapely.intersection(shapely.line_merge(shapely.union_all(painted)), win))
    xing = [(0, 0.0)]
    for c in raw["pedestrian_crossings"].values():
        ring = shapely.LinearRing(np.vstack([_xy(c["edge1"]), _xy(c["edge2"])[::-1]]))
        xing.append(_parts(shapely.intersection(ring, win)))
    crossings = (sum(n for n, _ in xing), sum(l for _, l in xing))
    drivable = shapely.union_all([shapely.Polygon(_xy(a["area_boundary"])) for a in raw["drivable_areas"].values()])
    boundaries = _parts(shapely.intersection(drivable.boundary, win))
    return [dividers, crossings, boundaries]


def _mine(elements) -> list[tuple[int, float]]:
    lengths = piece_lengths(elements.coords.astype(np.float64), elements.offsets)
    return [(int((elements.classes == k).sum()), float(lengths[elements.classes == k].sum())) for k in range(3)]


@pytest.mark.parametrize("frame", sorted(HAND_CHECKED))
def test_counts_per_class_match_hand_check_and_shapely(log, raw, frame):
    frames, hd = log
    pose = frames.pose(frame)
    gt = gt_one(hd, WINDOW, pose)
    mine = _mine(gt)
    assert tuple(n for n, _ in mine) == HAND_CHECKED[frame]
    ref = _reference(raw, pose)
    for cls, ((n, length), (n_ref, length_ref)) in enumerate(zip(mine, ref)):
        assert n == n_ref, ELEMENT_CLASS_NAMES[cls]
        assert length == pytest.approx(length_ref, abs=0.01), ELEMENT_CLASS_NAMES[cls]


def test_elements_lie_in_window_and_types(log):
    frames, hd = log
    gt = gt_one(hd, WINDOW, frames.pose(100))
    assert gt.coords.dtype == np.float32 and gt.offsets.dtype == np.int64 and gt.classes.dtype == np.int8
    assert gt.offsets[0] == 0 and gt.offsets[-1] == gt.coords.shape[0]
    assert (np.diff(gt.offsets) >= 2).all()
    assert (np.abs(gt.coords[:, 0]) <= WINDOW.half_length_m + 1e-4).all()
    assert (np.abs(gt.coords[:, 1]) <= WINDOW.half_width_m + 1e-4).all()
    assert (np.diff(gt.classes) >= 0).all()  # dividers, then crossings, then boundaries


def test_window_edge_never_becomes_an_element(log):
    """No element runs along the window's edge: polygon rings are clipped as lines."""
    frames, hd = log
    gt = gt_one(hd, WINDOW, frames.pose(120))
    c = gt.coords.astype(np.float64)
    for k in range(gt.count):
        seg = c[gt.offsets[k] : gt.offsets[k + 1]]
        a, b = seg[:-1], seg[1:]
        on_x = (np.abs(np.abs(a[:, 0]) - WINDOW.half_length_m) < 1e-3) & (np.abs(a[:, 0] - b[:, 0]) < 1e-3)
        on_y = (np.abs(np.abs(a[:, 1]) - WINDOW.half_width_m) < 1e-3) & (np.abs(a[:, 1] - b[:, 1]) < 1e-3)
        long = np.linalg.norm(b - a, axis=1) > 0.05
        assert not ((on_x | on_y) & long).any()


def test_crossing_inside_window_is_one_closed_ring(log):
    frames, hd = log
    gt = gt_one(hd, WINDOW, frames.pose(159))
    rings = [gt.coords[gt.offsets[k] : gt.offsets[k + 1]] for k in np.flatnonzero(gt.classes == 1)]
    closed = [r for r in rings if np.allclose(r[0], r[-1], atol=1e-4)]
    assert closed, "at least one crossing lies wholly in the window"
    assert all(r.shape[0] == 5 for r in closed)


def test_absent_outside_map_and_without_map(log):
    frames, hd = log
    far = Pose(0, 0, x_m=-5000.0, y_m=-5000.0, yaw_rad=0.0, lon_deg=0.0, lat_deg=0.0)
    assert gt_one(hd, WINDOW, far) == Absent("outside HD map")
    assert gt_one(None, WINDOW, frames.pose(0)) == Absent("no HD map for this log")
    assert isinstance(gt_prior(hd, WINDOW).describe()["attribution"], list)


def _render(gt, prior) -> np.ndarray:
    scale = 3
    img = np.full((WINDOW.height_px * scale, WINDOW.width_px * scale, 3), 25, np.uint8)

    def px(a):
        return np.round((WINDOW.ego_to_pixel(a) + 0.5) * scale - 0.5).astype(np.int32)

    for k in range(gt.count):
        rgb = ELEMENT_PALETTE_RGB[int(gt.classes[k])]
        cv2.polylines(img, [px(gt.coords[gt.offsets[k] : gt.offsets[k + 1]])], False, tuple(int(v) for v in rgb[::-1]), 4)
    for k in range(prior.count):
        cv2.polylines(img, [px(prior.points[k])], False, (255, 255, 255), 1)
    return img


def test_render_picture(log, tmp_path):
    """A picture of two frames (ground truth in the palette, the HD prior in white) for a person to look at."""
    frames, hd = log
    tiles = []
    for i in (0, 120):
        pose = frames.pose(i)
        gt = gt_one(hd, WINDOW, pose)
        prior, _ = hd_one(hd, WINDOW, pose)
        tiles.append(_render(gt, prior))
    out = tmp_path / "gt_frames.png"
    assert cv2.imwrite(str(out), np.concatenate(tiles, axis=1))
    img = cv2.imread(str(out))
    # Every class's colour is drawn.
    for rgb in ELEMENT_PALETTE_RGB:
        assert (img.reshape(-1, 3) == np.array(rgb[::-1], np.uint8)).all(axis=1).any()


def _square_map(ring: np.ndarray, closed_polygon: bool = True):
    from priorkit.geometry.projection import transverse_mercator_crs
    from priorkit.sources.hd_map import HdMap

    return HdMap.from_layers(
        dataset="synthetic", name="square", source_path=Path("square.json"), crs=transverse_mercator_crs(40.0, -80.0),
        dividers=[], ped_crossings=[ring] if closed_polygon else [], boundaries=[], lanes=[], lane_two_way=[],
        lane_ids=[], roads=[], drivable=shapely.box(-100, -100, 100, 100), attribution=(),
    )


def test_ring_starting_inside_the_window_is_one_piece():
    # A 20 m x 40 m ring starting at the ego, running out of the window through its right edge and back.
    ring = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, -40.0], [-10.0, -40.0], [-10.0, 0.0], [0.0, 0.0]])
    hd = _square_map(ring)
    gt = gt_one(hd, WINDOW, Pose(0, 0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert gt.count == 1
    piece = gt.coords[gt.offsets[0] : gt.offsets[1]]
    np.testing.assert_allclose(piece[0], [-10.0, -15.0])
    np.testing.assert_allclose(piece[-1], [10.0, -15.0])
    assert piece_lengths(piece.astype(np.float64), np.array([0, len(piece)]))[0] == pytest.approx(15 + 10 + 10 + 15)


def test_map_pickles_for_worker_processes(log):
    import pickle

    frames, hd = log
    again = pickle.loads(pickle.dumps(hd))
    pose = frames.pose(7)
    a = gt_one(hd, WINDOW, pose)
    b = gt_one(again, WINDOW, pose)
    np.testing.assert_array_equal(a.coords, b.coords)
    np.testing.assert_array_equal(a.classes, b.classes)


def test_random_poses_match_shapely(log, raw):
    """Any pose in the map, any yaw: counts and lengths per class equal the shapely reference."""
    frames, hd = log
    rng = np.random.default_rng(11)
    # Random windows may hold the archive's crop cuts (absent there): the geometry is checked everywhere.
    hd = dataclasses.replace(hd, cut_points=np.zeros((0, 2)))
    x0, y0, x1, y1 = 1340.0, 90.0, 1630.0, 330.0
    poses = []
    while len(poses) < 25:
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if hd.contains(x, y):
            poses.append(Pose(len(poses), 0, float(x), float(y), float(rng.uniform(-np.pi, np.pi)), 0.0, 0.0))
    # One batch of 25 frames against 25 shapely references.
    for pose, elements in zip(poses, gt_many(hd, WINDOW, poses)):
        mine = _mine(elements)
        ref = _reference(raw, pose)
        for cls, ((n, length), (n_ref, length_ref)) in enumerate(zip(mine, ref)):
            assert n == n_ref, (ELEMENT_CLASS_NAMES[cls], pose)
            assert length == pytest.approx(length_ref, abs=0.01), (ELEMENT_CLASS_NAMES[cls], pose)
