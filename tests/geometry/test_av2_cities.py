"""All six Argoverse 2 cities resolve to their city frames: origins pinned against the av2 package and pyproj."""

from __future__ import annotations

import numpy as np
import pyproj
import pytest

from priorkit.errors import ConfigError
from priorkit.geometry.projection import AV2_CITY_NAMES, AV2_CITY_ORIGINS, av2_city_code, av2_city_crs

utm = pytest.importorskip("av2.geometry.utm")

CITIES = ("ATX", "DTW", "MIA", "PAO", "PIT", "WDC")


def test_the_six_cities_and_their_scenario_names():
    assert sorted(AV2_CITY_ORIGINS) == sorted(CITIES)
    assert sorted(AV2_CITY_NAMES.values()) == sorted(CITIES)
    assert sorted(c.value for c in utm.CityName) == sorted(CITIES)
    for name, code in AV2_CITY_NAMES.items():
        assert av2_city_code(name) == code
        assert av2_city_code(name.upper()) == code
        assert av2_city_code(code.lower()) == code
        assert av2_city_crs(name) == av2_city_crs(code)


@pytest.mark.parametrize("city", CITIES)
def test_origin_and_zone_are_the_av2_packages(city):
    name = utm.CityName(city)
    lat, lon, zone = AV2_CITY_ORIGINS[city]
    assert (lat, lon) == utm.CITY_ORIGIN_LATLONG_DICT[name]
    assert zone == utm.UTM_ZONE_MAP[name]


@pytest.mark.parametrize("city", CITIES)
def test_city_frame_matches_av2_package_and_pyproj(city):
    """City-frame points to WGS84 by priorkit, by av2's own converter and by a PROJ string: < 1 mm apart."""
    crs = av2_city_crs(city)
    assert crs.name == f"av2:{city}" and crs.rotation_rad == 0.0
    lat0, lon0, zone = AV2_CITY_ORIGINS[city]
    proj = pyproj.Proj(f"+proj=utm +zone={zone} +datum=WGS84 +units=m +no_defs")
    e0, n0 = proj(lon0, lat0)
    assert crs.origin_x_m == pytest.approx(e0, abs=1e-6) and crs.origin_y_m == pytest.approx(n0, abs=1e-6)
    rng = np.random.default_rng(len(city) + zone)
    pts = rng.uniform(-5000.0, 5000.0, (40, 2))
    lon, lat = crs.to_lonlat(pts[:, 0], pts[:, 1])
    ref = utm.convert_city_coords_to_wgs84(pts, utm.CityName(city))  # (lat, lon)
    geod = pyproj.Geod(ellps="WGS84")
    _, _, d_av2 = geod.inv(lon, lat, ref[:, 1], ref[:, 0])
    assert d_av2.max() < 1e-3
    lon_p, lat_p = proj(pts[:, 0] + e0, pts[:, 1] + n0, inverse=True)
    _, _, d_proj = geod.inv(lon, lat, lon_p, lat_p)
    assert d_proj.max() < 1e-3
    # And back: the origin is (0, 0) of the city frame.
    x, y = crs.to_metric(np.array([lon0]), np.array([lat0]))
    assert abs(float(x[0])) < 1e-6 and abs(float(y[0])) < 1e-6


def test_wdc_origin_is_not_the_old_one_6_m_west():
    crs = av2_city_crs("WDC")
    x, y = crs.to_metric(np.array([-77.0355764]), np.array([38.889377]))
    assert float(x[0]) == pytest.approx(-6.2, abs=0.1) and abs(float(y[0])) < 0.2  # meridian convergence, about 1.2 deg


def test_unknown_city_is_a_config_error_listing_the_cities():
    with pytest.raises(ConfigError, match="boston.*ATX \\(austin\\).*WDC \\(washington-dc\\)"):
        av2_city_code("boston")
