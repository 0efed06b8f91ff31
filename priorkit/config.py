"""Run configuration: frozen dataclasses loaded from one TOML file.

Every stage (plan, fetch, extract, align) reads the same :class:`RunConfig`; CLI flags only override it.
Paths in the file are relative to the file. A prior whose section is missing is absent with reason
"not configured". Secrets (the Mapbox token) are never read from the file.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from priorkit.errors import ConfigError

__all__ = [
    "EgoWindow",
    "FramesConfig",
    "SdConfig",
    "HdConfig",
    "HdPerturbation",
    "SatelliteConfig",
    "OutputConfig",
    "CacheConfig",
    "RunConfig",
    "load_config",
]


#: The default longest polyline of a vector prior before resampling, metres (see ``docs/schema.md``:
#: the longest that keeps an 11-point polyline within 0.2 m of its source on the demo map's lane frames and
#: log, under one pixel of 0.3 m; ``benchmarks/bench_polyline_shape.py`` measures it).
DEFAULT_MAX_POLYLINE_LENGTH_M = 5.0


@dataclass(frozen=True)
class EgoWindow:
    """The ego-centric bird's-eye window every prior is cropped to.

    The window spans ``x in [-length_m/2, length_m/2]`` (forward) and ``y in [-width_m/2, width_m/2]``
    (left) in the ego frame. Its raster canvas has ``height_px = length_m / resolution_m`` rows and
    ``width_px = width_m / resolution_m`` columns; forward is up and left is left, so pixel (row r, col c)
    covers the square centred at ``x = length_m/2 - (r + 0.5)·res``, ``y = width_m/2 - (c + 0.5)·res``.
    This is the only place where the window's numbers are spelled.

    ``max_polyline_length_m``: every clipped piece of a vector prior is cut into parts no longer than
    this before it is resampled to ``points_per_polyline`` points, so that a resampled polyline keeps its
    source's shape (``inf``: never cut; one polyline per clipped piece, as in priorkit 0.1).
    """

    length_m: float = 60.0
    width_m: float = 30.0
    resolution_m: float = 0.3
    points_per_polyline: int = 11
    max_polyline_length_m: float = DEFAULT_MAX_POLYLINE_LENGTH_M

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "resolution_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"[window] {name} must be a positive number of metres, got {value!r}")
        for name in ("length_m", "width_m"):
            ratio = getattr(self, name) / self.resolution_m
            if abs(ratio - round(ratio)) > 1e-6:
                raise ConfigError(
                    f"[window] {name} = {getattr(self, name)} is not a whole number of pixels of "
                    f"resolution_m = {self.resolution_m}; choose values whose ratio is an integer"
                )
        m = self.max_polyline_length_m
        if not (isinstance(m, (int, float)) and not isinstance(m, bool) and not math.isnan(m) and m > 0):
            raise ConfigError(
                f"[window] max_polyline_length_m must be a positive number of metres (or inf), got {m!r}"
            )
        if not (isinstance(self.points_per_polyline, int) and self.points_per_polyline >= 2):
            raise ConfigError(
                f"[window] points_per_polyline must be an integer >= 2, got {self.points_per_polyline!r}"
            )

    @property
    def half_length_m(self) -> float:
        """Half the window's extent along ego x (forward), metres."""
        return self.length_m / 2.0

    @property
    def half_width_m(self) -> float:
        """Half the window's extent along ego y (left), metres."""
        return self.width_m / 2.0

    @property
    def half_diagonal_m(self) -> float:
        """Distance from the ego to a window corner, metres: the radius of any window's footprint."""
        return math.hypot(self.half_length_m, self.half_width_m)

    @property
    def height_px(self) -> int:
        """Canvas rows H (along ego x)."""
        return int(round(self.length_m / self.resolution_m))

    @property
    def width_px(self) -> int:
        """Canvas columns W (along ego y)."""
        return int(round(self.width_m / self.resolution_m))

    def corners_ego(self) -> np.ndarray:
        """The window's corners in the ego frame, [4, 2] float64 metres.

        Order: front-left, front-right, rear-right, rear-left (clockwise seen from above).
        """
        hl, hw = self.half_length_m, self.half_width_m
        return np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]], dtype=np.float64)

    def ego_to_pixel(self, xy_ego: np.ndarray) -> np.ndarray:
        """Ego-frame metres [..., 2] (x, y) to OpenCV pixel coordinates [..., 2] (u = col, v = row).

        OpenCV puts pixel centres at integers, so the centre of pixel (r, c) maps to (u, v) = (c, r).
        """
        xy = np.asarray(xy_ego, dtype=np.float64)
        u = (self.half_width_m - xy[..., 1]) / self.resolution_m - 0.5
        v = (self.half_length_m - xy[..., 0]) / self.resolution_m - 0.5
        return np.stack([u, v], axis=-1)

    def pixel_centres_ego(self) -> np.ndarray:
        """Ego-frame centre of every canvas pixel, [H, W, 2] float64 metres (x, y)."""
        r = np.arange(self.height_px, dtype=np.float64)
        c = np.arange(self.width_px, dtype=np.float64)
        x = self.half_length_m - (r + 0.5) * self.resolution_m
        y = self.half_width_m - (c + 0.5) * self.resolution_m
        xx, yy = np.meshgrid(x, y, indexing="ij")
        return np.stack([xx, yy], axis=-1)

    def to_json(self) -> dict[str, Any]:
        """The window as a JSON-able dict (for shard metadata)."""
        return {
            "length_m": self.length_m,
            "width_m": self.width_m,
            "resolution_m": self.resolution_m,
            "points_per_polyline": self.points_per_polyline,
            "max_polyline_length_m": self.max_polyline_length_m if math.isfinite(self.max_polyline_length_m) else None,
            "height_px": self.height_px,
            "width_px": self.width_px,
            "frame": "ego: x forward, y left, z up; canvas row 0 = front, col 0 = left",
        }


