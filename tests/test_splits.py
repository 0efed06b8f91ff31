"""Area split: tiles, buffer, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from priorkit.config import EgoWindow
from priorkit.errors import ConfigError
from priorkit.splits import area_split, split_report

R = EgoWindow().half_diagonal_m


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    tile=st.sampled_from([50.0, 100.0, 250.0]),
    frac=st.floats(0.05, 0.6),
    n=st.integers(50, 400),
    extent=st.floats(100.0, 2000.0),
)
def test_no_val_window_overlaps_a_train_window(seed, tile, frac, n, extent):
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-extent, extent, (2, n))
    s = area_split(x, y, tile_m=tile, val_fraction=frac, seed=seed, buffer_m=R)
    tr, va = s.labels == "train", s.labels == "val"
    assert (s.keep == (tr | va)).all()
    if tr.any() and va.any():
        d = np.hypot(x[tr][:, None] - x[va][None], y[tr][:, None] - y[va][None])
        assert d.min() >= 2 * R
    # val frames sit in whole val tiles
    ix, iy = np.floor(x / tile), np.floor(y / tile)
    val_tiles = set(zip(ix[va].tolist(), iy[va].tolist()))
    train_tiles = set(zip(ix[tr].tolist(), iy[tr].tolist()))
    assert not (val_tiles & train_tiles)


def test_windows_really_do_not_overlap():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 600, (2, 300))
    yaw = rng.uniform(-np.pi, np.pi, 300)
    s = area_split(x, y, tile_m=100.0, val_fraction=0.3, seed=1, buffer_m=R)
    w = EgoWindow()

    def window(i):
        c, sn = np.cos(yaw[i]), np.sin(yaw[i])
        return shapely.Polygon(w.corners_ego() @ np.array([[c, -sn], [sn, c]]).T + [x[i], y[i]])

    train = shapely.union_all([window(i) for i in np.flatnonzero(s.labels == "train")])
    val = shapely.union_all([window(i) for i in np.flatnonzero(s.labels == "val")])
    assert not train.is_empty and not val.is_empty
    assert train.intersection(val).area == 0.0


def test_deterministic_and_seeded():
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 1000, (2, 500))
    a = area_split(x, y, tile_m=100.0, val_fraction=0.2, seed=3, buffer_m=R)
    b = area_split(x, y, tile_m=100.0, val_fraction=0.2, seed=3, buffer_m=R)
    np.testing.assert_array_equal(a.labels, b.labels)
    c = area_split(x, y, tile_m=100.0, val_fraction=0.2, seed=4, buffer_m=R)
    assert not np.array_equal(a.labels, c.labels)
    frac = (a.labels == "val").sum() / 500
    assert 0.1 < frac < 0.3


def test_report_and_errors():
    labels = np.array(["train", "val", None, "train"], dtype=object)
    assert split_report(labels) == {"train": 2, "val": 1, "test": 0, "dropped": 1, "total": 4}
    s = area_split(np.array([0.0, 500.0]), np.array([0.0, 0.0]), tile_m=100.0, val_fraction=0.5, seed=0, buffer_m=R)
    rep = s.report()
    assert rep["train"] == 1 and rep["val"] == 1 and rep["buffer_m"] == R
    assert area_split(np.zeros(0), np.zeros(0), buffer_m=R).report()["total"] == 0
    for kwargs in ({"tile_m": 0.0}, {"val_fraction": 1.5}, {"buffer_m": -1.0}):
        with pytest.raises(ConfigError):
            area_split(np.zeros(3), np.zeros(3), **{"buffer_m": R, **kwargs})
