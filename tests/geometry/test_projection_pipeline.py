"""The per-log transverse Mercator of GPS logs is built as a PROJ pipeline: the same numbers as from_crs."""

from __future__ import annotations

import numpy as np
import pyproj
import pytest

from priorkit.geometry.projection import LogCRS, _to_lonlat, _to_projected, transverse_mercator_crs


@pytest.mark.parametrize("lat0,lon0", [(40.4412345678, -79.99876543), (-33.8688, 151.2093), (1.29, 103.78),
                                        (64.1466, -21.9426), (0.0, 0.0)])
def test_tmerc_pipeline_equals_pyprojs_own_operation(lat0, lon0):
    crs = transverse_mercator_crs(lat0, lon0)
    assert "pipeline" in _to_projected(crs.crs).definition  # the fast path is taken
    ref_fwd = pyproj.Transformer.from_crs("EPSG:4326", crs.crs, always_xy=True)
    ref_inv = pyproj.Transformer.from_crs(crs.crs, "EPSG:4326", always_xy=True)
    rng = np.random.default_rng(7)
    lon = lon0 + rng.uniform(-0.3, 0.3, 500)
    lat = np.clip(lat0 + rng.uniform(-0.3, 0.3, 500), -89.0, 89.0)
    x, y = crs.to_metric(lon, lat)
    ex, ey = ref_fwd.transform(lon, lat)
    assert np.abs(x - ex).max() < 1e-9 and np.abs(y - ey).max() < 1e-9
    lo, la = crs.to_lonlat(x, y)
    rlo, rla = ref_inv.transform(ex, ey)
    assert np.abs(lo - rlo).max() < 1e-12 and np.abs(la - rla).max() < 1e-12
    # And a hand-worked point: the centre is (0, 0); 0.001 deg north is about 111 m.
    cx, cy = crs.to_metric(np.array([lon0]), np.array([lat0]))
    assert abs(float(cx[0])) < 1e-9 and abs(float(cy[0])) < 1e-9
    _, ny = crs.to_metric(np.array([lon0]), np.array([lat0 + 0.001]))
    assert 110.5 < float(ny[0]) < 111.8


def test_other_proj_strings_take_pyprojs_operation_search():
    nad83 = "+proj=tmerc +lat_0=40 +lon_0=-80 +k=0.9999 +x_0=500000 +y_0=0 +datum=NAD83 +units=m +no_defs +type=crs"
    t = _to_projected(nad83)
    ref = pyproj.Transformer.from_crs("EPSG:4326", nad83, always_xy=True)
    assert t.definition == ref.definition
    assert _to_lonlat(nad83).definition == pyproj.Transformer.from_crs(nad83, "EPSG:4326", always_xy=True).definition
    log = LogCRS(name="x", crs=nad83)
    x, y = log.to_metric(np.array([-80.0]), np.array([40.0]))  # the projection's origin (NAD83 ~ WGS84 here)
    assert float(x[0]) == pytest.approx(500000.0, abs=1e-6) and abs(float(y[0])) < 1e-6
