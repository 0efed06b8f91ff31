"""nuScenes: scenes' ego poses from the tables, and a location's map expansion as an :class:`HdMap`.

Tables (``<dataroot>/<version>/*.json``, nuScenes schema): ``scene`` → ``log`` (its ``location``), the
scene's ``sample`` chain (``first_sample_token`` … ``next``), each sample's key-frame ``sample_data`` of
the ``LIDAR_TOP`` sensor (through ``calibrated_sensor`` → ``sensor``), its ``ego_pose`` (``translation``
in the location's map frame, metres; ``rotation`` scalar-first [w, x, y, z]). Timestamps are
microseconds. Frames are the key frames (2 Hz) by default; with a ``rate_hz`` they are picked from every
``LIDAR_TOP`` sample_data of the scene by the design's rule.

The map frame of a location is georeferenced as a transverse Mercator with k = 1 at the location's origin
plus a per-location correction (``[hd] corrections``): :func:`~priorkit.geometry.projection.nuscenes_location_crs`.
The maps' true projection is not published: expect metre-level offsets against OSM (measure them with
``priorkit align``). This adapter has been checked on synthetic files in the documented format only.

Map expansion (``<dataroot>/maps/expansion/<location>.json``): ``node`` (x, y), ``line`` (node_tokens),
``polygon`` (exterior_node_tokens, holes), ``drivable_area`` (polygon_tokens), ``road_segment`` /
``lane`` / ``ped_crossing`` (polygon_token), ``road_divider`` / ``lane_divider`` (line_token),
``arcline_path_3`` (lane centrelines as Dubins-like arcline paths). Definitions (MapTR's): divider =
road_divider and lane_divider lines; ped_crossing = crossing polygons' exterior rings; boundary = the
outline rings of the union of road_segment and lane polygons; lane centrelines = discretised arcline
paths; road centrelines (for ``align``) = road_divider lines.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from priorkit.errors import ConfigError, LogError, MapError
from priorkit.geometry.ego_state import PoseTrack
from priorkit.geometry.projection import NUSCENES_ORIGINS, LogCRS, nuscenes_location_crs
from priorkit.geometry.se2 import yaw_from_quaternion_wxyz
from priorkit.sources.hd_map import HdMap, rings_of
from priorkit.sources.logs import LogFrames, select_frames
from priorkit.sources.pose_checks import check_quaternion_norms, check_time_unit, dedupe_timestamps

__all__ = [
    "read_nuscenes_scenes",
    "read_nuscenes_map",
    "nuscenes_map_path",
    "official_scene_splits",
    "discretise_arcline_path",
    "NUSCENES_ATTRIBUTION",
]

NUSCENES_ATTRIBUTION = "nuScenes data, CC BY-NC-SA 4.0 (Motional)"
_TABLES = ("scene", "sample", "sample_data", "ego_pose", "log")
_LIDAR = "LIDAR_TOP"
_ARC_STEP_M = 0.5
#: Key frames (samples) per second of a nuScenes scene, and how far off it a scene's rate may be before its
#: times are taken to be in another unit than microseconds (a wrong unit is off by 1,000 or more).
KEYFRAME_RATE_HZ = 2.0
_KEYFRAME_RATE_SLACK = 20.0
_POSE_NAMES = ("x_m", "y_m", "qw", "qx", "qy", "qz")


def nuscenes_map_path(dataroot: str | Path, location: str) -> Path:
    """``<dataroot>/maps/expansion/<location>.json``."""
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


def _load_table(folder: Path, name: str, required: bool = True) -> list[dict[str, Any]] | None:
    path = folder / f"{name}.json"
    if not path.is_file():
        if not required:
            return None
        raise LogError(
            f"nuScenes table {path} does not exist; [frames] logs must name a dataroot whose "
            f"{folder.name}/ holds {', '.join(t + '.json' for t in _TABLES)} (and nuscenes_version must match)"
        )
    try:
        data = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise LogError(f"{path} is not valid JSON ({exc}); re-extract the nuScenes tables") from None
    if not isinstance(data, list):
        raise LogError(f"{path}: a nuScenes table is a JSON list of records")
    return data


def _by_token(records: list[dict[str, Any]], path: Path) -> dict[str, dict[str, Any]]:
    try:
        return {r["token"]: r for r in records}
    except (KeyError, TypeError):
        raise LogError(f"{path}: a record has no 'token'") from None


def _ego_poses(sds: list[dict[str, Any]], poses: dict[str, dict[str, Any]], where: str) -> tuple[np.ndarray, np.ndarray]:
    """The ego poses of sample_data records: xy [N, 2] metres in the map frame, rotations [N, 4] (w, x, y, z).

    Raises:
        LogError: a pose is missing or malformed, non-finite, or its rotation is not a unit quaternion.
    """
    try:
        recs = [poses[sd["ego_pose_token"]] for sd in sds]
        xy = np.array([p["translation"][:2] for p in recs], dtype=np.float64).reshape(-1, 2)
        q = np.array([p["rotation"] for p in recs], dtype=np.float64).reshape(-1, 4)
    except (KeyError, TypeError, ValueError, IndexError):
        raise LogError(f"{where}: an ego_pose is missing from ego_pose.json or lacks translation / rotation") from None
    if not (np.isfinite(xy).all() and np.isfinite(q).all()):
        raise LogError(f"{where}: an ego_pose has a non-finite translation or rotation")
    check_quaternion_norms(
        q, f"{where}, ego_pose.json", lambda i: f"ego_pose {recs[i].get('token')}",
        timestamps=np.array([int(r.get("timestamp", -1)) for r in recs], dtype=np.int64),
    )
    return xy, q


def official_scene_splits(version: str) -> dict[str, str] | None:
    """Scene name → "train" / "val" / "test" from nuscenes-devkit's official lists, or None without it."""
    try:
        from nuscenes.utils.splits import create_splits_scenes  # type: ignore[import-not-found]
    except ImportError:
        return None
    lists = create_splits_scenes()
    if "mini" in version:
        names = {"mini_train": "train", "mini_val": "val"}
    else:
        names = {"train": "train", "val": "val", "test": "test"}
    out: dict[str, str] = {}
    for key, split in names.items():
        for scene in lists.get(key, []):
            out[scene] = split
    return out


