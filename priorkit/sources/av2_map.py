"""Argoverse 2 log map archives (``map/log_map_archive_*.json``) read once into an :class:`HdMap`.

The archive holds ``lane_segments`` (left / right lane boundaries with their paint ``*_lane_mark_type``,
successors, neighbours, ``is_intersection``, ``lane_type``), ``pedestrian_crossings`` (two edges each)
and ``drivable_areas`` (``area_boundary`` polygons), all in the city frame, which is the log's CRS.

Definitions (see docs/hd_map.md):

- boundary (class 2, and the HD prior): the outline rings (exterior and holes) of the union of all
  drivable-area polygons;
- divider (class 0): the lane-segment boundaries whose mark type is not ``NONE``; a boundary shared by two
  lane segments (neighbours in either direction) is kept once; pieces that meet end to end, where the lane
  of one is a successor of the lane of the other and no third painted piece meets there, are merged into
  one polyline;
- ped_crossing (class 1): each crossing's polygon ring ``edge1 + reversed(edge2)``, closed;
- lane centrelines: the mean of the left and right boundaries resampled to one point per metre, in the
  direction of travel (Argoverse 2 lane segments are one-way);
- road centrelines (for ``align``): for each non-intersection same-direction run of neighbouring vehicle
  or bus lanes, its left edge when an opposing lane's left boundary runs along it (kept once), otherwise
  (a one-way road) the midline between its left and right edges.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from priorkit.errors import MapError
from priorkit.geometry.projection import LogCRS
from priorkit.sources.av2 import AV2_ATTRIBUTION
from priorkit.sources.hd_map import HdMap, rings_of

__all__ = ["read_av2_map", "parse_av2_map"]

_KEY_DECIMALS = 2  # boundaries / endpoints equal to the centimetre are the same
_OPPOSING_TOL_M = 0.5  # an opposing lane's left boundary this close runs along ours


def _xy(points: Any, path: Path, what: str) -> np.ndarray:
    try:
        arr = np.array([(p["x"], p["y"]) for p in points], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise MapError(f"{path}: {what} is not a list of {{x, y, z}} points; the map archive is malformed") from None
    if arr.ndim != 2 or arr.shape[0] < 2 or not np.isfinite(arr).all():
        raise MapError(f"{path}: {what} needs at least two finite points; the map archive is malformed")
    return arr


def _key(a: np.ndarray) -> bytes:
    r = np.round(a, _KEY_DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0
    f, b = r.tobytes(), r[::-1].tobytes()
    return min(f, b)


def _pt_key(p: np.ndarray) -> tuple[float, float]:
    r = np.round(p, _KEY_DECIMALS) + 0.0
    return (float(r[0]), float(r[1]))


def _resample(a: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(a, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return np.repeat(a[:1], n, axis=0)
    t = np.linspace(0.0, cum[-1], n)
    return np.column_stack([np.interp(t, cum, a[:, 0]), np.interp(t, cum, a[:, 1])])


def _length(a: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(a, axis=0), axis=1).sum())


def read_av2_map(path: str | Path, crs: LogCRS) -> HdMap:
    """Read and index one Argoverse 2 log map archive (its city frame is the log CRS ``crs``).

    Raises:
        MapError: the file is missing, not JSON, or an element is malformed (naming the file and element).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise MapError(f"Argoverse 2 map archive {path} does not exist; is the log's map/ folder complete?") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MapError(f"{path} is not valid JSON ({exc}); re-download the log's map archive") from None
    return parse_av2_map(data, path, crs)


