"""MapTR's Chamfer-distance AP (priorkit.eval.map_ap): hand-worked cases and an independent implementation.

The reference below is written from MapTR's evaluation code (``interp_fixed_num`` with shapely,
``custom_polyline_score`` with scipy-style ``cdist``, ``custom_tpfp_gen``, mmdet's ``average_precision`` in
"area" mode), with plain loops, and shares no code with priorkit.eval.
"""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString

from priorkit.eval import Elements, average_precision, chamfer_matrix, evaluate_map, resample_by_arc_length

CLASSES = ("divider", "ped_crossing", "boundary")


def line(x0: float, y0: float, x1: float, y1: float, n: int = 2) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], -1)


def frame(pred: list[tuple[np.ndarray, int, float]], gt: list[tuple[np.ndarray, int]]) -> tuple[Elements, Elements]:
    p = Elements.from_lines([a for a, _, _ in pred], [c for _, c, _ in pred], [s for _, _, s in pred]) if pred \
        else Elements.empty(with_scores=True)
    g = Elements.from_lines([a for a, _ in gt], [c for _, c in gt]) if gt else Elements.empty()
    return p, g


# ------------------------------------------------------------------------------------------ hand-worked
def test_a_perfect_prediction_scores_one() -> None:
    gt = [(line(-20, 3, 20, 3), 0), (line(-20, -3, 20, -3), 2), (line(5, -4, 5, 4, n=7), 1)]
    pred = [(a, c, 0.9) for a, c in gt]
    res = evaluate_map([frame(pred, gt)])
    assert res.mAP == 1.0
    assert res.ap == {name: {"0.5": 1.0, "1.0": 1.0, "1.5": 1.0} for name in CLASSES}


def test_a_shift_of_0_7_m_counts_at_1_0_and_1_5_but_not_0_5() -> None:
    gt = [(line(-20, 3, 20, 3), 0)]
    pred = [(line(-20, 3.7, 20, 3.7), 0, 0.8)]
    res = evaluate_map([frame(pred, gt)])
    assert res.ap["divider"] == {"0.5": 0.0, "1.0": 1.0, "1.5": 1.0}
    assert res.ap["ped_crossing"] is None and res.ap["boundary"] is None  # no ground truth: null
    assert res.mAP == pytest.approx(2 / 3)  # the mean over the classes that have ground truth only


def test_a_duplicate_is_a_false_positive() -> None:
    """gt A, B; predictions A (0.9), A again (0.8), B (0.7): TP, FP, TP. Recall 0.5, 0.5, 1; precision 1, 1/2,
    2/3; envelope 1 up to recall 0.5, then 2/3: AP = 0.5 + 0.5 · 2/3 = 5/6 (1 without the duplicate)."""
    a, b = line(-20, 3, 20, 3), line(-20, -5, 20, -5)
    gt = [(a, 2), (b, 2)]
    res = evaluate_map([frame([(a, 2, 0.9), (a, 2, 0.8), (b, 2, 0.7)], gt)])
    assert res.ap["boundary"] == {k: pytest.approx(5 / 6) for k in ("0.5", "1.0", "1.5")}
    clean = evaluate_map([frame([(a, 2, 0.9), (b, 2, 0.7)], gt)])
    assert clean.ap["boundary"] == {"0.5": 1.0, "1.0": 1.0, "1.5": 1.0}


def test_a_prediction_is_matched_to_its_nearest_element_only() -> None:
    """MapTR's rule: P2 (0.4 m from A, 0.8 m from B) is a false positive once P1 took A, although B is free
    and within 1.0 m (a Hungarian matching would call it a true positive)."""
    gt = [(line(-20, 0, 20, 0), 0), (line(-20, 1.2, 20, 1.2), 0)]
    pred = [(line(-20, 0, 20, 0), 0, 0.9), (line(-20, 0.4, 20, 0.4), 0, 0.8)]
    res = evaluate_map([frame(pred, gt)])
    assert res.ap["divider"]["1.0"] == pytest.approx(0.5)


def test_no_prediction_scores_zero_and_wrong_class_does_not_count() -> None:
    gt = [(line(-20, 3, 20, 3), 0)]
    assert evaluate_map([frame([], gt)]).ap["divider"] == {"0.5": 0.0, "1.0": 0.0, "1.5": 0.0}
    other = evaluate_map([frame([(line(-20, 3, 20, 3), 2, 0.9)], gt)])
    assert other.ap["divider"] == {"0.5": 0.0, "1.0": 0.0, "1.5": 0.0}
    assert other.ap["boundary"] is None and other.num_pred["boundary"] == 1


