"""The batched crop (every frame of a shard at once) equals the per-frame crop, perturbed or not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from priorkit.sources.av2 import read_av2_log
from priorkit.sources.hd_loader import load_hd_map

LOG = Path(__file__).resolve().parents[2] / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


@pytest.mark.parametrize("perturbed", [False, True])
@pytest.mark.parametrize("classes", [None, (2,)])
def test_crop_frames_equals_crop_per_frame(perturbed, classes):
    frames = read_av2_log(LOG)
    hd = load_hd_map(frames)
    rng = np.random.default_rng(1)
    b = hd.bounds_m()
    n = 300
    x, y = rng.uniform(b[0], b[2], n), rng.uniform(b[1], b[3], n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    x[:160], y[:160], yaw[:160] = frames.x_m, frames.y_m, frames.yaw_rad
    offsets = rng.normal(size=(n, 3)) * [1.0, 1.0, 0.05] if perturbed else None
    batch = hd.elements.crop_frames(x, y, yaw, 30.0, 15.0, classes=classes, offsets=offsets)
    assert batch.frame_offsets.shape == (n + 1,) and batch.count > 0
    for f in range(n):
        one = hd.elements.crop(x[f], y[f], yaw[f], 30.0, 15.0, classes=classes,
                               offset=None if offsets is None else tuple(map(float, offsets[f])))
        a, e = batch.frame_offsets[f], batch.frame_offsets[f + 1]
        np.testing.assert_array_equal(batch.polyline[a:e], one.parent)
        np.testing.assert_array_equal(batch.offsets[a : e + 1] - batch.offsets[a], one.offsets)
        np.testing.assert_allclose(batch.coords[batch.offsets[a] : batch.offsets[e]], one.coords, rtol=0, atol=1e-9)


def test_windows_clear_of_cuts_equals_the_brute_force_test():
    frames = read_av2_log(LOG)
    hd = load_hd_map(frames)
    assert hd.cut_points.shape[0] > 0
    rng = np.random.default_rng(2)
    b = hd.bounds_m()
    n = 2000
    x, y, yaw = rng.uniform(b[0], b[2], n), rng.uniform(b[1], b[3], n), rng.uniform(-np.pi, np.pi, n)
    got = hd.windows_clear_of_cuts(x, y, yaw, 30.0, 15.0)
    d = hd.cut_points[None, :, :] - np.stack([x, y], axis=1)[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    ex, ey = c * d[..., 0] + s * d[..., 1], c * d[..., 1] - s * d[..., 0]
    expected = ~((np.abs(ex) <= 30.0) & (np.abs(ey) <= 15.0)).any(axis=1)
    np.testing.assert_array_equal(got, expected)
    assert 0 < expected.sum() < n  # both kinds of window occur
