"""``priorkit align``: the rigid offset between a log's OSM roads and its HD map.

OSM ways are road centrelines (a two-way street is one way), so they are matched against the HD map's
*road* centrelines (the line between opposing directions of traffic, or the middle of a one-way road:
``HdMap.road_coords``), never against lane centrelines, which would bias the estimate by half a road.

Method (robust point-to-line ICP in the log CRS):

1. Sample the HD road centrelines every :data:`SAMPLE_SPACING_M` metres, with their tangents.
2. Candidate OSM segments: driveable classes (highway … service), near the map.
3. Iterate: move the samples by the current estimate; match each to the nearest OSM segment within a gate
   whose direction agrees within :data:`MAX_ANGLE_DEG` (either way: a two-way street has no direction);
   solve the linearised weighted least squares for (dx, dy, dtheta) on the point-to-line residuals
   (Huber weights, :data:`HUBER_M`); shrink the gate from :data:`GATE_START_M` towards
   3 x the robust residual spread (at least :data:`GATE_MIN_M`). Stop when the update is below 1 mm and
   1e-5 rad.
4. Uncertainty: a block bootstrap over the HD road centrelines (whole lines resampled, so the correlated
   residuals along one road are not counted as independent), :data:`BOOTSTRAP` draws, seeded (with at
   least :data:`MIN_BOOTSTRAP_LINES` lines), floored by the analytic covariance inflated by
   :data:`CORRELATION_LENGTH_M` / :data:`SAMPLE_SPACING_M`. An axis the roads do not constrain (all of
   them parallel and straight) is reported with an infinite sigma.

The offset is the rigid motion that brings the HD map onto OSM, about the map's centre ``c``:
``osm ≈ R(dtheta) (hd - c) + c + (dx, dy)``. Residuals are point-to-line distances after alignment.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import shapely

from priorkit.errors import PriorkitError
from priorkit.geometry.polylines import resample_pieces, piece_lengths
from priorkit.sources.hd_map import HdMap
from priorkit.sources.osm import RoadNetwork

__all__ = ["AlignResult", "AlignError", "estimate_offset", "sample_centrelines"]

SAMPLE_SPACING_M = 2.0
GATE_START_M = 10.0
GATE_MIN_M = 3.0
MAX_ANGLE_DEG = 25.0
HUBER_M = 1.0
MAX_ITERATIONS = 30
BOOTSTRAP = 200
MIN_BOOTSTRAP_LINES = 5
#: Residuals along one road are taken as correlated over this length (analytic uncertainty floor).
CORRELATION_LENGTH_M = 10.0
MIN_MATCHES = 20
#: OSM SD classes used (highway, primary, secondary, tertiary, residential, service).
ROAD_CLASSES = (0, 1, 2, 3, 4, 5)


class AlignError(PriorkitError):
    """The offset cannot be estimated (no road centrelines in the map, no OSM road near it)."""


@dataclass(frozen=True)
class AlignResult:
    """The OSM ↔ HD offset of one map: ``osm ≈ R(dtheta_rad) (hd - centre) + centre + (dx_m, dy_m)``.

    ``sigma_*``: per-axis standard deviations (block bootstrap over road centrelines). ``residual_rms_m``
    / ``residual_median_m``: point-to-line distances of the matched samples after alignment;
    ``residual_before_rms_m``: the same at zero offset. ``matched`` of ``samples`` HD centreline samples
    were matched (over ``roads`` centrelines); ``centre_x_m``, ``centre_y_m``: the rotation centre in the
    log CRS.
    """

    dx_m: float
    dy_m: float
    dtheta_rad: float
    sigma_dx_m: float
    sigma_dy_m: float
    sigma_dtheta_rad: float
    residual_rms_m: float
    residual_median_m: float
    residual_before_rms_m: float
    matched: int
    samples: int
    roads: int
    centre_x_m: float
    centre_y_m: float
    iterations: int
    converged: bool
    crs: str
    map_name: str

    def to_json(self) -> dict[str, Any]:
        """JSON-able dict (radians and metres; also dtheta in degrees). An unconstrained sigma is null."""
        out = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}
        out["dtheta_deg"] = math.degrees(self.dtheta_rad)
        out["sigma_dtheta_deg"] = math.degrees(self.sigma_dtheta_rad) if math.isfinite(self.sigma_dtheta_rad) else None
        out["definition"] = "osm = R(dtheta) (hd - centre) + centre + (dx, dy), log CRS metres"
        return out

    def as_correction(self, previous: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[float, float, float]:
        """The nuScenes ``[hd] corrections`` entry (dx_m, dy_m, dtheta_rad) that applies this offset on top
        of ``previous`` (the correction the log CRS was built with): ``tmerc = d + R(theta) map``."""
        c = np.array([self.centre_x_m, self.centre_y_m])
        r = _rot(self.dtheta_rad)
        t_log = c + np.array([self.dx_m, self.dy_m]) - r @ c  # hd_corrected = R hd + t_log
        px, py, pth = previous
        t = np.array([px, py]) + _rot(pth) @ t_log
        return (float(t[0]), float(t[1]), float(pth + self.dtheta_rad))


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def sample_centrelines(coords: np.ndarray, offsets: np.ndarray, spacing_m: float = SAMPLE_SPACING_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points [K, 2], unit tangents [K, 2] and line index [K] every ``spacing_m`` along each polyline."""
    pts, tans, line = [], [], []
    lengths = piece_lengths(coords, offsets)
    for i in range(offsets.shape[0] - 1):
        n = int(math.floor(lengths[i] / spacing_m)) + 1
        if n < 2:
            continue
        sub = resample_pieces(coords[offsets[i] : offsets[i + 1]], np.array([0, offsets[i + 1] - offsets[i]]), n)[0]
        d = np.diff(sub, axis=0)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        mid = 0.5 * (sub[1:] + sub[:-1])
        pts.append(mid)
        tans.append(d)
        line.append(np.full(mid.shape[0], i, dtype=np.int64))
    if not pts:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    return np.concatenate(pts), np.concatenate(tans), np.concatenate(line)