def test_both_sides_are_resampled_whatever_their_point_count() -> None:
    """A 2-point prediction of a 50-point ground-truth line is perfect; a 2-point prediction of a 90° bend
    (three vertices) is not."""
    gt = [(line(-20, 3, 20, 3, n=50), 0)]
    assert evaluate_map([frame([(line(-20, 3, 20, 3), 0, 0.5)], gt)]).mAP == pytest.approx(1.0)
    bend = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    chord = np.array([[0.0, 0.0], [10.0, 10.0]])
    res = evaluate_map([frame([(chord, 1, 0.5)], [(bend, 1)])])
    assert res.ap["ped_crossing"]["0.5"] == 0.0


def test_chamfer_distance_by_hand() -> None:
    """A = x in [0, 10], B = x in [0, 5] on one axis, 100 points each (spacing 10/99 and 5/99 m). A -> B:
    A's points up to 5 m lie on B's samples, beyond they are x - 5 away. B -> A: B's even samples lie on A's,
    the 50 odd ones are 5/99 m away. The Chamfer distance is half the sum of the two means."""
    s = 100
    pts = resample_by_arc_length(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 0.0], [5.0, 0.0]]),
                                 np.array([0, 2, 4]), s)
    xs = np.linspace(0, 10, s)
    expected = 0.5 * (np.maximum(0.0, xs - 5.0).mean() + 50 * (5 / 99) / s)
    d = chamfer_matrix(pts[:1], pts[1:])
    assert d[0, 0] == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(0.625, abs=0.02)  # the continuous value: (1.25 + 0) / 2
    parallel = resample_by_arc_length(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 2.0], [10.0, 2.0]]),
                                      np.array([0, 2, 4]), s)
    assert chamfer_matrix(parallel[:1], parallel[1:])[0, 0] == pytest.approx(2.0)


def test_resampling_by_arc_length() -> None:
    coords = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.0, 4.0], [7.0, 7.0], [7.0, 7.0]])
    out = resample_by_arc_length(coords, np.array([0, 4, 6]), 3)
    np.testing.assert_allclose(out[0], [[0, 0], [3, 0.5], [3, 4]], atol=1e-12)  # length 7: 0, 3.5, 7
    np.testing.assert_allclose(out[1], [[7, 7]] * 3)  # zero length: the point repeated
    with pytest.raises(ValueError):
        resample_by_arc_length(coords, np.array([0, 4, 6]), 1)


def test_average_precision_area_mode_by_hand() -> None:
    assert average_precision(np.array([]), np.array([])) == 0.0
    assert average_precision(np.array([0.5, 1.0]), np.array([1.0, 1.0])) == 1.0
    # recall 1/3, 1/3, 2/3 with precision 1, 1/2, 2/3: 1/3 · 1 + 1/3 · 2/3
    assert average_precision(np.array([1, 1, 2]) / 3, np.array([1, 0.5, 2 / 3])) == pytest.approx(1 / 3 + 2 / 9)


# ------------------------------------------------------------------------------------------ reference
def _ref_resample(points: np.ndarray, n: int) -> np.ndarray:
    ls = LineString(points)
    return np.array([list(ls.interpolate(d).coords)[0] for d in np.linspace(0, ls.length, n)])


def _ref_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    dist_mat = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))  # MapTR: distance.cdist(a, b)
    return float((dist_mat.min(-1).mean() + dist_mat.min(-2).mean()) / 2)


def _ref_tpfp(preds: list[tuple[np.ndarray, float]], gts: list[np.ndarray], thr: float) -> tuple[list, list]:
    tp, fp = [0.0] * len(preds), [0.0] * len(preds)
    if not gts:
        return tp, [1.0] * len(preds)
    score = [[-_ref_chamfer(p, g) for g in gts] for p, _ in preds]
    covered = [False] * len(gts)
    for i in sorted(range(len(preds)), key=lambda k: -preds[k][1]):
        j = max(range(len(gts)), key=lambda k: score[i][k])
        if score[i][j] >= -thr and not covered[j]:
            covered[j], tp[i] = True, 1.0
        else:
            fp[i] = 1.0
    return tp, fp


