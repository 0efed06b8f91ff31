"""Polylines that keep their shape: the SD and HD priors stay within one pixel (0.3 m) of their source.

Measured with shapely against the unclipped source lines (``shape_check.py``), both ways, on the real
demo log and on frames along its map's lanes, perturbation off. Without the split
(``max_polyline_length_m = inf``) an 11-point road boundary cuts across curb notches by metres.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from bench_polyline_shape import frame_sets, measure  # noqa: E402

PIXEL_M = 0.3


@pytest.fixture(scope="module")
def sets():
    return frame_sets(lane_spacing_m=2.0)


@pytest.mark.parametrize("name", ["demo log", "lane frames"])
def test_default_split_keeps_every_prior_within_a_pixel(sets, name):
    config, frames = sets[name]
    result = measure(config, frames, config.window.max_polyline_length_m)
    for prior in ("hd", "sd"):
        r = result[prior]
        assert r["frames"] > 100, prior
        assert r["src->prior max"] <= PIXEL_M, (prior, r)
        assert r["prior->src max"] <= PIXEL_M, (prior, r)


def test_without_the_split_boundaries_cut_corners(sets):
    config, frames = sets["lane frames"]
    assert measure(config, frames, math.inf)["hd"]["src->prior max"] > 1.0
