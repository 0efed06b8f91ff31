"""``priorkit eval --planning``: planned trajectories against the shards' ego_future (schema v1.1), on the
real demo log: hand-worked offsets give known L2, invalid waypoints are left out, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import priorkit
from priorkit.cli import app
from priorkit.eval import EvalError, evaluate_files, evaluate_planning, planning_l2

ROOT = Path(__file__).resolve().parents[2]
LOG = ROOT / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
runner = CliRunner()


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("plan")
    cfg = tmp / "run.toml"
    cfg.write_text(f'[frames]\nsource = "av2"\nlogs = ["{LOG}"]\nrate_hz = 2.0\n[hd]\n')
    assert priorkit.extract(priorkit.load_config(cfg), tmp / "out").ok
    return tmp / "out"


def _truth(shards: Path) -> list[dict]:
    rows = []
    for p in sorted(shards.glob("*.parquet")):
        rows += pq.read_table(p, columns=["log_id", "timestamp_ns", "ego_future", "ego_future_valid"]).to_pylist()
    return rows


def _write(path: Path, rows: list[dict], plans: list[np.ndarray]) -> Path:
    table = pa.table({
        "log_id": [r["log_id"] for r in rows],
        "timestamp_ns": pa.array([r["timestamp_ns"] for r in rows], pa.int64()),
        "pred_ego_future": pa.array([p.tolist() for p in plans], pa.list_(pa.list_(pa.float32(), 2))),
    })
    pq.write_table(table, path)
    return path


def test_a_constant_3_4_offset_is_5_m_at_every_horizon(shards: Path, tmp_path: Path) -> None:
    rows = _truth(shards)
    plans = [np.asarray(r["ego_future"]) + [3.0, 4.0] for r in rows]
    res = evaluate_planning(_write(tmp_path / "p.parquet", rows, plans), shards)
    assert res["frames"] == len(rows) == 33 and res["waypoints"] == 6 and res["rate_hz"] == 2.0
    for key in ("1s", "2s", "3s", "avg"):
        assert res["L2"][key] == pytest.approx(5.0, abs=1e-5) and res["L2_at"][key] == pytest.approx(5.0, abs=1e-5)


def test_growing_error_with_the_log_end_left_out(shards: Path, tmp_path: Path) -> None:
    """Waypoint k off by k metres; the last frames' waypoints past the log's end are invalid and not counted."""
    rows = _truth(shards)
    plans = [np.asarray(r["ego_future"]) + np.column_stack([np.arange(1, 7), np.zeros(6)]) for r in rows]
    res = evaluate_planning(_write(tmp_path / "g.parquet", rows, plans), shards)
    valid = np.array([r["ego_future_valid"] for r in rows])
    assert not valid.all() and valid[0].all()  # the log ends inside the last frames' 3 s
    err = np.broadcast_to(np.arange(1, 7, dtype=float), valid.shape)
    expect = planning_l2(err[..., None] * [1.0, 0.0], np.zeros(valid.shape + (2,)), valid)
    assert res["L2"] == pytest.approx(expect)
    # by hand at 1 s: a frame with both of its first waypoints valid has (1 + 2) / 2 = 1.5, one with only
    # the first 1.0 (frames with none are left out); at 3 s alone (UniAD) the error is 6 wherever valid
    n2 = int(valid[:, 1].sum())
    n1 = int((valid[:, 0] & ~valid[:, 1]).sum())
    assert n1 == 1 and res["L2"]["1s"] == pytest.approx((1.5 * n2 + 1.0 * n1) / (n1 + n2))
    assert res["L2_at"]["3s"] == pytest.approx(6.0)


def test_cli_planning_alone_and_with_the_map(shards: Path, tmp_path: Path) -> None:
    rows = _truth(shards)
    path = _write(tmp_path / "c.parquet", rows, [np.asarray(r["ego_future"]) for r in rows])
    result = runner.invoke(app, ["eval", str(path), str(shards), "--planning", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["planning"]["L2"]["3s"] == pytest.approx(0.0, abs=1e-6) and "AP" not in out
    text = runner.invoke(app, ["eval", str(path), str(shards), "--planning"])
    assert text.exit_code == 0 and "planning L2 (m) over 33 frame(s)" in text.stdout and "ST-P3 / VAD" in text.stdout
    # a file with map predictions too: both scores
    gt = []
    for p in sorted(shards.glob("*.parquet")):
        gt += pq.read_table(p, columns=["gt_points", "gt_class"]).to_pylist()
    both = pq.read_table(path).append_column(
        "pred_points", pa.array([g["gt_points"] for g in gt], pa.list_(pa.list_(pa.list_(pa.float32(), 2))))
    ).append_column("pred_class", pa.array([g["gt_class"] for g in gt], pa.list_(pa.int8()))).append_column(
        "pred_score", pa.array([[1.0] * len(g["gt_class"]) for g in gt], pa.list_(pa.float32()))
    )
    pq.write_table(both, tmp_path / "both.parquet")
    res = evaluate_files(tmp_path / "both.parquet", shards, planning=True)
    assert res["mAP"] == pytest.approx(1.0) and res["planning"]["frames"] == 33


def test_errors(shards: Path, tmp_path: Path) -> None:
    rows = _truth(shards)
    short = _write(tmp_path / "s.parquet", rows[:2], [np.zeros((4, 2))] * 2)
    with pytest.raises(EvalError, match="plans 4 waypoints, the shards' ego_future has 6"):
        evaluate_planning(short, shards)
    stranger = _write(tmp_path / "x.parquet", [dict(rows[0], log_id="nope")], [np.zeros((6, 2))])
    with pytest.raises(EvalError, match="not a frame of"):
        evaluate_planning(stranger, shards)
    pq.write_table(pa.table({"log_id": ["a"], "timestamp_ns": [1]}), tmp_path / "n.parquet")
    with pytest.raises(EvalError, match="needs a pred_ego_future column"):
        evaluate_planning(tmp_path / "n.parquet", shards)