def _match(
    pts: np.ndarray, tans: np.ndarray, tree: shapely.STRtree, a: np.ndarray, b: np.ndarray, gate: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best direction-compatible OSM segment per point within ``gate``: (point idx, normal [M, 2], r [M])."""
    pi, si = tree.query(shapely.points(pts), predicate="dwithin", distance=gate)
    if pi.size == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0)
    d = b[si] - a[si]
    seg_len = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    u = d / seg_len[:, None]
    rel = pts[pi] - a[si]
    t = (rel * u).sum(axis=1) / seg_len
    cross = np.abs(tans[pi, 0] * u[:, 1] - tans[pi, 1] * u[:, 0])
    normal = np.column_stack([-u[:, 1], u[:, 0]])
    r = (rel * normal).sum(axis=1)
    ok = (cross < math.sin(math.radians(MAX_ANGLE_DEG))) & (t >= -0.05) & (t <= 1.05) & (np.abs(r) < gate)
    pi, normal, r = pi[ok], normal[ok], r[ok]
    if pi.size == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0)
    order = np.lexsort((np.abs(r), pi))
    pi, normal, r = pi[order], normal[order], r[order]
    first = np.concatenate([[True], pi[1:] != pi[:-1]])
    return pi[first], normal[first], r[first]


def _solve(rows: np.ndarray, r: np.ndarray, w: np.ndarray) -> np.ndarray:
    ata = (rows * w[:, None]).T @ rows
    atb = (rows * w[:, None]).T @ (-r)
    sol, *_ = np.linalg.lstsq(ata, atb, rcond=1e-10)
    return sol


def estimate_offset(network: RoadNetwork, hd_map: HdMap, seed: int = 0) -> AlignResult:
    """Estimate the rigid offset that brings ``hd_map`` onto the OSM roads of ``network`` (same log CRS).

    Raises:
        AlignError: the map has no road centrelines, or fewer than :data:`MIN_MATCHES` samples match an
            OSM road (the OSM extract may not cover the map, or the offset exceeds the first gate).
    """
    pts0, tans0, line = sample_centrelines(hd_map.road_coords, hd_map.road_offsets)
    if pts0.shape[0] == 0:
        raise AlignError(f"HD map {hd_map.name} has no road centrelines to match against OSM")
    centre = pts0.mean(axis=0)
    lo = pts0.min(axis=0) - 2 * GATE_START_M
    hi = pts0.max(axis=0) + 2 * GATE_START_M
    seg = network.seg_start
    keep = np.isin(network.seg_class, ROAD_CLASSES)
    a_all = network.coords[seg]
    b_all = network.coords[seg + 1]
    near = keep & (np.maximum(a_all, b_all) >= lo).all(axis=1) & (np.minimum(a_all, b_all) <= hi).all(axis=1)
    a, b = a_all[near], b_all[near]
    if a.shape[0] == 0:
        raise AlignError(
            f"no OSM road near HD map {hd_map.name} (log CRS {hd_map.crs.name}); does the OSM extract cover the log?"
        )
    tree = shapely.STRtree(shapely.linestrings(np.stack([a, b], axis=1)))

    theta, t = 0.0, np.zeros(2)
    gate = GATE_START_M
    converged = False
    before_rms = float("nan")
    it = 0
    pi = np.zeros(0, np.int64)
    for it in range(1, MAX_ITERATIONS + 1):
        rot = _rot(theta)
        pts = (pts0 - centre) @ rot.T + centre + t
        tans = tans0 @ rot.T
        pi, normal, r = _match(pts, tans, tree, a, b, gate)
        if it == 1:
            before_rms = float(np.sqrt(np.mean(r**2))) if r.size else float("nan")
        if pi.size < MIN_MATCHES:
            raise AlignError(
                f"only {pi.size} of {pts0.shape[0]} HD road-centreline samples of {hd_map.name} lie within "
                f"{gate:.0f} m of an OSM road of the same direction; the OSM extract may not cover the map"
            )
        lever = pts[pi] - centre
        rows = np.column_stack([normal[:, 0], normal[:, 1], normal[:, 0] * -lever[:, 1] + normal[:, 1] * lever[:, 0]])
        w = np.minimum(1.0, HUBER_M / np.maximum(np.abs(r), 1e-12))
        delta = _solve(rows, r, w)
        # Compose: new = delta ∘ current, both about the centre.
        t = _rot(delta[2]) @ t + delta[:2]
        theta = theta + float(delta[2])
        spread = 1.4826 * float(np.median(np.abs(r)))
        gate = max(GATE_MIN_M, min(gate, 3.0 * spread + 1.0))
        if np.hypot(delta[0], delta[1]) < 1e-3 and abs(delta[2]) < 1e-5:
            converged = True
            break
    rot = _rot(theta)
    pts = (pts0 - centre) @ rot.T + centre + t
    pi, normal, r = _match(pts, tans0 @ rot.T, tree, a, b, gate)
    # Block bootstrap over centrelines of the final linearised problem.
    lever = pts[pi] - centre
    rows = np.column_stack([normal[:, 0], normal[:, 1], normal[:, 0] * -lever[:, 1] + normal[:, 1] * lever[:, 0]])
    w = np.minimum(1.0, HUBER_M / np.maximum(np.abs(r), 1e-12))
    lines_matched = line[pi]
    uniq, inv = np.unique(lines_matched, return_inverse=True)
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(BOOTSTRAP):
        pick = rng.integers(0, uniq.size, uniq.size)
        mult = np.bincount(pick, minlength=uniq.size)[inv].astype(np.float64)
        if (mult > 0).sum() < 3:
            continue
        draws.append(_solve(rows, r, w * mult))
    sig = np.std(np.asarray(draws), axis=0, ddof=1) if (len(draws) > 2 and uniq.size >= MIN_BOOTSTRAP_LINES) else np.zeros(3)
    # Floor: the analytic covariance, inflated for residuals correlated along a road; an axis the
    # roads do not constrain (all of them parallel: no cross-track feature along them) gets infinity.
    ata = (rows * w[:, None]).T @ rows
    dof = max(float(w.sum()) - 3.0, 1.0)
    s2 = float((w * r**2).sum()) / dof
    evals, evecs = np.linalg.eigh(ata)
    if evals[0] <= 1e-9 * max(evals[-1], 1e-300):
        null = np.abs(evecs[:, 0]) > 0.1
        sig = np.where(null, np.inf, sig)
        evals = np.maximum(evals, 1e-300)
    cov = (evecs / evals) @ evecs.T * s2 * (CORRELATION_LENGTH_M / SAMPLE_SPACING_M)
    sig = np.maximum(sig, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    return AlignResult(
        dx_m=float(t[0]),
        dy_m=float(t[1]),
        dtheta_rad=float(theta),
        sigma_dx_m=float(sig[0]),
        sigma_dy_m=float(sig[1]),
        sigma_dtheta_rad=float(sig[2]),
        residual_rms_m=float(np.sqrt(np.mean(r**2))) if r.size else float("nan"),
        residual_median_m=float(np.median(np.abs(r))) if r.size else float("nan"),
        residual_before_rms_m=before_rms,
        matched=int(pi.size),
        samples=int(pts0.shape[0]),
        roads=int(uniq.size),
        centre_x_m=float(centre[0]),
        centre_y_m=float(centre[1]),
        iterations=it,
        converged=converged,
        crs=hd_map.crs.name,
        map_name=hd_map.name,
    )