FRAME_SOURCES = ("av2", "av2-scenario", "nuscenes", "gps", "lanes")
DEFAULT_RATE_HZ = {"av2": 10.0, "av2-scenario": None, "nuscenes": None, "gps": None, "lanes": None}
#: ``[frames] ego_track`` of ``av2-scenario``: the AV's own track, or the scenario's focal track.
EGO_TRACKS = ("av", "focal")


@dataclass(frozen=True)
class FramesConfig:
    """Where frames come from.

    ``source``: av2 | av2-scenario | nuscenes | gps | lanes. ``logs``: resolved log paths (globs expanded).
    ``rate_hz``: frame rate; None means the source's default (Argoverse 2: 10 Hz; forecasting scenarios:
    every 100 ms timestep; nuScenes: its keyframes; GPS logs: every row). ``city``: Argoverse 2 city code
    where the map archive's name does not give it. ``ego_track``: ``av2-scenario`` frames follow the AV's
    track (``"av"``, ``track_id == "AV"``) or the scenario's focal track (``"focal"``).
    ``lane_spacing_m`` and ``split_*``: the ``lanes`` source (poses sampled along the HD map's lanes,
    split by area); ``nuscenes_version``: the nuScenes tables' version folder.
    """

    source: str = "av2"
    logs: tuple[Path, ...] = ()
    rate_hz: float | None = None
    lane_spacing_m: float = 2.0
    split_tile_m: float = 100.0
    split_val_fraction: float = 0.2
    split_seed: int = 0
    nuscenes_version: str = "v1.0-mini"
    city: str | None = None
    ego_track: str = "av"

    def __post_init__(self) -> None:
        if self.ego_track not in EGO_TRACKS:
            raise ConfigError(f"[frames] ego_track = {self.ego_track!r} is not one of {', '.join(EGO_TRACKS)}")
        if self.source not in FRAME_SOURCES:
            raise ConfigError(
                f"[frames] source = {self.source!r} is not one of {', '.join(FRAME_SOURCES)}"
            )
        if self.rate_hz is not None and not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ConfigError(f"[frames] rate_hz must be positive, got {self.rate_hz!r}")

    @property
    def effective_rate_hz(self) -> float | None:
        """The frame rate in use: ``rate_hz`` or the source's default (None = every pose / keyframe)."""
        return self.rate_hz if self.rate_hz is not None else DEFAULT_RATE_HZ[self.source]


