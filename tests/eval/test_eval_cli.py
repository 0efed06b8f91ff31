"""``priorkit eval`` on real shards (the bundled demo: a real Argoverse 2 log, its map's ground truth).

Predictions are made from the shards' own ground truth, so every expected figure is known by hand.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from priorkit.cli import app
from priorkit.eval import evaluate_files, read_ground_truth, write_predictions

REPO = Path(__file__).resolve().parents[2]
runner = CliRunner()


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from priorkit import extract, load_config

    out = tmp_path_factory.mktemp("eval") / "demo"
    report = extract(load_config(REPO / "examples" / "pittsburgh" / "demo.toml"), out)
    assert report.ok, report.failures
    return out


def _gt_rows(demo: Path, shift_m: tuple[float, float] = (0.0, 0.0), subset: str | None = None) -> list[dict]:
    """One prediction row per frame: the frame's ground truth (moved by ``shift_m``), score 1."""
    rows = []
    for path in sorted(demo.glob("*.parquet")):
        t = pq.read_table(path, columns=["log_id", "timestamp_ns", "gt_points", "gt_class"]).to_pylist()
        for r in t:
            row = {"log_id": r["log_id"], "timestamp_ns": r["timestamp_ns"],
                   "pred_points": [np.asarray(e, np.float64) + np.asarray(shift_m) for e in r["gt_points"]],
                   "pred_class": r["gt_class"], "pred_score": [1.0 - 1e-3 * k for k in range(len(r["gt_class"]))]}
            if subset is not None:
                row["subset"] = subset
            rows.append(row)
    return rows


def _run(*args: str) -> tuple[int, str]:
    result = runner.invoke(app, ["eval", *args])
    return result.exit_code, result.output


def test_the_ground_truth_scores_one_and_json_has_the_issue_keys(demo: Path, tmp_path: Path) -> None:
    gt = read_ground_truth(demo)
    assert len(gt.frames) == 160 and sum(len(e) for e in gt.frames.values()) > 500
    preds = write_predictions(tmp_path / "p.parquet", _gt_rows(demo))
    code, text = _run(str(preds), str(demo), "--json")
    assert code == 0, text
    res = json.loads(text)
    assert res["mAP"] == pytest.approx(1.0)
    assert set(res["AP"]) == {"divider", "ped_crossing", "boundary"}
    for name, ap in res["AP"].items():
        assert list(ap) == ["0.5", "1.0", "1.5"], name
        assert all(v == pytest.approx(1.0) for v in ap.values())
    assert res["frames"] == 160 and res["frames_with_prediction"] == 160 and "by_subset" not in res
    code, text = _run(str(preds), str(demo))
    assert code == 0 and "mAP 100.0" in text and "divider" in text


def test_missing_rows_predict_nothing_and_subsets_pool(demo: Path, tmp_path: Path) -> None:
    """Half the frames predicted perfectly, half without a row: recall stops at 0.5 at precision 1, so AP is
    0.5. Per subset: perfect under hd+sd, nothing under none; pooled over both: 0.5."""
    rows = _gt_rows(demo)
    half = write_predictions(tmp_path / "half.parquet", rows[::2])
    res = evaluate_files(half, demo)
    assert res["frames_with_prediction"] == 80
    assert res["mAP"] == pytest.approx(0.5, abs=0.02)  # frames differ in element counts: about a half

    empty = [dict(r, pred_points=[], pred_class=[], pred_score=[], subset="none") for r in rows]
    both = write_predictions(tmp_path / "both.parquet", [dict(r, subset="sd+hd") for r in rows] + empty)
    code, text = _run(str(both), str(demo), "--by-subset", "--json")
    assert code == 0, text
    res = json.loads(text)
    assert list(res["by_subset"]) == ["none", "hd+sd"]  # canonical names, the paper's row order
    assert res["by_subset"]["hd+sd"]["mAP"] == pytest.approx(1.0)
    assert res["by_subset"]["none"]["mAP"] == 0.0
    assert res["mAP"] == pytest.approx(0.5)
    code, text = _run(str(both), str(demo), "--by-subset")
    assert code == 0 and "HD  | SD  | Sat | SDr |   ped |   div |   bou |  mean" in text, text
    table = [line for line in text.splitlines() if line.count("|") == 7]
    assert len(table) == 3 and table[-1].split("|")[-1].strip() == "100.0"


