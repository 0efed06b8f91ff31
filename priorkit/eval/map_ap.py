"""Vectorised map-element AP, the MapTR protocol (Chamfer distance, thresholds 0.5 / 1.0 / 1.5 m).

Pure NumPy, no I/O. Per frame and per class:

1. Both sides are resampled by arc length to ``num_sample_points`` points (MapTR: 100, shapely's
   ``interpolate`` at ``linspace(0, length, 100)``), whatever their number of points.
2. The Chamfer distance of a prediction A and a ground-truth element B (both [S, 2], metres) is the mean
   of the two directed mean nearest-point distances: ``0.5 · (mean_a min_b |a - b| + mean_b min_a |a - b|)``.
3. Predictions are visited by decreasing score; each is matched to its *nearest* ground-truth element
   (smallest Chamfer distance). It is a true positive if that distance is <= tau and the element is not yet
   taken, else a false positive (a duplicate of a matched element is a false positive even if another,
   farther element is free, as in MapTR's ``custom_tpfp_gen``).

Then per class and threshold, over all frames: predictions sorted by decreasing score (stable: ties keep
frame order, then prediction order), cumulative TP / FP, recall = TP / #GT, precision = TP / (TP + FP), and
AP = the area under the precision envelope (VOC "area" mode, MapTR's ``average_precision``). A class with no
ground-truth element has no AP (None). mAP = the mean over the classes with ground truth of the mean over
the thresholds.

Departure from MapTR's code: MapTR only scores pairs whose 2 m flat-capped buffers intersect (a speed-up);
here pairs whose bounding boxes are farther apart than the largest threshold are skipped instead, which is
exact (the Chamfer distance is at least the distance between the boxes). The two differ only for short,
collinear elements that end close to where the other begins.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from priorkit.schemas import ELEMENT_CLASS_NAMES

#: Chamfer-distance thresholds (m) of the protocol.
THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 1.5)
#: Points each element is resampled to before the Chamfer distance (MapTR's evaluation: 100).
NUM_SAMPLE_POINTS: int = 100


@dataclass(frozen=True)
class Elements:
    """One frame's map elements on one side (predictions or ground truth), ragged.

    Attributes:
        coords: [V, 2] float64, metres in the ego frame, the elements' vertices one after the other.
        offsets: [M + 1] int64, element i is ``coords[offsets[i]:offsets[i + 1]]`` (at least 1 vertex).
        classes: [M] int, map-element class (0 divider, 1 ped_crossing, 2 boundary).
        scores: [M] float (predictions), or None (ground truth).
    """

    coords: np.ndarray
    offsets: np.ndarray
    classes: np.ndarray
    scores: np.ndarray | None = None

    @classmethod
    def empty(cls, with_scores: bool = False) -> "Elements":
        """No element."""
        return cls(np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros(0, np.int64),
                   np.zeros(0) if with_scores else None)

    @classmethod
    def from_lines(cls, lines: Sequence[np.ndarray], classes: Sequence[int],
                   scores: Sequence[float] | None = None) -> "Elements":
        """From a list of [K_i, 2] arrays."""
        counts = [len(line) for line in lines]
        coords = np.concatenate([np.asarray(line, np.float64).reshape(-1, 2) for line in lines]) if lines \
            else np.zeros((0, 2))
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return cls(coords, offsets, np.asarray(classes, np.int64).reshape(-1),
                   None if scores is None else np.asarray(scores, np.float64).reshape(-1))

    def __len__(self) -> int:
        return int(self.offsets.shape[0] - 1)


def resample_by_arc_length(coords: np.ndarray, offsets: np.ndarray, num_points: int) -> np.ndarray:
    """Resample every element uniformly by arc length: [V, 2] vertices, [M + 1] offsets -> [M, n, 2].

    Point k of an element of length L lies at arc length ``k · L / (n - 1)`` (the first and last vertices
    are kept). An element of zero length (or a single vertex) becomes its first vertex repeated.
    """
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}")
    coords = np.asarray(coords, np.float64).reshape(-1, 2)
    offsets = np.asarray(offsets, np.int64)
    m = offsets.shape[0] - 1
    if m <= 0:
        return np.zeros((0, num_points, 2))
    counts = np.diff(offsets)
    if (counts < 1).any():
        raise ValueError("every element needs at least one vertex")
    starts = offsets[:-1]
    step = np.zeros(coords.shape[0])
    if coords.shape[0] > 1:
        step[1:] = np.linalg.norm(np.diff(coords, axis=0), axis=1)
    step[starts] = 0.0  # no step across two elements
    cum = np.cumsum(step)
    within = cum - np.repeat(cum[starts], counts)  # arc length from the element's first vertex
    lengths = within[offsets[1:] - 1]  # [M]
    base = np.arange(m, dtype=np.float64) * (float(lengths.max(initial=0.0)) + 1.0)
    glob = within + np.repeat(base, counts)  # strictly separated, non-decreasing across elements
    u = np.linspace(0.0, 1.0, num_points)
    targets = base[:, None] + u[None, :] * lengths[:, None]  # [M, n]
    j = np.searchsorted(glob, targets.ravel(), side="right").reshape(m, num_points) - 1
    lo = starts[:, None]
    hi = np.maximum(offsets[1:, None] - 2, lo)
    j = np.clip(j, lo, hi)
    nxt = np.minimum(j + 1, (offsets[1:] - 1)[:, None])
    seg = glob[nxt] - glob[j]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(seg > 0, (targets - glob[j]) / seg, 0.0)
    frac = np.clip(frac, 0.0, 1.0)[..., None]
    return coords[j] * (1 - frac) + coords[nxt] * frac


def chamfer_matrix(pred: np.ndarray, gt: np.ndarray, max_distance_m: float | None = None) -> np.ndarray:
    """Chamfer distances [n, m] (m) between predictions [n, S, 2] and ground-truth elements [m, S', 2].

    ``0.5 · (mean over a in A of min over b in B |a - b| + mean over b of min over a)``. With
    ``max_distance_m``, pairs whose bounding boxes are farther apart than that are not computed and get
    +inf (their distance would be larger anyway).
    """
    n, m = pred.shape[0], gt.shape[0]
    out = np.full((n, m), np.inf)
    if n == 0 or m == 0:
        return out
    if max_distance_m is None:
        todo = np.ones((n, m), bool)
    else:
        plo, phi = pred.min(1), pred.max(1)  # [n, 2]
        glo, ghi = gt.min(1), gt.max(1)
        gap = np.maximum(0.0, np.maximum(glo[None] - phi[:, None], plo[:, None] - ghi[None]))  # [n, m, 2]
        todo = np.linalg.norm(gap, axis=-1) <= max_distance_m
    rows, cols = np.nonzero(todo)
    chunk = max(1, 2_000_000 // (pred.shape[1] * gt.shape[1]))
    for a in range(0, rows.shape[0], chunk):
        r, c = rows[a:a + chunk], cols[a:a + chunk]
        p, g = pred[r], gt[c]
        dx = p[:, :, None, 0] - g[:, None, :, 0]
        dy = p[:, :, None, 1] - g[:, None, :, 1]
        d2 = dx * dx + dy * dy  # [k, S, S']; sqrt after the min (monotone, so exact)
        out[r, c] = 0.5 * (np.sqrt(d2.min(2)).mean(1) + np.sqrt(d2.min(1)).mean(1))
    return out


def frame_tp_fp(distances: np.ndarray, scores: np.ndarray,
                thresholds_m: Sequence[float] = THRESHOLDS_M) -> tuple[np.ndarray, np.ndarray]:
    """MapTR's greedy matching in one frame and class.

    Args:
        distances: Chamfer distances [n, m] (m), predictions x ground truth.
        scores: [n] prediction scores.

    Returns:
        tp, fp: [T, n] float {0, 1} per threshold, in the predictions' given order.
    """
    n, m = distances.shape
    t = len(thresholds_m)
    tp = np.zeros((t, n))
    fp = np.zeros((t, n))
    if n == 0:
        return tp, fp
    if m == 0:
        fp[:] = 1.0
        return tp, fp
    nearest = distances.argmin(1)
    best = distances[np.arange(n), nearest]
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    for k, tau in enumerate(thresholds_m):
        taken = np.zeros(m, bool)
        for i in order:
            if best[i] <= tau and not taken[nearest[i]]:
                taken[nearest[i]] = True
                tp[k, i] = 1.0
            else:
                fp[k, i] = 1.0
    return tp, fp


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC "area" AP: the area under the monotone envelope of precision over recall (MapTR's)."""
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


@dataclass
class MapResult:
    """AP per class and threshold, mAP, and counts.

    Attributes:
        ap: class name -> {threshold string ("0.5", "1.0", "1.5") -> AP in [0, 1]}, or None for a class
            without ground truth.
        mAP: mean over the classes with ground truth of the mean over the thresholds (None: no class has any).
        num_gt / num_pred: elements per class.
        frames: frames scored.
    """

    ap: dict[str, dict[str, float] | None]
    mAP: float | None  # noqa: N815 - the metric's name
    num_gt: dict[str, int]
    num_pred: dict[str, int]
    frames: int
    thresholds_m: tuple[float, ...] = field(default=THRESHOLDS_M)

    def to_json(self) -> dict[str, object]:
        """``{"mAP": m, "AP": {class: {"0.5": a, ...} | None}, "num_gt": ..., "num_pred": ..., "frames": n,
        "thresholds_m": [...]}``."""
        return {"mAP": self.mAP, "AP": self.ap, "num_gt": self.num_gt, "num_pred": self.num_pred,
                "frames": self.frames, "thresholds_m": list(self.thresholds_m)}


def threshold_key(tau: float) -> str:
    """The JSON key of a threshold: 0.5 -> "0.5", 1.0 -> "1.0"."""
    return f"{tau:.1f}" if round(tau, 1) == tau else repr(float(tau))


@dataclass
class Tally:
    """Per class, the matched predictions of some frames (scores, TP and FP per threshold) and the number of
    ground-truth elements: what AP is computed from. Tallies of disjoint sets of frames :meth:`merge`."""

    scores: list[list[np.ndarray]]
    tps: list[list[np.ndarray]]
    fps: list[list[np.ndarray]]
    num_gt: np.ndarray
    num_pred: np.ndarray
    frames: int
    class_names: tuple[str, ...]
    thresholds_m: tuple[float, ...]

    def merge(self, other: "Tally") -> "Tally":
        """The tally of both sets of frames (self's first)."""
        if (self.class_names, self.thresholds_m) != (other.class_names, other.thresholds_m):
            raise ValueError("tallies of different classes or thresholds")
        return Tally([a + b for a, b in zip(self.scores, other.scores)], [a + b for a, b in zip(self.tps, other.tps)],
                     [a + b for a, b in zip(self.fps, other.fps)], self.num_gt + other.num_gt,
                     self.num_pred + other.num_pred, self.frames + other.frames, self.class_names, self.thresholds_m)

    def result(self) -> MapResult:
        """AP per class and threshold, and mAP."""
        nt = len(self.thresholds_m)
        ap: dict[str, dict[str, float] | None] = {}
        means = []
        eps = np.finfo(np.float32).eps
        for c, name in enumerate(self.class_names):
            if self.num_gt[c] == 0:
                ap[name] = None
                continue
            if self.scores[c]:
                order = np.argsort(-np.concatenate(self.scores[c]), kind="stable")
                tp = np.cumsum(np.concatenate(self.tps[c], axis=1)[:, order], axis=1)
                fp = np.cumsum(np.concatenate(self.fps[c], axis=1)[:, order], axis=1)
            else:
                tp = fp = np.zeros((nt, 0))
            recall = tp / max(float(self.num_gt[c]), eps)
            precision = tp / np.maximum(tp + fp, eps)
            values = {threshold_key(tau): average_precision(recall[k], precision[k])
                      for k, tau in enumerate(self.thresholds_m)}
            ap[name] = values
            means.append(float(np.mean(list(values.values()))))
        return MapResult(
            ap=ap,
            mAP=float(np.mean(means)) if means else None,
            num_gt={name: int(self.num_gt[c]) for c, name in enumerate(self.class_names)},
            num_pred={name: int(self.num_pred[c]) for c, name in enumerate(self.class_names)},
            frames=self.frames,
            thresholds_m=self.thresholds_m,
        )


def tally_frames(
    frames: Iterable[tuple[Elements, Elements]],
    class_names: Sequence[str] = ELEMENT_CLASS_NAMES,
    thresholds_m: Sequence[float] = THRESHOLDS_M,
    num_sample_points: int = NUM_SAMPLE_POINTS,
) -> Tally:
    """Match each frame's predictions to its ground truth (see the module doc); :func:`evaluate_map` without
    the final AP."""
    thresholds_m = tuple(float(t) for t in thresholds_m)
    nc = len(class_names)
    tally = Tally([[] for _ in range(nc)], [[] for _ in range(nc)], [[] for _ in range(nc)],
                  np.zeros(nc, np.int64), np.zeros(nc, np.int64), 0, tuple(class_names), thresholds_m)
    reach = max(thresholds_m)
    for pred, gt in frames:
        tally.frames += 1
        if pred.scores is None:
            raise ValueError("predictions need scores")
        for side in (pred, gt):
            if len(side) and (side.classes.min() < 0 or side.classes.max() >= nc):
                raise ValueError(f"classes must be in 0..{nc - 1}")
        p_pts = resample_by_arc_length(pred.coords, pred.offsets, num_sample_points)
        g_pts = resample_by_arc_length(gt.coords, gt.offsets, num_sample_points)
        for c in range(nc):
            pi = np.nonzero(pred.classes == c)[0]
            gi = np.nonzero(gt.classes == c)[0]
            tally.num_gt[c] += gi.shape[0]
            tally.num_pred[c] += pi.shape[0]
            if pi.shape[0] == 0:
                continue
            dist = chamfer_matrix(p_pts[pi], g_pts[gi], max_distance_m=reach)
            tp, fp = frame_tp_fp(dist, pred.scores[pi], thresholds_m)
            tally.scores[c].append(pred.scores[pi])
            tally.tps[c].append(tp)
            tally.fps[c].append(fp)
    return tally


def evaluate_map(
    frames: Iterable[tuple[Elements, Elements]],
    class_names: Sequence[str] = ELEMENT_CLASS_NAMES,
    thresholds_m: Sequence[float] = THRESHOLDS_M,
    num_sample_points: int = NUM_SAMPLE_POINTS,
) -> MapResult:
    """Score (prediction, ground truth) pairs of frames.

    Args:
        frames: per frame, the predicted :class:`Elements` (with scores) and the ground truth.
        class_names: the map-element classes, by index.
        thresholds_m: Chamfer-distance thresholds (m).
        num_sample_points: points both sides are resampled to.
    """
    return tally_frames(frames, class_names, thresholds_m, num_sample_points).result()