#: Default ``[sd] max_missing_node_fraction``: the most holes per road way-node reference an OSM extract may
#: have (a hole: a node reference inside a way, or in a way with no located node, that the file holds no
#: node for). Complete extracts have none (the Pittsburgh demo: 0 of 108,866; a cut without complete ways,
#: tests/data/kouvola.osm.pbf: 0 holes, its 446 missing references all at ways' ends); losing 2 % of the
#: Pittsburgh nodes at random gives about 0.9 % holes, 20 % gives 9.6 %.
DEFAULT_MAX_MISSING_NODE_FRACTION = 0.01


#: ``[sd] osm_cache`` values; "auto" reads extracts of at least ``OSM_CACHE_AUTO_BYTES`` through the cache.
OSM_CACHE_MODES = ("auto", "always", "never")
OSM_CACHE_AUTO_BYTES = 16 << 20


@dataclass(frozen=True)
class SdConfig:
    """The SD vector and SD raster priors (OpenStreetMap).

    Exactly one of ``osm`` (local ``.osm.pbf`` / ``.osm`` / ``.osm.bz2`` extracts: one path, or a list of
    paths and globs; each log uses the one whose coverage holds all its windows) or ``overpass`` (an
    Overpass API endpoint URL, fetched and cached by ``priorkit fetch``). ``osm_cache``: read an extract
    through the tiled road cache in ``[cache] dir`` (``"always"``), directly (``"never"``), or through the
    cache when it is at least :data:`OSM_CACHE_AUTO_BYTES` large (``"auto"``, the default); the priors are
    the same either way, so it is not part of the config hash. ``line_width_m``: drawn road thickness
    in the SD raster, metres. ``antialias``: draw with anti-aliasing (off by default, so every drawn pixel
    has exactly its class colour). ``max_missing_node_fraction``: refuse an extract with more holes (node
    references inside road ways that the file has no node for) per road way-node reference than this
    (0..1; see :data:`DEFAULT_MAX_MISSING_NODE_FRACTION`). It decides whether a run may start, not what
    its shards hold, so it is not part of the config hash.
    """

    osm: tuple[Path, ...] | None = None
    overpass: str | None = None
    line_width_m: float = 1.5
    antialias: bool = False
    overpass_tile_deg: float = 0.1
    max_missing_node_fraction: float = DEFAULT_MAX_MISSING_NODE_FRACTION
    osm_cache: str = "auto"

    def __post_init__(self) -> None:
        if (self.osm is None) == (self.overpass is None):
            raise ConfigError(
                "[sd] needs exactly one of osm = \"path/to/extract.osm.pbf\" or "
                "overpass = \"https://overpass-api.de/api/interpreter\""
            )
        if isinstance(self.osm, (str, Path)):  # built in code with one path
            object.__setattr__(self, "osm", (Path(self.osm),))
        if self.osm is not None and not self.osm:
            raise ConfigError("[sd] osm must name at least one extract")
        if self.osm_cache not in OSM_CACHE_MODES:
            raise ConfigError(f"[sd] osm_cache must be one of {', '.join(OSM_CACHE_MODES)}, got {self.osm_cache!r}")
        if not self.line_width_m > 0:
            raise ConfigError(f"[sd] line_width_m must be positive, got {self.line_width_m!r}")
        if not self.overpass_tile_deg > 0:
            raise ConfigError(f"[sd] overpass_tile_deg must be positive, got {self.overpass_tile_deg!r}")
        if not 0.0 <= self.max_missing_node_fraction <= 1.0:
            raise ConfigError(
                f"[sd] max_missing_node_fraction must be within [0, 1], got {self.max_missing_node_fraction!r}"
            )


