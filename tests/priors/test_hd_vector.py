"""The HD vector prior: road boundaries only, resampled; seeded perturbation; absence."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from priorkit.config import EgoWindow, HdPerturbation
from priorkit.geometry.polylines import resample_pieces
from priorkit.priors.base import Absent, Pose, VectorPrior
from priorkit.priors.ground_truth import GroundTruthBuilder
from priorkit.priors.hd_vector import HdPrior
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.hd_map import load_hd_map

LOG = Path(__file__).resolve().parents[2] / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
WINDOW = EgoWindow()
#: A window that holds the whole demo map: nothing is clipped, so a rigid offset commutes with resampling.
HUGE = EgoWindow(length_m=900.0, width_m=900.0)


@pytest.fixture(scope="module")
def log():
    frames = read_av2_log(LOG)
    return frames, load_hd_map(frames)


def test_prior_is_the_boundaries_of_the_ground_truth_resampled(log):
    frames, hd = log
    prior = HdPrior.for_log(hd, WINDOW)
    gt = GroundTruthBuilder.for_log(hd, WINDOW)
    for i in (0, 60, 120, 159):
        pose = frames.pose(i)
        v, offset = prior.extract(pose)
        assert offset is None
        assert isinstance(v, VectorPrior)
        assert v.points.dtype == np.float32 and v.points.shape[1:] == (WINDOW.points_per_polyline, 2)
        assert v.classes.dtype == np.int8 and (v.classes == 2).all()
        e = gt.extract(pose)
        keep = np.flatnonzero(e.classes == 2)
        lines = [e.coords[e.offsets[k] : e.offsets[k + 1]].astype(np.float64) for k in keep]
        coords = np.concatenate(lines)
        offsets = np.concatenate([[0], np.cumsum([len(a) for a in lines])])
        expect = resample_pieces(coords, offsets, WINDOW.points_per_polyline)
        np.testing.assert_allclose(v.points, expect, atol=1e-4)


def test_absent_reasons(log):
    frames, hd = log
    far = Pose(0, 0, x_m=1e5, y_m=0.0, yaw_rad=0.0, lon_deg=0.0, lat_deg=0.0)
    assert HdPrior.for_log(hd, WINDOW).extract(far) == (Absent("outside HD map"), None)
    assert HdPrior.for_log(None, WINDOW).extract(frames.pose(0)) == (Absent("no HD map for this log"), None)


def test_perturbation_is_the_returned_rigid_offset(log):
    frames, hd = log
    perturb = HdPerturbation(sigma_x_m=1.0, sigma_y_m=0.5, sigma_theta_rad=0.05, seed=3)
    clean = HdPrior.for_log(hd, HUGE)
    moved = HdPrior.for_log(hd, HUGE, perturb)
    pose = frames.pose(10)
    v0, _ = clean.extract(pose)
    v1, (dx, dy, dth) = moved.extract(pose)
    assert (dx, dy, dth) != (0.0, 0.0, 0.0)
    c, s = np.cos(dth), np.sin(dth)
    expect = v0.points.astype(np.float64) @ np.array([[c, -s], [s, c]]).T + [dx, dy]
    np.testing.assert_allclose(v1.points, expect, atol=1e-3)


def test_perturbation_is_seeded_per_frame_not_per_call_order(log):
    frames, hd = log
    perturb = HdPerturbation(sigma_x_m=0.5, sigma_y_m=0.5, sigma_theta_rad=0.02, dropout=0.3, seed=7)
    a = HdPrior.for_log(hd, WINDOW, perturb)
    order = [5, 100, 42, 5]
    first = {i: a.extract(frames.pose(i)) for i in order}
    again = {i: HdPrior.for_log(hd, WINDOW, perturb).extract(frames.pose(i)) for i in reversed(order)}
    for i in order:
        np.testing.assert_array_equal(first[i][0].points, again[i][0].points)
        assert first[i][1] == again[i][1]
    assert first[5][1] != first[100][1]
    other_seed = HdPrior.for_log(hd, WINDOW, HdPerturbation(sigma_x_m=0.5, seed=8)).extract(frames.pose(5))[1]
    assert other_seed != first[5][1]
    other_log = HdPrior.for_log(hd.for_log("another-log"), WINDOW, perturb).extract(frames.pose(5))[1]
    assert other_log != first[5][1]


def test_dropout_rate_and_zero_sigma(log):
    frames, hd = log
    kept = total = 0
    for i in range(len(frames)):
        pose = frames.pose(i)
        full, _ = HdPrior.for_log(hd, WINDOW).extract(pose)
        dropped, off = HdPrior.for_log(hd, WINDOW, HdPerturbation(dropout=0.5, seed=1)).extract(pose)
        assert off == (0.0, 0.0, 0.0)
        total += full.count
        kept += dropped.count
    assert 0.3 < kept / total < 0.7
    pose = frames.pose(0)
    same, off = HdPrior.for_log(hd, WINDOW, HdPerturbation()).extract(pose)
    np.testing.assert_array_equal(same.points, HdPrior.for_log(hd, WINDOW).extract(pose)[0].points)


def test_describe_is_json_with_attribution(log):
    _, hd = log
    d = HdPrior.for_log(hd, WINDOW, HdPerturbation(sigma_x_m=1.0)).describe()
    json.dumps(d)
    assert d["attribution"] == ["Argoverse 2 data, CC BY-NC-SA 4.0"]
    assert d["perturbation"]["sigma_x_m"] == 1.0
    assert HdPrior.for_log(None, WINDOW).describe()["attribution"] == []


def test_bad_perturbation_is_a_config_error(log):
    from priorkit.errors import ConfigError

    _, hd = log
    with pytest.raises(ConfigError, match="dropout"):
        HdPrior.for_log(hd, WINDOW, HdPerturbation(dropout=1.5))
    with pytest.raises(ConfigError, match="sigma_x_m"):
        HdPrior.for_log(hd, WINDOW, HdPerturbation(sigma_x_m=-1.0))