def parse_av2_map(data: Any, path: Path, crs: LogCRS) -> HdMap:
    """Build the :class:`HdMap` of a parsed map archive (``path`` only names it in errors)."""
    if not isinstance(data, dict):
        raise MapError(f"{path}: an Argoverse 2 map archive is a JSON object with lane_segments, drivable_areas")
    for key in ("lane_segments", "drivable_areas"):
        if not isinstance(data.get(key), dict):
            raise MapError(f"{path}: no {key!r} table; this is not an Argoverse 2 log map archive")
    crossings_raw = data.get("pedestrian_crossings", {})
    if not isinstance(crossings_raw, dict):
        raise MapError(f"{path}: 'pedestrian_crossings' must be a table of crossings")

    # ---- lane segments
    lanes: dict[int, dict[str, Any]] = {}
    for key, seg in data["lane_segments"].items():
        where = f"lane_segments[{key}]"
        try:
            lid = int(seg["id"])
            lanes[lid] = {
                "left": _xy(seg["left_lane_boundary"], path, f"{where}.left_lane_boundary"),
                "right": _xy(seg["right_lane_boundary"], path, f"{where}.right_lane_boundary"),
                "left_mark": str(seg["left_lane_mark_type"]),
                "right_mark": str(seg["right_lane_mark_type"]),
                "successors": [int(s) for s in (seg.get("successors") or [])],
                "predecessors": [int(s) for s in (seg.get("predecessors") or [])],
                "left_neighbor": seg.get("left_neighbor_id"),
                "right_neighbor": seg.get("right_neighbor_id"),
                "is_intersection": bool(seg.get("is_intersection", False)),
                "lane_type": str(seg.get("lane_type", "VEHICLE")),
            }
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, MapError):
                raise
            raise MapError(f"{path}: {where} lacks or mistypes {exc}; an Argoverse 2 lane segment has id, "
                           "left/right_lane_boundary and left/right_lane_mark_type") from None

    # ---- drivable areas → boundaries
    polys = []
    for key, area in data["drivable_areas"].items():
        where = f"drivable_areas[{key}]"
        if not isinstance(area, dict) or "area_boundary" not in area:
            raise MapError(f"{path}: {where} has no area_boundary")
        ring = _xy(area["area_boundary"], path, f"{where}.area_boundary")
        if ring.shape[0] < 3:
            raise MapError(f"{path}: {where}.area_boundary has fewer than 3 points")
        poly = shapely.Polygon(ring)
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        polys.append(poly)
    drivable = shapely.union_all(polys) if polys else shapely.Polygon()
    boundaries = rings_of(drivable)

    # ---- pedestrian crossings
    crossings = []
    for key, xing in crossings_raw.items():
        where = f"pedestrian_crossings[{key}]"
        if not isinstance(xing, dict) or "edge1" not in xing or "edge2" not in xing:
            raise MapError(f"{path}: {where} needs edge1 and edge2")
        e1 = _xy(xing["edge1"], path, f"{where}.edge1")
        e2 = _xy(xing["edge2"], path, f"{where}.edge2")
        crossings.append(np.vstack([e1, e2[::-1], e1[:1]]))

    dividers, n_painted = _painted_dividers(lanes)
    centrelines, two_way, ids, cuts = [], [], [], []
    for lid, lane in lanes.items():
        n = max(2, int(math.ceil(max(_length(lane["left"]), _length(lane["right"])) / 1.0)) + 1)
        centreline = 0.5 * (_resample(lane["left"], n) + _resample(lane["right"], n))
        centrelines.append(centreline)
        two_way.append(False)
        ids.append(lid)
        # The archive is a crop of the city map: a lane whose successor (predecessor) is not in it is cut
        # at its end (start).
        if any(s not in lanes for s in lane["successors"]):
            cuts.append(centreline[-1])
        if any(p not in lanes for p in lane["predecessors"]):
            cuts.append(centreline[0])
    roads = Av2RoadCentrelines(lanes)
    return HdMap.from_layers(
        dataset="av2",
        name=path.stem,
        source_path=path,
        crs=crs,
        dividers=dividers,
        ped_crossings=crossings,
        boundaries=boundaries,
        lanes=centrelines,
        lane_two_way=two_way,
        lane_ids=ids,
        roads=roads,
        drivable=drivable,
        attribution=(AV2_ATTRIBUTION,),
        stats={
            "lane_segments": len(lanes),
            "painted_boundary_pieces": n_painted,
            "drivable_areas": len(polys),
            "crop_cuts": len(cuts),
        },
        cut_points=np.asarray(cuts, dtype=np.float64).reshape(-1, 2),
    )


@dataclass(frozen=True, eq=False)
class Av2RoadCentrelines:
    """The road centrelines of an archive's lane segments, built on demand (only ``align`` needs them)."""

    lanes: dict

    def build(self) -> list[np.ndarray]:
        return _road_centrelines(self.lanes)


def _painted_dividers(lanes: dict[int, dict[str, Any]]) -> tuple[list[np.ndarray], int]:
    """Painted lane boundaries, each shared one once, merged along successors. Returns (lines, pieces)."""
    pieces: list[np.ndarray] = []
    owners: list[set[int]] = []
    by_key: dict[bytes, int] = {}
    for lid, lane in lanes.items():
        for side in ("left", "right"):
            if lane[f"{side}_mark"] == "NONE":
                continue
            a = lane[side]
            k = _key(a)
            if k in by_key:
                owners[by_key[k]].add(lid)
                continue
            by_key[k] = len(pieces)
            pieces.append(a)
            owners.append({lid})
    n = len(pieces)
    if n == 0:
        return [], 0
    related: dict[int, set[int]] = defaultdict(set)
    for lid, lane in lanes.items():
        for s in lane["successors"]:
            related[lid].add(s)
            related[s].add(lid)
    # Ends meeting at each node: (piece, 0 = start / 1 = end).
    node_ends: dict[tuple[float, float], list[tuple[int, int]]] = defaultdict(list)
    for i, a in enumerate(pieces):
        node_ends[_pt_key(a[0])].append((i, 0))
        node_ends[_pt_key(a[-1])].append((i, 1))
    link: dict[tuple[int, int], tuple[int, int]] = {}
    for ends in node_ends.values():
        if len(ends) != 2:
            continue
        (i, ei), (j, ej) = ends
        if i == j:
            continue
        if any(o2 in related[o1] for o1 in owners[i] for o2 in owners[j]):
            link[(i, ei)] = (j, ej)
            link[(j, ej)] = (i, ei)
    used = np.zeros(n, dtype=bool)
    lines: list[np.ndarray] = []

    def walk(i: int, from_end: int) -> list[tuple[int, bool]]:
        """Pieces reached leaving piece i through its end ``from_end``: (piece, reversed?)."""
        chain = []
        cur, end = i, from_end
        while (cur, end) in link:
            j, ej = link[(cur, end)]
            if used[j]:
                break
            used[j] = True
            rev = ej == 1  # entering j at its end: traverse reversed
            chain.append((j, rev))
            cur, end = j, (0 if rev else 1)
        return chain

    for i in range(n):
        if used[i]:
            continue
        used[i] = True
        fwd = walk(i, 1)
        back = walk(i, 0)
        order = [(j, not rev) for j, rev in reversed(back)] + [(i, False)] + fwd
        parts = [pieces[j][::-1] if rev else pieces[j] for j, rev in order]
        line = np.concatenate([parts[0]] + [p[1:] for p in parts[1:]])
        lines.append(line)
    return lines, n