def _ref_ap(recalls: list[float], precisions: list[float]) -> float:
    mrec = [0.0] + recalls + [1.0]
    mpre = [0.0] + precisions + [0.0]
    for i in range(len(mpre) - 1, 0, -1):
        mpre[i - 1] = max(mpre[i - 1], mpre[i])
    return sum((mrec[i + 1] - mrec[i]) * mpre[i + 1] for i in range(len(mrec) - 1) if mrec[i + 1] != mrec[i])


def _reference_map(frames: list[dict], n: int = 100) -> dict[str, dict[str, float] | None]:
    out: dict[str, dict[str, float] | None] = {}
    for c, name in enumerate(CLASSES):
        n_gt = sum(sum(1 for _, k in f["gt"] if k == c) for f in frames)
        if n_gt == 0:
            out[name] = None
            continue
        out[name] = {}
        for thr in (0.5, 1.0, 1.5):
            dets = []  # (score, tp, fp)
            for f in frames:
                preds = [(_ref_resample(p, n), s) for p, k, s in f["pred"] if k == c]
                gts = [_ref_resample(g, n) for g, k in f["gt"] if k == c]
                tp, fp = _ref_tpfp(preds, gts, thr)
                dets += [(s, t, q) for (_, s), t, q in zip(preds, tp, fp)]
            dets.sort(key=lambda d: -d[0])
            ctp = cfp = 0.0
            rec, prec = [], []
            for _, t, q in dets:
                ctp, cfp = ctp + t, cfp + q
                rec.append(ctp / n_gt)
                prec.append(ctp / max(ctp + cfp, np.finfo(np.float32).eps))
            out[name][f"{thr:.1f}"] = _ref_ap(rec, prec)
    return out


def _random_scene(rng: np.random.Generator, n_frames: int) -> list[dict]:
    frames = []
    for _ in range(n_frames):
        gt = []
        for _ in range(rng.integers(0, 6)):
            k = int(rng.integers(2, 8))
            start = rng.uniform([-25, -12], [25, 12])
            steps = rng.normal(0, 1, (k - 1, 2)) * rng.uniform(1, 6) + rng.normal(0, 3, 2)
            gt.append((np.vstack([start, start + np.cumsum(steps, 0)]), int(rng.integers(0, 3))))
        pred = []
        for g, c in gt:
            if rng.random() < 0.8:
                noisy = g + rng.normal(0, rng.choice([0.1, 0.5, 1.2]), g.shape)
                pred.append((noisy[:: int(rng.integers(1, 3))] if len(g) > 3 else noisy,
                             c if rng.random() < 0.9 else int(rng.integers(0, 3)), float(rng.random())))
            if rng.random() < 0.2:  # a duplicate
                pred.append((g + rng.normal(0, 0.2, g.shape), c, float(rng.random())))
        for _ in range(rng.integers(0, 3)):  # false positives
            start = rng.uniform([-25, -12], [25, 12])
            pred.append((np.vstack([start, start + rng.normal(0, 8, 2)]), int(rng.integers(0, 3)), float(rng.random())))
        frames.append({"pred": pred, "gt": gt})
    return frames


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_an_independent_implementation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    scene = _random_scene(rng, 12)
    ref = _reference_map(scene)
    got = evaluate_map([frame(f["pred"], f["gt"]) for f in scene])
    assert got.ap.keys() == ref.keys()
    for name in CLASSES:
        if ref[name] is None:
            assert got.ap[name] is None
        else:
            assert got.ap[name] == {k: pytest.approx(v, abs=1e-9) for k, v in ref[name].items()}, name
    values = [np.mean(list(v.values())) for v in ref.values() if v is not None]
    assert got.mAP == pytest.approx(float(np.mean(values)), abs=1e-9)
    assert 0.05 < got.mAP < 0.95  # a scene where the metric has something to say


def test_tallies_of_disjoint_frames_merge_into_the_tally_of_all() -> None:
    from priorkit.eval import tally_frames

    scene = [frame(f["pred"], f["gt"]) for f in _random_scene(np.random.default_rng(5), 8)]
    merged = tally_frames(scene[:3]).merge(tally_frames(scene[3:])).result()
    whole = evaluate_map(scene)
    assert merged.ap == whole.ap and merged.mAP == whole.mAP and merged.frames == whole.frames == 8