@dataclass(frozen=True)
class HdPerturbation:
    """Seeded rigid perturbation of the HD prior (off unless the section is given).

    Per frame, an offset drawn from N(0, sigma) per axis (metres, metres, radians) is applied to the HD
    prior in the ego frame, and polylines are dropped with probability ``dropout``.
    """

    sigma_x_m: float = 0.0
    sigma_y_m: float = 0.0
    sigma_theta_rad: float = 0.0
    dropout: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("sigma_x_m", "sigma_y_m", "sigma_theta_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"[hd.perturb] {name} must be a number >= 0, got {value!r}")
        if not 0.0 <= self.dropout <= 1.0:
            raise ConfigError(f"[hd.perturb] dropout must be within [0, 1], got {self.dropout!r}")


@dataclass(frozen=True)
class HdConfig:
    """The HD vector prior and the ground truth; for av2 / nuscenes the map comes with the log.

    ``dataroot``: nuScenes dataroot (with ``maps/expansion``); ``corrections``: per nuScenes location a
    [dx_m, dy_m, dtheta_rad] correction of its georeference.
    """

    dataroot: Path | None = None
    perturb: HdPerturbation | None = None
    corrections: dict[str, tuple[float, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from priorkit.geometry.projection import NUSCENES_ORIGINS

        for location, value in self.corrections.items():
            if location not in NUSCENES_ORIGINS:
                raise ConfigError(
                    f"[hd] corrections names unknown nuScenes location {location!r}; known locations: "
                    f"{', '.join(sorted(NUSCENES_ORIGINS))}"
                )
            if len(value) != 3:
                raise ConfigError(f"[hd] corrections.{location} must be [dx_m, dy_m, dtheta_rad], got {list(value)}")


@dataclass(frozen=True)
class SatelliteConfig:
    """The satellite prior: XYZ raster tiles.

    ``tiles``: a preset name (``mapbox-satellite``, ``esri-world-imagery``), an URL template with
    ``{z}``, ``{x}``, ``{y}`` and optional ``{scale}``, ``mbtiles:PATH`` or ``dir:PATH``. The access token
    is read from ``MAPBOX_ACCESS_TOKEN`` or ``--token``, never from this file.

    Fetch-only (not in the config hash): ``timeout_s`` is the total time one request may take (connect,
    headers and body), ``max_tile_bytes`` caps one tile's body (bytes), ``max_wait_s`` caps any single
    wait between attempts (seconds: backoff, or a server's ``Retry-After``; a server asking for longer
    stops the fetch rather than being asked again early), ``refresh_not_found_after_days`` asks again for
    tiles the server answered 404 for that many days ago (None: never; ``fetch --refresh-missing``: now).
    """

    tiles: str = "mapbox-satellite"
    encoding: str = "jpeg"
    jpeg_quality: int = 90
    tile_size_px: int = 512
    requests_per_second: float = 10.0
    max_concurrency: int = 4
    timeout_s: float = 20.0
    max_retries: int = 5
    max_tile_bytes: int = 4 * 1024 * 1024
    max_wait_s: float = 120.0
    refresh_not_found_after_days: float | None = None

    def __post_init__(self) -> None:
        if self.encoding not in ("jpeg", "png"):
            raise ConfigError(f"[satellite] encoding must be \"jpeg\" or \"png\", got {self.encoding!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"[satellite] jpeg_quality must be 1..100, got {self.jpeg_quality!r}")
        if self.tile_size_px not in (256, 512):
            raise ConfigError(f"[satellite] tile_size_px must be 256 or 512, got {self.tile_size_px!r}")
        for name in ("requests_per_second", "timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"[satellite] {name} must be positive, got {getattr(self, name)!r}")
        if self.max_concurrency < 1 or self.max_retries < 0:
            raise ConfigError("[satellite] max_concurrency must be >= 1 and max_retries >= 0")
        if not self.max_tile_bytes >= 1024:
            raise ConfigError(f"[satellite] max_tile_bytes must be at least 1024 (bytes), got {self.max_tile_bytes!r}")
        if not self.max_wait_s >= 0:
            raise ConfigError(f"[satellite] max_wait_s must be >= 0 (seconds), got {self.max_wait_s!r}")
        if self.refresh_not_found_after_days is not None and not self.refresh_not_found_after_days >= 0:
            raise ConfigError(
                "[satellite] refresh_not_found_after_days must be >= 0 (days), got "
                f"{self.refresh_not_found_after_days!r}"
            )


OUTPUT_FORMATS = ("parquet", "mcap")


@dataclass(frozen=True)
class OutputConfig:
    """Shard output: formats written, frames per shard, and (optionally) where: ``dir``, a folder (relative
    to the config file) or a URI (``s3://bucket/prefix``), used when ``--out`` is not given. Where the
    output goes is not part of the config hash: the shards' bytes do not depend on it."""

    format: tuple[str, ...] = ("parquet",)
    frames_per_shard: int = 1000
    dir: str | None = None

    def __post_init__(self) -> None:
        bad = [f for f in self.format if f not in OUTPUT_FORMATS]
        if bad or not self.format:
            raise ConfigError(
                f"[output] format must be a non-empty list of {', '.join(OUTPUT_FORMATS)}, got {list(self.format)}"
            )
        if not (isinstance(self.frames_per_shard, int) and self.frames_per_shard >= 1):
            raise ConfigError(f"[output] frames_per_shard must be an integer >= 1, got {self.frames_per_shard!r}")


@dataclass(frozen=True)
class CacheConfig:
    """The fetch cache (OSM from Overpass, tiles).

    ``dir``: the local folder readers and writers use. ``[cache] dir`` in a config may also be a URI
    (``s3://bucket/cache``): then ``uri`` holds it and ``dir`` is its local mirror (``[cache] local_dir``,
    default under ``~/.cache/priorkit/mirror/``); ``priorkit fetch`` uploads what it adds, and every
    extract worker downloads what it lacks (:class:`priorkit.storage.CacheStore`).
    """

    dir: Path = Path(".priorkit-cache")
    uri: str | None = None

    def store(self) -> "Any":
        """The :class:`priorkit.storage.CacheStore` of this cache (local-only where ``uri`` is None)."""
        from priorkit.storage import CacheStore

        return CacheStore(self.uri, self.dir) if self.uri else CacheStore(None, self.dir)


@dataclass(frozen=True)
class EgoConfig:
    """``[ego]``: the ego state written with every frame of a recorded log (``priorkit.geometry.ego_state``).

    ``future_horizon_s`` / ``future_rate_hz``: the future waypoints (6 at 2 Hz over 3 s, VAD's / nuScenes'
    convention); ``command_threshold_m``: the lateral offset of the last valid waypoint that makes a turn
    command (VAD: 2 m); ``difference_step_s``: the finite-difference step of velocity, acceleration and yaw
    rate (at least the log's median pose spacing is used).
    """

    future_horizon_s: float = 3.0
    future_rate_hz: float = 2.0
    command_threshold_m: float = 2.0
    difference_step_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("future_horizon_s", "future_rate_hz", "command_threshold_m", "difference_step_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"[ego] {name} must be a number > 0, got {value!r}")
        k = self.future_horizon_s * self.future_rate_hz
        if abs(k - round(k)) > 1e-6:
            raise ConfigError(
                f"[ego] future_horizon_s * future_rate_hz must be a whole number of waypoints, got "
                f"{self.future_horizon_s} s x {self.future_rate_hz} Hz = {k:g}"
            )


@dataclass(frozen=True)
class RunConfig:
    """One run: every section of the TOML file. ``path`` is the file it came from (None if built in code)."""

    frames: FramesConfig
    window: EgoWindow = EgoWindow()
    sd: SdConfig | None = None
    hd: HdConfig | None = None
    satellite: SatelliteConfig | None = None
    output: OutputConfig = OutputConfig()
    cache: CacheConfig = CacheConfig()
    ego: EgoConfig = EgoConfig()
    path: Path | None = None
    #: Inputs given as URIs: ``(local copy, URI)`` pairs (logs, OSM extract), copied once into the local
    #: cache when the config loads (:func:`priorkit.storage.localize_input`); not part of the config hash.
    remote_inputs: tuple[tuple[str, str], ...] = ()

    def replace(self, **changes: Any) -> "RunConfig":
        """A copy with some sections replaced (used by CLI overrides)."""
        return dataclasses.replace(self, **changes)

    def config_hash(self) -> str:
        """sha256 (hex) of everything that decides the shards' content.

        Covers the window, frames, priors and output sections, with paths made relative to the config
        file, so that a clean clone elsewhere hashes the same. The output formats, the cache location, the
        config's own path and fetch-only settings (rate limit, retries, timeouts, Overpass tiling) are excluded; no secret
        is ever part of the config. Computed once per config object (every shard's metadata names it).
        """
        memo = self.__dict__.get("_config_hash")
        if memo is not None:
            return memo
        digest = self._config_hash()
        object.__setattr__(self, "_config_hash", digest)  # a frozen dataclass: a memo outside its fields
        return digest

    def _config_hash(self) -> str:
        base = self.path.parent if self.path is not None else Path.cwd()
        payload = {
            name: _canonical(getattr(self, name), base)
            for name in ("window", "frames", "sd", "hd", "satellite", "output")
        }
        # How data is fetched does not change what it is.
        for section, keys in _FETCH_ONLY.items():
            if isinstance(payload.get(section), dict):
                for key in keys:
                    payload[section].pop(key, None)
        if self.ego != EgoConfig():  # the defaults hash as before [ego] existed
            payload["ego"] = _canonical(self.ego, base)
        # ego_track picks the frames of av2-scenario runs only; other sources hash as before it existed.
        if payload["frames"].get("source") != "av2-scenario":
            payload["frames"].pop("ego_track", None)
        # Which files a run writes (Parquet, MCAP) is not what the priors are: a run may add a format.
        payload["output"].pop("format", None)
        sd = payload.get("sd")
        if isinstance(sd, dict) and isinstance(sd.get("osm"), list) and len(sd["osm"]) == 1:
            sd["osm"] = sd["osm"][0]  # one extract hashes as it did when [sd] osm was one path
        payload["output"].pop("dir", None)  # where shards go is not what they are
        sat = payload.get("satellite")
        if isinstance(sat, dict):
            sat["tiles"] = _relative_tiles(sat["tiles"], base)
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


#: Settings that change how data is fetched, not the shards: left out of the config hash.
_FETCH_ONLY = {
    # max_missing_node_fraction: whether a run may start; osm_cache: how the same roads are read
    "sd": ("overpass_tile_deg", "max_missing_node_fraction", "osm_cache"),
    "satellite": (
        "requests_per_second", "max_concurrency", "timeout_s", "max_retries", "max_tile_bytes", "max_wait_s",
        "refresh_not_found_after_days",
    ),
}


def _relative_tiles(tiles: str, base: Path) -> str:
    """An ``mbtiles:`` / ``dir:`` source with its path relative to the config (for the hash)."""
    for prefix in ("mbtiles:", "dir:"):
        if tiles.startswith(prefix):
            return prefix + str(_canonical(Path(tiles[len(prefix):]), base))
    return tiles


def _canonical(value: Any, base: Path) -> Any:
    """JSON-able, location-independent form of a config value."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _canonical(getattr(value, f.name), base) for f in dataclasses.fields(value)}
    if isinstance(value, Path):
        try:
            return value.resolve().relative_to(base.resolve()).as_posix()
        except ValueError:
            return value.as_posix()
    if isinstance(value, (tuple, list)):
        return [_canonical(v, base) for v in value]
    if isinstance(value, dict):
        return {str(k): _canonical(v, base) for k, v in sorted(value.items())}
    return value


# ---------------------------------------------------------------------------------------------- loading

_SECRET_KEYS = ("token", "access_token", "mapbox_token", "api_key", "key")
_SECTIONS: dict[str, type] = {
    "window": EgoWindow,
    "frames": FramesConfig,
    "sd": SdConfig,
    "hd": HdConfig,
    "satellite": SatelliteConfig,
    "output": OutputConfig,
    "cache": CacheConfig,
    "ego": EgoConfig,
}


def load_config(path: str | Path) -> RunConfig:
    """Read a run config from a TOML file; paths inside are resolved relative to the file.

    Raises:
        ConfigError: the file is missing or not TOML, a section or key is unknown, a value has the wrong
            type, a glob in ``[frames] logs`` matches nothing, or a secret is written in the file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist; pass the path of a priorkit TOML config") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from None
    return config_from_dict(raw, path=path)


def config_from_dict(raw: dict[str, Any], path: Path | None = None) -> RunConfig:
    """Build a :class:`RunConfig` from a parsed TOML table (paths relative to ``path``'s folder)."""
    where = str(path) if path is not None else "config"
    base = path.parent.resolve() if path is not None else Path.cwd()
    unknown = sorted(set(raw) - set(_SECTIONS))
    if unknown:
        raise ConfigError(
            f"{where}: unknown section(s) [{'], ['.join(unknown)}]; known: {', '.join(_SECTIONS)}"
        )
    if "frames" not in raw:
        raise ConfigError(f"{where}: the [frames] section is required (source and logs)")
    sections: dict[str, Any] = {}
    remote: list[tuple[str, str]] = []
    for name, cls in _SECTIONS.items():
        if name not in raw:
            continue
        table = raw[name]
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: [{name}] must be a table")
        _reject_secrets(table, name, where)
        if name == "frames":
            table = dict(table)
            table["logs"] = _expand_logs(table.get("logs", []), base, where, remote)
        if name == "sd" and "osm" in table:
            table = dict(table)
            table["osm"] = _expand_osm(table["osm"], base, where, remote)
        if name == "output" and isinstance(table.get("dir"), str) and not _is_uri(table["dir"]):
            table = dict(table)
            table["dir"] = str(Path(table["dir"]) if Path(table["dir"]).is_absolute() else base / table["dir"])
        if name == "cache" and isinstance(table.get("dir"), str) and _is_uri(table["dir"]):
            table = dict(table)  # the cache on an object store, mirrored in a local folder
            table["uri"] = table.pop("dir")
            if "local_dir" in table:
                table["dir"] = table.pop("local_dir")
            else:
                from priorkit.storage import CacheStore

                table["dir"] = str(CacheStore(table["uri"]).local_dir)
        elif name == "cache" and "local_dir" in table:
            raise ConfigError(f"{where}: [cache] local_dir is only for a cache dir given as a URI (s3://...)")
        if name == "satellite" and isinstance(table.get("tiles"), str):
            table = dict(table)
            table["tiles"] = _resolve_local_tiles(table["tiles"], base)
            _check_tile_template(table["tiles"], where)
        sections[name] = _build(cls, table, name, where, base)
    return RunConfig(path=path, remote_inputs=tuple(remote), **sections)


def _is_uri(value: str) -> bool:
    from priorkit.storage import is_uri

    return is_uri(value) and not value.lower().startswith("file://")


def _resolve_local_tiles(tiles: str, base: Path) -> str:
    """Make an ``mbtiles:PATH`` / ``dir:PATH`` tile source's path absolute (relative to the config)."""
    for prefix in ("mbtiles:", "dir:"):
        if tiles.startswith(prefix):
            raw = Path(tiles[len(prefix):])
            return prefix + str(raw if raw.is_absolute() else base / raw)
    return tiles


def _check_tile_template(tiles: str, where: str) -> None:
    """An URL template is checked when the config loads (a literal ``access_token=...`` in it, a missing
    ``{z}``), not first by the shard that needs a tile."""
    if tiles.startswith(("http://", "https://")):
        from priorkit.sources.tiles import parse_tile_source

        try:
            parse_tile_source(tiles)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


def _reject_secrets(table: dict[str, Any], section: str, where: str) -> None:
    for key in table:
        if key.lower() in _SECRET_KEYS:
            raise ConfigError(
                f"{where}: [{section}] {key} looks like a secret; secrets never go in the config file. "
                "Set MAPBOX_ACCESS_TOKEN in the environment or pass --token"
            )


def _expand_logs(entries: Any, base: Path, where: str, remote: list[tuple[str, str]] | None = None) -> list[Path]:
    if isinstance(entries, str):
        entries = [entries]
    if not isinstance(entries, list) or not all(isinstance(e, str) for e in entries):
        raise ConfigError(f"{where}: [frames] logs must be a list of paths or globs")
    paths: list[Path] = []
    for entry in entries:
        if _is_uri(entry):  # a log (file or folder) on an object store: copied once into the local cache
            from priorkit.storage import localize_input

            local = localize_input(entry)
            if remote is not None:
                remote.append((str(local), entry))
            paths.append(local)
            continue
        pattern = entry if Path(entry).is_absolute() else str(base / entry)
        if glob.has_magic(pattern):
            matches = sorted(Path(p) for p in glob.glob(pattern))
            if not matches:
                raise ConfigError(f"{where}: [frames] logs glob {entry!r} matches no file or folder")
            paths.extend(matches)
        else:
            paths.append(Path(pattern))
    return paths


def _expand_osm(entries: Any, base: Path, where: str, remote: list[tuple[str, str]] | None = None) -> list[str]:
    """``[sd] osm``: a path, or a list of paths, globs and URIs (paths relative to ``base``; globs sorted, each
    must match; a URI is copied once into the local cache and its copy used, recorded in ``remote``)."""
    if isinstance(entries, str):
        entries = [entries]
    if not isinstance(entries, list) or not entries or not all(isinstance(e, str) for e in entries):
        raise ConfigError(f"{where}: [sd] osm must be a path or a non-empty list of paths or globs")
    paths: list[str] = []
    for entry in entries:
        if _is_uri(entry):
            from priorkit.storage import localize_input

            local = localize_input(entry)
            if remote is not None:
                remote.append((str(local), entry))
            paths.append(str(local))
            continue
        pattern = entry if Path(entry).is_absolute() else str(base / entry)
        matches = sorted(glob.glob(pattern)) if glob.has_magic(pattern) else [pattern]
        if not matches:
            raise ConfigError(f"{where}: [sd] osm glob {entry!r} matches no extract")
        paths.extend(matches)
    return paths


def _build(cls: type, table: dict[str, Any], section: str, where: str, base: Path) -> Any:
    """Instantiate a frozen dataclass from a TOML table, checking keys and coercing types."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(unknown)} in [{section}]; known: {', '.join(sorted(names))}"
        )
    kwargs = {
        key: _coerce(value, hints[key], f"[{section}] {key}", where, base) for key, value in table.items()
    }
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where}: [{section}]: {exc}") from None
    except ConfigError as exc:
        message = str(exc)
        raise ConfigError(message if message.startswith(where) else f"{where}: {message}") from None


def _coerce(value: Any, hint: Any, key: str, where: str, base: Path) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key, where, base)
    if hint is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"{where}: {key} must be a path string, got {value!r}")
        p = Path(value)
        return p if p.is_absolute() else base / p
    if origin is tuple:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list):
            raise ConfigError(f"{where}: {key} must be a list, got {value!r}")
        return tuple(_coerce(v, args[0], key, where, base) for v in value)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: {key} must be a table, got {value!r}")
        return {str(k): _coerce(v, args[1], f"{key}.{k}", where, base) for k, v in value.items()}
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: {key} must be a table, got {value!r}")
        return _build(hint, value, key.strip("[]").replace("] ", "."), where, base)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: {key} must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {key} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {key} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} must be a string, got {value!r}")
        return value
    return value