def _road_centrelines(lanes: dict[int, dict[str, Any]]) -> list[np.ndarray]:
    """Road centrelines from same-direction runs of neighbouring non-intersection vehicle / bus lanes.

    A run's left edge is the road's centreline when an opposing lane's left boundary runs along it (within
    :data:`_OPPOSING_TOL_M` over at least half its length; lane segments of the two directions need not
    split at the same places); otherwise the road is one-way and its centreline is the midline between
    the run's left and right edges. Bike lanes are left out (OSM maps the carriageway). Overlapping
    results are kept once.
    """
    road = {lid: lane for lid, lane in lanes.items() if not lane["is_intersection"] and lane["lane_type"] != "BIKE"}
    ids = list(road)
    if not ids:
        return []
    left_lines = np.array([shapely.LineString(road[i]["left"]) for i in ids], dtype=object)
    tree = shapely.STRtree(left_lines)

    def same_dir(a: dict[str, Any], b_id: Any, side: str) -> bool:
        b = road.get(b_id) if b_id is not None else None
        if b is None:
            return False
        other = "right" if side == "left" else "left"
        return _key(a[side]) == _key(b[other])

    def has_opposing(k: int) -> bool:
        left = road[ids[k]]["left"]
        cand = tree.query(left_lines[k], predicate="dwithin", distance=_OPPOSING_TOL_M)
        direction = left[-1] - left[0]
        cand = [c for c in cand.tolist() if c != k and float(np.dot(road[ids[c]]["left"][-1] - road[ids[c]]["left"][0], direction)) < 0]
        if not cand:
            return False
        pts = shapely.points(_resample(left, max(2, int(math.ceil(_length(left))) + 1)))
        near = shapely.distance(pts[:, None], left_lines[np.asarray(cand)][None, :]).min(axis=1) < _OPPOSING_TOL_M
        return bool(near.mean() >= 0.5)

    candidates: list[np.ndarray] = []
    for k, lid in enumerate(ids):
        lane = road[lid]
        if same_dir(lane, lane["left_neighbor"], "left"):
            continue  # not the leftmost lane of its run
        if has_opposing(k):
            candidates.append(lane["left"])
            continue
        right_lane, hops = lane, 0
        while same_dir(right_lane, right_lane["right_neighbor"], "right") and hops < 16:
            right_lane = road[right_lane["right_neighbor"]]
            hops += 1
        mid = _midline(lane["left"], right_lane["right"])
        if mid is not None:
            candidates.append(mid)
    return _dedupe_lines(candidates, _OPPOSING_TOL_M)


def _dedupe_lines(lines: list[np.ndarray], tol_m: float) -> list[np.ndarray]:
    """Keep each stretch once: points (1 m apart) within ``tol_m`` of a line kept before are cut out."""
    kept: list[np.ndarray] = []
    kept_geoms: list[Any] = []
    for line in lines:
        pts = _resample(line, max(2, int(math.ceil(_length(line))) + 1))
        if kept_geoms:
            covered = shapely.distance(shapely.points(pts), shapely.multilinestrings(kept_geoms)) < tol_m
        else:
            covered = np.zeros(pts.shape[0], dtype=bool)
        run: list[np.ndarray] = []
        for p, c in zip(pts, covered.tolist()):
            if c:
                if len(run) >= 2:
                    kept.append(np.asarray(run))
                    kept_geoms.append(shapely.LineString(run))
                run = []
            else:
                run.append(p)
        if len(run) >= 2:
            kept.append(np.asarray(run))
            kept_geoms.append(shapely.LineString(run))
    return kept


def _midline(left: np.ndarray, right: np.ndarray) -> np.ndarray | None:
    """Midpoints between points along ``left`` and their nearest points on ``right`` (ends excluded)."""
    n = max(2, int(math.ceil(_length(left) / 1.0)) + 1)
    pts = _resample(left, n)
    r = shapely.LineString(right)
    s = shapely.line_locate_point(r, shapely.points(pts))
    ok = (s > 1e-3) & (s < r.length - 1e-3)
    if ok.sum() < 2:
        return None
    near = shapely.get_coordinates(shapely.line_interpolate_point(r, s[ok]))
    return 0.5 * (pts[ok] + near)