def read_nuscenes_scenes(
    dataroot: str | Path,
    version: str = "v1.0-mini",
    rate_hz: float | None = None,
    corrections: dict[str, tuple[float, ...]] | None = None,
) -> list[LogFrames]:
    """One :class:`LogFrames` per scene (``log_id`` = the scene's name), key frames unless ``rate_hz``.

    Each scene's CRS is its location's (``nuscenes:<location>``, with ``corrections[location]`` if any);
    ``map_path`` is the location's map expansion; ``split`` the official one where nuscenes-devkit is
    installed, else None.

    Raises:
        LogError: a table is missing or malformed (naming the file and record).
        ConfigError: a scene's location is not a known nuScenes location (the message lists them).
    """
    dataroot = Path(dataroot)
    folder = dataroot / version
    if dataroot.is_file():
        raise LogError(f"{dataroot} is a file, not a nuScenes dataroot; set [frames] logs to the folder that holds "
                       f"{version}/ and maps/")
    if not folder.is_dir():
        raise LogError(
            f"nuScenes tables folder {folder} does not exist; set [frames] logs to the dataroot and "
            f"nuscenes_version to the folder inside it (e.g. v1.0-mini)"
        )
    t = {name: _load_table(folder, name) for name in _TABLES}
    sensors = _load_table(folder, "sensor", required=False)
    calibrated = _load_table(folder, "calibrated_sensor", required=False)
    samples = _by_token(t["sample"], folder / "sample.json")
    poses = _by_token(t["ego_pose"], folder / "ego_pose.json")
    logs = _by_token(t["log"], folder / "log.json")
    lidar_calib: set[str] | None = None
    if sensors is not None and calibrated is not None:
        lidar_sensor = {s.get("token") for s in sensors if s.get("channel") == _LIDAR}
        lidar_calib = {c.get("token") for c in calibrated if c.get("sensor_token") in lidar_sensor}
    # sample_data of the lidar (all of them when the sensor tables are missing), per sample and per scene.
    key_sd: dict[str, dict[str, Any]] = {}
    sweeps_by_sample: dict[str, list[dict[str, Any]]] = {}
    for i, sd in enumerate(t["sample_data"]):
        try:
            if lidar_calib is not None and sd["calibrated_sensor_token"] not in lidar_calib:
                continue
            if sd["is_key_frame"] and sd["sample_token"] not in key_sd:
                key_sd[sd["sample_token"]] = sd
            sweeps_by_sample.setdefault(sd["sample_token"], []).append(sd)
        except (KeyError, TypeError):
            raise LogError(f"{folder / 'sample_data.json'}: record {i} lacks sample_token / is_key_frame / calibrated_sensor_token") from None
    splits = official_scene_splits(version)
    corrections = corrections or {}
    out: list[LogFrames] = []
    for scene in t["scene"]:
        name = scene.get("name", scene.get("token"))
        where = f"{folder / 'scene.json'}: scene {name}"
        log = logs.get(scene.get("log_token"))
        if log is None or "location" not in log:
            raise LogError(f"{where}: its log_token names no log with a location in log.json")
        location = log["location"]
        if location not in NUSCENES_ORIGINS:
            raise ConfigError(
                f"{where}: unknown nuScenes location {location!r}; known locations: {', '.join(sorted(NUSCENES_ORIGINS))}"
            )
        crs = nuscenes_location_crs(location, tuple(corrections.get(location, (0.0, 0.0, 0.0))))
        chain: list[str] = []
        tok = scene.get("first_sample_token")
        while tok:
            if tok not in samples:
                raise LogError(f"{where}: sample {tok} is missing from sample.json")
            chain.append(tok)
            tok = samples[tok].get("next") or None
            if len(chain) > 100_000:
                raise LogError(f"{where}: its sample chain does not end (a 'next' loop)")
        try:
            sample_us = np.sort(np.array([float(samples[s]["timestamp"]) for s in chain], dtype=np.float64))
        except (KeyError, TypeError, ValueError):
            raise LogError(f"{where}: a sample of its chain has no numeric timestamp in sample.json") from None
        check_time_unit(
            sample_us, f"{where}, sample.json", declared="microseconds", nominal_rate_hz=KEYFRAME_RATE_HZ,
            max_rate_hz=KEYFRAME_RATE_HZ * _KEYFRAME_RATE_SLACK, min_rate_hz=KEYFRAME_RATE_HZ / _KEYFRAME_RATE_SLACK,
            frame_rate_hz=rate_hz,
        )
        # the full-rate track: every LIDAR_TOP sample_data of the scene (key frames and sweeps)
        all_sd = sorted((sd for s in chain for sd in sweeps_by_sample.get(s, [])), key=lambda r: int(r["timestamp"]))
        sd_ts = np.array([int(r["timestamp"]) * 1000 for r in all_sd], dtype=np.int64)
        xyz_all, q_all = _ego_poses(all_sd, poses, where)
        keep = dedupe_timestamps(
            sd_ts, np.hstack([xyz_all, q_all]), _POSE_NAMES, f"{where}, sample_data.json",
            lambda i: f"sample_data {all_sd[i].get('token')}",
        )
        track = PoseTrack(
            sd_ts[keep], xyz_all[keep, 0].copy(), xyz_all[keep, 1].copy(),
            yaw_from_quaternion_wxyz(q_all[keep, 0], q_all[keep, 1], q_all[keep, 2], q_all[keep, 3]),
        ) if len(keep) else None  # no LIDAR_TOP sample_data: the key-frame check below names it
        if rate_hz is None:
            sds = []
            for s in chain:
                if s not in key_sd:
                    raise LogError(f"{where}: sample {s} has no {_LIDAR} key-frame sample_data")
                sds.append(key_sd[s])
            ts = np.array([int(samples[s]["timestamp"]) * 1000 for s in chain], dtype=np.int64)
            order = np.argsort(ts, kind="stable")
            xyz, q = _ego_poses([sds[i] for i in order], poses, where)
            keep = dedupe_timestamps(
                ts[order], np.hstack([xyz, q]), _POSE_NAMES, f"{where}, sample.json",
                lambda i: f"sample {chain[int(order[i])]}",
            )
            ts, xyz, q = ts[order][keep], xyz[keep], q[keep]
            sds = [sds[int(order[i])] for i in keep]
            frame_index = np.arange(len(sds), dtype=np.int64)
        else:
            frame_index, ts, pick = select_frames(sd_ts[keep], rate_hz)
            rows = keep[pick]
            sds = [all_sd[i] for i in rows]
            xyz, q = xyz_all[rows], q_all[rows]
        yaw = yaw_from_quaternion_wxyz(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
        lon, lat = crs.to_lonlat(xyz[:, 0], xyz[:, 1])
        split = None if splits is None else splits.get(name)
        map_path = nuscenes_map_path(dataroot, location)
        out.append(
            LogFrames(
                log_id=str(name),
                source_path=folder,
                crs=crs,
                frame_index=np.asarray(frame_index, dtype=np.int64),
                timestamp_ns=np.asarray(ts, dtype=np.int64),
                x_m=xyz[:, 0].copy(),
                y_m=xyz[:, 1].copy(),
                yaw_rad=np.asarray(yaw, dtype=np.float64),
                lon_deg=np.asarray(lon, dtype=np.float64),
                lat_deg=np.asarray(lat, dtype=np.float64),
                split=np.array([split] * len(sds), dtype=object),
                frame_source="log",
                map_path=map_path if map_path.is_file() else None,
                track=track,
                sample_token=np.array(
                    [sd.get("sample_token") if sd.get("is_key_frame") else None for sd in sds], dtype=object
                ),
            )
        )
    return out


# ---------------------------------------------------------------------------------------------- map


def discretise_arcline_path(path: dict[str, Any], step_m: float = _ARC_STEP_M) -> np.ndarray:
    """Points [n, 2] along one arcline path (``start_pose`` [x, y, yaw], ``shape`` of L/S/R per segment,
    ``radius``, ``segment_length``), every ``step_m`` metres and at its end.
    """
    x, y, th = (float(v) for v in path["start_pose"][:3])
    radius = float(path["radius"])
    pts = [(x, y)]
    for ch, length in zip(str(path["shape"]), path["segment_length"]):
        length = float(length)
        if length <= 0:
            continue
        k = 0.0 if ch == "S" else (1.0 / radius if ch == "L" else -1.0 / radius)
        n = max(1, int(math.ceil(length / step_m)))
        s = np.linspace(0.0, length, n + 1)[1:]
        if k == 0.0:
            px = x + s * math.cos(th)
            py = y + s * math.sin(th)
            th_end = th
        else:
            ths = th + k * s
            px = x + (np.sin(ths) - math.sin(th)) / k
            py = y - (np.cos(ths) - math.cos(th)) / k
            th_end = th + k * length
        pts.extend(zip(px.tolist(), py.tolist()))
        x, y, th = float(px[-1]), float(py[-1]), th_end
    return np.asarray(pts, dtype=np.float64)


def read_nuscenes_map(path: str | Path, location: str, crs: LogCRS) -> HdMap:
    """Read and index one location's map expansion (its map frame is the log CRS ``crs``).

    Raises:
        MapError: missing file, invalid JSON, or a malformed element (naming the file and the element).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise MapError(f"nuScenes map expansion {path} does not exist; install the map expansion (v1.3) under <dataroot>/maps/expansion") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MapError(f"{path} is not valid JSON ({exc}); re-download the nuScenes map expansion") from None
    if not isinstance(data, dict):
        raise MapError(f"{path}: a nuScenes map expansion is a JSON object of layers")
    for layer in ("node", "line", "polygon", "drivable_area", "road_segment", "lane", "ped_crossing"):
        if not isinstance(data.get(layer), list):
            raise MapError(f"{path}: layer {layer!r} is missing; is this a nuScenes map expansion (v1.3)?")

    def records(layer: str) -> list[dict[str, Any]]:
        recs = data.get(layer, [])
        if not isinstance(recs, list):
            raise MapError(f"{path}: layer {layer!r} must be a list of records")
        return recs

    try:
        nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in records("node")}
    except (KeyError, TypeError, ValueError):
        raise MapError(f"{path}: a node lacks token, x or y") from None

    def coords_of(tokens: Any, where: str) -> np.ndarray:
        try:
            return np.array([nodes[t] for t in tokens], dtype=np.float64).reshape(-1, 2)
        except KeyError as exc:
            raise MapError(f"{path}: {where} refers to node {exc.args[0]} that the node layer lacks") from None
        except TypeError:
            raise MapError(f"{path}: {where} has no list of node tokens") from None

    lines: dict[str, dict[str, Any]] = {}
    for i, rec in enumerate(records("line")):
        if not isinstance(rec, dict) or "token" not in rec:
            raise MapError(f"{path}: line[{i}] has no token")
        lines[rec["token"]] = rec
    polygons: dict[str, dict[str, Any]] = {}
    for i, rec in enumerate(records("polygon")):
        if not isinstance(rec, dict) or "token" not in rec:
            raise MapError(f"{path}: polygon[{i}] has no token")
        polygons[rec["token"]] = rec
    poly_cache: dict[str, Any] = {}

    def polygon(token: Any, where: str) -> Any:
        if token in poly_cache:
            return poly_cache[token]
        rec = polygons.get(token)
        if rec is None:
            raise MapError(f"{path}: {where} refers to polygon {token} that the polygon layer lacks")
        ext = coords_of(rec.get("exterior_node_tokens"), f"polygon {token}")
        if ext.shape[0] < 3:
            raise MapError(f"{path}: polygon {token} ({where}) has fewer than 3 nodes")
        holes = []
        for h in rec.get("holes", []) or []:
            hole = coords_of(h.get("node_tokens") if isinstance(h, dict) else None, f"polygon {token} hole")
            if hole.shape[0] >= 3:
                holes.append(hole)
        geom = shapely.Polygon(ext, holes)
        if not geom.is_valid:
            geom = shapely.make_valid(geom)
        poly_cache[token] = geom
        return geom

    def line(token: Any, where: str) -> np.ndarray:
        rec = lines.get(token)
        if rec is None:
            raise MapError(f"{path}: {where} refers to line {token} that the line layer lacks")
        return coords_of(rec.get("node_tokens"), f"line {token} ({where})")

    def field(rec: Any, key: str, layer: str, i: int) -> Any:
        if not isinstance(rec, dict) or key not in rec:
            raise MapError(f"{path}: {layer}[{i}] ({rec.get('token') if isinstance(rec, dict) else rec!r}) has no {key!r}")
        return rec[key]

    road_polys = [polygon(field(r, "polygon_token", "road_segment", i), f"road_segment {r.get('token')}") for i, r in enumerate(records("road_segment"))]
    lane_polys = [polygon(field(r, "polygon_token", "lane", i), f"lane {r.get('token')}") for i, r in enumerate(records("lane"))]
    boundaries = rings_of(shapely.union_all(road_polys + lane_polys)) if (road_polys or lane_polys) else []
    crossings = []
    for i, r in enumerate(records("ped_crossing")):
        g = polygon(field(r, "polygon_token", "ped_crossing", i), f"ped_crossing {r.get('token')}")
        for part in shapely.get_parts(g):
            if part.geom_type == "Polygon":
                crossings.append(shapely.get_coordinates(part.exterior))
    dividers = []
    road_dividers = []
    for layer in ("road_divider", "lane_divider"):
        for i, r in enumerate(records(layer)):
            a = line(field(r, "line_token", layer, i), f"{layer} {r.get('token')}")
            if a.shape[0] >= 2:
                dividers.append(a)
                if layer == "road_divider":
                    road_dividers.append(a)
    drivable_polys = []
    for i, r in enumerate(records("drivable_area")):
        for tok in field(r, "polygon_tokens", "drivable_area", i) or []:
            drivable_polys.append(polygon(tok, f"drivable_area {r.get('token')}"))
    drivable = shapely.union_all(drivable_polys + road_polys + lane_polys)
    arclines = data.get("arcline_path_3", {}) or {}
    if not isinstance(arclines, dict):
        raise MapError(f"{path}: arcline_path_3 must map lane tokens to lists of arcline paths")
    lanes, ids = [], []
    for token, paths in arclines.items():
        try:
            pts = [discretise_arcline_path(p) for p in paths]
        except (KeyError, TypeError, ValueError, ZeroDivisionError):
            raise MapError(f"{path}: arcline_path_3[{token}] has a path without start_pose, shape, radius or segment_length") from None
        if not pts:
            continue
        centre = np.concatenate([pts[0]] + [p[1:] for p in pts[1:]])
        lanes.append(centre)
        ids.append(token)
    return HdMap.from_layers(
        dataset="nuscenes",
        name=location,
        source_path=path,
        crs=crs,
        dividers=dividers,
        ped_crossings=crossings,
        boundaries=boundaries,
        lanes=lanes,
        lane_two_way=[False] * len(lanes),
        lane_ids=ids,
        roads=road_dividers,
        drivable=drivable,
        attribution=(NUSCENES_ATTRIBUTION,),
        stats={"location": location, "version": data.get("version")},
    )