def test_a_shift_of_0_7_m_on_real_elements(demo: Path, tmp_path: Path) -> None:
    """Every element moved 0.7 m sideways: its Chamfer distance to itself is at most 0.7 m, so it counts at
    1.0 and 1.5 m; at 0.5 m only the elements that run along the shift survive."""
    res = evaluate_files(write_predictions(tmp_path / "s.parquet", _gt_rows(demo, (0.0, 0.7))), demo)
    for name, ap in res["AP"].items():
        assert ap["1.5"] == pytest.approx(1.0, abs=0.02), name
        assert ap["1.0"] >= 0.95, name
        assert ap["0.5"] < 0.6, name


def test_errors_are_one_line_and_exit_1(demo: Path, tmp_path: Path) -> None:
    rows = _gt_rows(demo)
    stranger = write_predictions(tmp_path / "x.parquet", rows[:3] + [dict(rows[0], log_id="not-a-log")])
    code, text = _run(str(stranger), str(demo))
    assert code == 1 and "not in" in text and "not-a-log" in text and len(text.strip().splitlines()) == 1

    code, text = _run(str(write_predictions(tmp_path / "p.parquet", rows)), str(demo), "--planning")
    assert code == 1 and "ego_future" in text and len(text.strip().splitlines()) == 1

    mixed = write_predictions(tmp_path / "m.parquet", [dict(r, subset="hd") for r in rows[:5]]
                              + [dict(r, subset="none") for r in rows[:5]])
    code, text = _run(str(mixed), str(demo))
    assert code == 1 and "--by-subset" in text

    code, text = _run(str(write_predictions(tmp_path / "n.parquet", rows[:5])), str(demo), "--by-subset")
    assert code == 1 and "subset column" in text

    dup = write_predictions(tmp_path / "d.parquet", rows[:2] + rows[:1])
    code, text = _run(str(dup), str(demo))
    assert code == 1 and "second row" in text

    bad = dict(rows[0], pred_class=[7] + list(rows[0]["pred_class"][1:]))
    code, text = _run(str(write_predictions(tmp_path / "c.parquet", [bad])), str(demo))
    assert code == 1 and "pred_class 7" in text

    one_point = dict(rows[0], pred_points=[np.zeros((1, 2))], pred_class=[0], pred_score=[0.5])
    code, text = _run(str(write_predictions(tmp_path / "o.parquet", [one_point])), str(demo))
    assert code == 1 and "at least 2" in text

    pq.write_table(pa.table({"log_id": ["a"], "timestamp_ns": [1]}), tmp_path / "cols.parquet")
    code, text = _run(str(tmp_path / "cols.parquet"), str(demo))
    assert code == 1 and "missing column(s) pred_points, pred_class, pred_score" in text

    code, text = _run(str(tmp_path / "nope.parquet"), str(demo))
    assert code == 1 and "no such predictions file" in text

    code, text = _run(str(write_predictions(tmp_path / "p2.parquet", rows)), str(demo), "--split", "val")
    assert code == 1 and "no frame has split 'val'" in text


def test_wider_numeric_types_are_accepted(demo: Path, tmp_path: Path) -> None:
    rows = _gt_rows(demo)[:10]
    table = pa.table({
        "log_id": [r["log_id"] for r in rows],
        "timestamp_ns": pa.array([r["timestamp_ns"] for r in rows], pa.int64()),
        "pred_points": pa.array([[e.tolist() for e in r["pred_points"]] for r in rows],
                                pa.list_(pa.list_(pa.list_(pa.float64())))),
        "pred_class": pa.array([r["pred_class"] for r in rows], pa.list_(pa.int32())),
        "pred_score": pa.array([r["pred_score"] for r in rows], pa.list_(pa.float64())),
    })
    pq.write_table(table, tmp_path / "wide.parquet")
    res = evaluate_files(tmp_path / "wide.parquet", demo)
    assert res["frames_with_prediction"] == 10 and res["frames"] == 160


def test_eval_has_help() -> None:
    result = runner.invoke(app, ["eval", "--help"])
    assert result.exit_code == 0 and "Usage" in result.output
    for flag in ("--by-subset", "--planning", "--json", "--split", "--verbose", "--quiet"):
        assert flag in result.output, flag
