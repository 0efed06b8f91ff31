"""The HD vector prior: road boundaries only, resampled; seeded perturbation; absence."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from priorkit.config import EgoWindow, HdPerturbation
from priorkit.geometry.polylines import resample_split
from priorkit.priors.base import Absent, Pose, VectorPrior
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.hd_loader import load_hd_map

sys.path.append(str(Path(__file__).resolve().parent))
from one_frame import gt_many, hd_many, hd_one, hd_prior  # noqa: E402

LOG = Path(__file__).resolve().parents[2] / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
WINDOW = EgoWindow()
#: A window that holds the whole demo map: nothing is clipped, so a rigid offset commutes with resampling.
HUGE = EgoWindow(length_m=900.0, width_m=900.0)


@pytest.fixture(scope="module")
def log():
    frames = read_av2_log(LOG)
    return frames, load_hd_map(frames)


def test_prior_is_the_boundaries_of_the_ground_truth_split_and_resampled(log):
    frames, hd = log
    poses = [frames.pose(i) for i in (0, 60, 120, 159)]
    for (v, offset), e in zip(hd_many(hd, WINDOW, poses), gt_many(hd, WINDOW, poses)):
        assert offset is None
        assert isinstance(v, VectorPrior)
        assert v.points.dtype == np.float32 and v.points.shape[1:] == (WINDOW.points_per_polyline, 2)
        assert v.classes.dtype == np.int8 and (v.classes == 2).all()
        keep = np.flatnonzero(e.classes == 2)
        lines = [e.coords[e.offsets[k] : e.offsets[k + 1]].astype(np.float64) for k in keep]
        coords = np.concatenate(lines)
        offsets = np.concatenate([[0], np.cumsum([len(a) for a in lines])])
        expect, _ = resample_split(coords, offsets, WINDOW.points_per_polyline, WINDOW.max_polyline_length_m)
        np.testing.assert_allclose(v.points, expect, atol=1e-4)
        # No part is longer than the window's limit.
        lengths = np.linalg.norm(np.diff(v.points.astype(np.float64), axis=1), axis=2).sum(axis=1)
        assert lengths.max() <= WINDOW.max_polyline_length_m + 1e-3


def test_absent_reasons(log):
    frames, hd = log
    far = Pose(0, 0, x_m=1e5, y_m=0.0, yaw_rad=0.0, lon_deg=0.0, lat_deg=0.0)
    assert hd_one(hd, WINDOW, far) == (Absent("outside HD map"), None)
    assert hd_one(None, WINDOW, frames.pose(0)) == (Absent("no HD map for this log"), None)


def test_perturbation_is_the_returned_rigid_offset(log):
    frames, hd = log
    perturb = HdPerturbation(sigma_x_m=1.0, sigma_y_m=0.5, sigma_theta_rad=0.05, seed=3)
    pose = frames.pose(10)
    # The huge window holds the archive's crop cuts, where the prior is absent: forget them here.
    hd = dataclasses.replace(hd, cut_points=np.zeros((0, 2)))
    v0, _ = hd_one(hd, HUGE, pose)
    v1, (dx, dy, dth) = hd_one(hd, HUGE, pose, perturb)
    assert (dx, dy, dth) != (0.0, 0.0, 0.0)
    c, s = np.cos(dth), np.sin(dth)
    expect = v0.points.astype(np.float64) @ np.array([[c, -s], [s, c]]).T + [dx, dy]
    np.testing.assert_allclose(v1.points, expect, atol=1e-3)


def test_perturbation_is_seeded_per_frame_not_per_call_order(log):
    frames, hd = log
    perturb = HdPerturbation(sigma_x_m=0.5, sigma_y_m=0.5, sigma_theta_rad=0.02, dropout=0.3, seed=7)
    order = [5, 100, 42, 5]
    # One batch in one order, and one frame at a time in another: the same draws.
    first = dict(zip(order, hd_many(hd, WINDOW, [frames.pose(i) for i in order], perturb)))
    again = {i: hd_one(hd, WINDOW, frames.pose(i), perturb) for i in reversed(order)}
    for i in order:
        np.testing.assert_array_equal(first[i][0].points, again[i][0].points)
        assert first[i][1] == again[i][1]
    assert first[5][1] != first[100][1]
    other_seed = hd_one(hd, WINDOW, frames.pose(5), HdPerturbation(sigma_x_m=0.5, seed=8))[1]
    assert other_seed != first[5][1]
    other_log = hd_one(hd.for_log("another-log"), WINDOW, frames.pose(5), perturb)[1]
    assert other_log != first[5][1]


def test_dropout_rate_and_zero_sigma(log):
    frames, hd = log
    kept = total = 0
    poses = [frames.pose(i) for i in range(len(frames))]
    for (full, _), (dropped, off) in zip(hd_many(hd, WINDOW, poses), hd_many(hd, WINDOW, poses, HdPerturbation(dropout=0.5, seed=1))):
        assert off == (0.0, 0.0, 0.0)
        total += full.count
        kept += dropped.count
    assert 0.3 < kept / total < 0.7
    pose = frames.pose(0)
    same, off = hd_one(hd, WINDOW, pose, HdPerturbation())
    np.testing.assert_array_equal(same.points, hd_one(hd, WINDOW, pose)[0].points)


def test_describe_is_json_with_attribution(log):
    _, hd = log
    d = hd_prior(hd, WINDOW, perturb=HdPerturbation(sigma_x_m=1.0)).describe()
    json.dumps(d)
    assert d["attribution"] == ["Argoverse 2 data, CC BY-NC-SA 4.0"]
    assert d["perturbation"]["sigma_x_m"] == 1.0
    assert hd_prior(None, WINDOW).describe()["attribution"] == []


def test_bad_perturbation_is_a_config_error(log):
    from priorkit.errors import ConfigError

    _, hd = log
    with pytest.raises(ConfigError, match="dropout"):
        hd_prior(hd, WINDOW, perturb=HdPerturbation(dropout=1.5))
    with pytest.raises(ConfigError, match="sigma_x_m"):
        hd_prior(hd, WINDOW, perturb=HdPerturbation(sigma_x_m=-1.0))
