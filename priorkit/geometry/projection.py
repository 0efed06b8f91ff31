"""The per-log metric CRS: every prior is brought into it before cropping.

A :class:`LogCRS` is a projected CRS (UTM, transverse Mercator, ...) plus a rigid placement of the log's
own frame in it: ``projected = origin + R(rotation) · log``. Argoverse 2 city frames are the city's UTM
zone minus the UTM of the city origin (rotation 0); nuScenes map frames are a transverse Mercator with
k = 1 at the location's origin plus a per-location correction; GPS logs get a transverse Mercator centred
on their first fix. Never crop in Web Mercator metres.

Pure computation (pyproj), no I/O.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyproj

from priorkit.errors import ConfigError

__all__ = [
    "LogCRS",
    "AV2_CITY_ORIGINS",
    "AV2_CITY_NAMES",
    "av2_city_code",
    "NUSCENES_ORIGINS",
    "av2_city_crs",
    "transverse_mercator_crs",
    "nuscenes_location_crs",
    "utm_epsg",
]

#: Argoverse 2 city origins (lat, lon) and UTM zones, from av2-api ``src/av2/geometry/utm.py`` (av2 0.3.6:
#: ``CITY_ORIGIN_LATLONG_DICT`` and ``UTM_ZONE_MAP``; pinned against the installed package by
#: tests/geometry/test_av2_cities.py). Earlier priorkit WDC's longitude read -77.0355764, 6.2 m west of
#: the package's origin.
AV2_CITY_ORIGINS: dict[str, tuple[float, float, int]] = {
    "ATX": (30.27464237939507, -97.7404457407424, 14),
    "DTW": (42.29993066912924, -83.17555750783717, 17),
    "MIA": (25.77452579915163, -80.19656914449405, 17),
    "PAO": (37.416065, -122.13571963362166, 10),
    "PIT": (40.44177902989321, -80.01294377242584, 17),
    "WDC": (38.889377, -77.0355047439081, 18),
}

#: The city names that Argoverse 2 motion-forecasting scenarios carry (their ``city`` column) and the map
#: archives' city codes.
AV2_CITY_NAMES: dict[str, str] = {
    "austin": "ATX",
    "dearborn": "DTW",
    "miami": "MIA",
    "palo-alto": "PAO",
    "pittsburgh": "PIT",
    "washington-dc": "WDC",
}


def av2_city_code(city: str) -> str:
    """An Argoverse 2 city code (``"PIT"``) from a code in any case or a scenario's city name (``"palo-alto"``).

    Raises:
        ConfigError: the name is none of the six cities (the message lists them).
    """
    key = str(city).strip()
    if key.upper() in AV2_CITY_ORIGINS:
        return key.upper()
    code = AV2_CITY_NAMES.get(key.lower().replace("_", "-").replace(" ", "-"))
    if code is None:
        raise ConfigError(
            f"unknown Argoverse 2 city {city!r}; known cities: "
            + ", ".join(f"{c} ({n})" for n, c in sorted(AV2_CITY_NAMES.items(), key=lambda kv: kv[1]))
        )
    return code


#: nuScenes map origins (lat, lon), from nuscenes-devkit ``export_poses.py`` REFERENCE_COORDINATES.
NUSCENES_ORIGINS: dict[str, tuple[float, float]] = {
    "boston-seaport": (42.336849169438615, -71.05785369873047),
    "singapore-onenorth": (1.2882100868743724, 103.78475189208984),
    "singapore-hollandvillage": (1.2993652317780957, 103.78217697143555),
    "singapore-queenstown": (1.2782562240223188, 103.76741409301758),
}


#: The PROJ strings :func:`transverse_mercator_crs` writes: a transverse Mercator on the WGS84 ellipsoid,
#: metres, no datum shift. Their operation from WGS84 degrees is exactly the pipeline ``unitconvert
#: deg->rad, tmerc`` (what ``Transformer.from_crs`` resolves them to, in 10-30 ms of operation search a
#: CRS; ``from_pipeline`` builds it in 0.1 ms). Every GPS log has its own such CRS, so this is a per-log cost.
_TMERC_RE = re.compile(
    r"^\+proj=tmerc \+lat_0=(?P<lat>[-+0-9.e]+) \+lon_0=(?P<lon>[-+0-9.e]+) \+k=1 \+x_0=0 \+y_0=0 "
    r"\+ellps=WGS84 \+units=m \+no_defs \+type=crs$"
)


def _tmerc_step(crs: str) -> str | None:
    m = _TMERC_RE.match(crs)
    return None if m is None else f"+proj=tmerc +lat_0={m['lat']} +lon_0={m['lon']} +k=1 +x_0=0 +y_0=0 +ellps=WGS84"


@functools.lru_cache(maxsize=256)
def _to_projected(crs: str) -> pyproj.Transformer:
    step = _tmerc_step(crs)
    if step is not None:
        return pyproj.Transformer.from_pipeline(f"+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step {step}")
    return pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)


@functools.lru_cache(maxsize=256)
def _to_lonlat(crs: str) -> pyproj.Transformer:
    step = _tmerc_step(crs)
    if step is not None:
        return pyproj.Transformer.from_pipeline(
            f"+proj=pipeline +step +inv {step} +step +proj=unitconvert +xy_in=rad +xy_out=deg"
        )
    return pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)


@functools.lru_cache(maxsize=256)
def _proj(crs: str) -> pyproj.Proj:
    return pyproj.Proj(crs)


@dataclass(frozen=True)
class LogCRS:
    """A log's metric frame: ``projected = (origin_x_m, origin_y_m) + R(rotation_rad) · log``.

    ``crs`` is any projected CRS pyproj understands (``"EPSG:32617"``, a PROJ string). ``name`` says
    where it came from (``"av2:PIT"``, ``"tmerc@first-fix"``, ``"nuscenes:boston-seaport"``).
    """

    name: str
    crs: str
    origin_x_m: float = 0.0
    origin_y_m: float = 0.0
    rotation_rad: float = 0.0

    def to_metric(self, lon_deg: np.ndarray, lat_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 degrees (arrays of one shape) to log-frame metres (x, y)."""
        px, py = _to_projected(self.crs).transform(np.asarray(lon_deg, float), np.asarray(lat_deg, float))
        dx = np.asarray(px) - self.origin_x_m
        dy = np.asarray(py) - self.origin_y_m
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        return c * dx + s * dy, -s * dx + c * dy

    def to_lonlat(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Log-frame metres (arrays of one shape) to WGS84 (lon, lat) degrees."""
        x, y = np.asarray(x_m, float), np.asarray(y_m, float)
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        px = self.origin_x_m + c * x - s * y
        py = self.origin_y_m + s * x + c * y
        lon, lat = _to_lonlat(self.crs).transform(px, py)
        return np.asarray(lon), np.asarray(lat)

    def meridian_convergence_rad(self, lon_deg: np.ndarray, lat_deg: np.ndarray) -> np.ndarray:
        """PROJ's meridian convergence at points, radians (true north is at grid azimuth ``-gamma``).

        Positive east of a transverse Mercator's central meridian in the northern hemisphere.
        """
        factors = _proj(self.crs).get_factors(np.asarray(lon_deg, float), np.asarray(lat_deg, float))
        return np.radians(np.asarray(factors.meridian_convergence, dtype=np.float64))

    def heading_to_yaw(self, heading_deg: np.ndarray, lon_deg: np.ndarray, lat_deg: np.ndarray) -> np.ndarray:
        """Compass heading (degrees clockwise from true north) to yaw in this frame (radians CCW from +x).

        ``yaw = pi/2 - (heading - gamma) - rotation``: the heading's grid azimuth is the true azimuth
        minus the meridian convergence gamma; yaw counts counter-clockwise from grid east.
        """
        gamma = self.meridian_convergence_rad(lon_deg, lat_deg)
        yaw = np.pi / 2.0 - (np.radians(np.asarray(heading_deg, float)) - gamma) - self.rotation_rad
        return (yaw + np.pi) % (2.0 * np.pi) - np.pi

    def to_json(self) -> dict[str, Any]:
        """JSON-able description (for shard metadata), including the WKT-free PROJ definition."""
        return {
            "name": self.name,
            "crs": self.crs,
            "origin_x_m": self.origin_x_m,
            "origin_y_m": self.origin_y_m,
            "rotation_rad": self.rotation_rad,
            "definition": "projected = origin + R(rotation_rad) * log_frame",
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "LogCRS":
        """Inverse of :meth:`to_json`."""
        return cls(
            name=data["name"],
            crs=data["crs"],
            origin_x_m=float(data["origin_x_m"]),
            origin_y_m=float(data["origin_y_m"]),
            rotation_rad=float(data["rotation_rad"]),
        )


def utm_epsg(zone: int, north: bool = True) -> str:
    """EPSG code of a WGS84 UTM zone, e.g. ``utm_epsg(17) == "EPSG:32617"``."""
    if not 1 <= zone <= 60:
        raise ValueError(f"UTM zone must be 1..60, got {zone}")
    return f"EPSG:{(32600 if north else 32700) + zone}"


def av2_city_crs(city: str) -> LogCRS:
    """The Argoverse 2 city frame: UTM of the city's zone minus the UTM of the city origin.

    ``city``: a code (``"PIT"``, any case) or a scenario's city name (``"pittsburgh"``). Cached per city.
    """
    return _av2_city_crs(av2_city_code(city))


@functools.lru_cache(maxsize=16)
def _av2_city_crs(key: str) -> LogCRS:
    lat, lon, zone = AV2_CITY_ORIGINS[key]
    crs = utm_epsg(zone, north=lat >= 0)
    ox, oy = _to_projected(crs).transform(lon, lat)
    return LogCRS(name=f"av2:{key}", crs=crs, origin_x_m=float(ox), origin_y_m=float(oy))


def transverse_mercator_crs(lat0_deg: float, lon0_deg: float, name: str = "tmerc") -> LogCRS:
    """A transverse Mercator (WGS84, k = 1) centred on (lat0, lon0): the frame for plain GPS logs."""
    crs = (
        f"+proj=tmerc +lat_0={lat0_deg!r} +lon_0={lon0_deg!r} +k=1 +x_0=0 +y_0=0 "
        "+ellps=WGS84 +units=m +no_defs +type=crs"
    )
    return LogCRS(name=name, crs=crs)


def nuscenes_location_crs(location: str, correction: tuple[float, ...] = (0.0, 0.0, 0.0)) -> LogCRS:
    """A nuScenes location's map frame: transverse Mercator with k = 1 at its origin, then a correction.

    ``correction`` = (dx_m, dy_m, dtheta_rad) places the map frame in that transverse Mercator:
    ``tmerc = (dx, dy) + R(dtheta) · map``. The maps' true projection is not published, so expect
    metre-level offsets against OSM without a measured correction (see ``priorkit align``).
    """
    if location not in NUSCENES_ORIGINS:
        raise ConfigError(
            f"unknown nuScenes location {location!r}; known locations: {', '.join(sorted(NUSCENES_ORIGINS))}"
        )
    if len(correction) != 3:
        raise ConfigError(f"nuScenes correction for {location} must be [dx_m, dy_m, dtheta_rad], got {correction}")
    lat, lon = NUSCENES_ORIGINS[location]
    base = transverse_mercator_crs(lat, lon)
    return LogCRS(
        name=f"nuscenes:{location}",
        crs=base.crs,
        origin_x_m=float(correction[0]),
        origin_y_m=float(correction[1]),
        rotation_rad=float(correction[2]),
    )
