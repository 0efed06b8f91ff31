"""Schema v1.1 in priorkit.torch: the ego state and sample token in a Dataset item and the batch (same names
as the shard columns), PriorStore.get_token on the synthetic nuScenes shards, and v1.0 shards still read
(ego state absent, with the reason)."""

from __future__ import annotations

import json
import pickle
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

import priorkit
from priorkit.errors import MissingSampleError
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import MANIFEST_NAME
from priorkit.shards.parquet import write_parquet_shard
from priorkit.shards.schema import NO_EGO_IN_V1_0
from priorkit.shards.validate import validate_dir
from priorkit.torch import PriorDataset, PriorStore, collate_priors

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data"))
from ego_fixtures import as_v1_0, make_nuscenes_module  # noqa: E402
EGO_KEYS = ("ego_future", "ego_future_valid", "ego_velocity", "ego_acceleration", "ego_yaw_rate", "command")


@pytest.fixture(scope="module")
def nuscenes_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("torch-nuscenes")
    dataroot = make_nuscenes_module().make_nuscenes(tmp / "nuscenes")
    cfg = tmp / "run.toml"
    cfg.write_text(f'[frames]\nsource = "nuscenes"\nlogs = ["{dataroot}"]\nnuscenes_version = "v1.0-mini"\n[hd]\n')
    report = priorkit.extract(priorkit.load_config(cfg), tmp / "out")
    assert report.ok, report
    return tmp / "out"


def test_item_and_batch_carry_the_ego_state_under_the_column_names(nuscenes_out: Path) -> None:
    ds = PriorDataset(nuscenes_out, priors=("hd",))
    rows = pq.read_table(sorted(nuscenes_out.glob("*.parquet"))[0]).to_pylist()
    item = ds[3]
    row = next(r for r in rows if r["frame_index"] == item["frame_index"] and r["log_id"] == item["log_id"])
    assert item["sample_token"] == row["sample_token"] is not None
    np.testing.assert_array_equal(item["ego_future"].numpy(), np.asarray(row["ego_future"], np.float32))
    assert item["ego_future"].shape == (6, 2) and item["ego_future"].dtype == torch.float32
    assert item["ego_future_valid"].tolist() == row["ego_future_valid"]
    np.testing.assert_array_equal(item["ego_velocity"].numpy(), np.asarray(row["ego_velocity"], np.float32))
    np.testing.assert_array_equal(item["ego_acceleration"].numpy(), np.asarray(row["ego_acceleration"], np.float32))
    assert float(item["ego_yaw_rate"]) == pytest.approx(row["ego_yaw_rate"])
    assert item["command"] == row["command"] == "go_straight" and bool(item["ego_present"])
    batch = collate_priors([ds[i] for i in range(4)])
    assert batch["ego_future"].shape == (4, 6, 2) and batch["ego_future_valid"].shape == (4, 6)
    assert batch["ego_velocity"].shape == (4, 2) and batch["ego_acceleration"].shape == (4, 2)
    assert batch["ego_yaw_rate"].shape == (4,) and batch["ego_present"].tolist() == [True] * 4
    assert batch["command"] == ["go_straight"] * 4 and len(batch["sample_token"]) == 4
    for key in EGO_KEYS:
        assert key in item and key in batch


def test_get_token_returns_the_key_frame(nuscenes_out: Path) -> None:
    store = PriorStore(nuscenes_out, priors=("hd",))
    assert len(store.sample_tokens) == 2 * make_nuscenes_module().KEYFRAMES
    sample = store.get_token("sample-1-007")
    assert sample["log_id"] == "scene-0103" and sample["frame_index"] == 7
    assert sample["sample_token"] == "sample-1-007"
    same = store.get(sample["log_id"], sample["timestamp_ns"])
    assert torch.equal(same["ego_future"], sample["ego_future"]) and torch.equal(same["hd_points"], sample["hd_points"])
    with pytest.raises(MissingSampleError) as info:
        store.get_token("sample-9-999")
    assert "sample-9-999" in str(info.value) and "40 nuScenes sample token" in str(info.value)
    assert isinstance(info.value, KeyError) and info.value.sample_token == "sample-9-999"
    assert pickle.loads(pickle.dumps(info.value)).sample_token == "sample-9-999"
    back = pickle.loads(pickle.dumps(store))  # workers: the token index travels
    assert back.get_token("sample-0-000")["frame_index"] == 0


def test_a_store_without_tokens_says_why(tmp_path: Path) -> None:
    cfg = tmp_path / "run.toml"
    log = ROOT / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
    cfg.write_text(f'[frames]\nsource = "av2"\nlogs = ["{log}"]\nrate_hz = 1.0\n')
    assert priorkit.extract(priorkit.load_config(cfg), tmp_path / "out").ok
    store = PriorStore(tmp_path / "out")
    with pytest.raises(MissingSampleError, match="holds no sample token"):
        store.get_token("abc")


def test_v1_0_shards_read_with_the_ego_state_absent(nuscenes_out: Path, tmp_path: Path) -> None:
    old = as_v1_0(nuscenes_out, tmp_path / "v10")
    assert "ego_future" not in pq.read_schema(sorted(old.glob("*.parquet"))[0]).names
    report = validate_dir(old)
    assert report.ok, report.lines()
    item = PriorDataset(old, priors=("hd",))[0]
    assert item["ego_future"].shape == (0, 2) and not bool(item["ego_present"])
    assert item["ego_absent_reason"] == NO_EGO_IN_V1_0 and item["sample_token"] is None
    batch = collate_priors([item, PriorDataset(nuscenes_out, priors=("hd",))[0]])  # v1.0 and v1.1 together
    assert batch["ego_future"].shape == (2, 6, 2) and batch["ego_future_valid"][0].tolist() == [False] * 6
    assert batch["ego_present"].tolist() == [False, True]
    store = PriorStore(old)
    assert store.get("scene-0061", item["timestamp_ns"])["frame_index"] == item["frame_index"]
    with pytest.raises(MissingSampleError, match="schema v1.0"):
        store.get_token("sample-0-000")


def test_validate_catches_a_broken_ego_column(nuscenes_out: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(nuscenes_out, bad)
    manifest = json.loads((bad / MANIFEST_NAME).read_text())
    entry = manifest["shards"][0]
    path = bad / entry["name"]
    table = pq.read_table(path)
    import pyarrow as pa

    cmd = pa.array(["sharp_left"] * table.num_rows, pa.string())
    table = table.set_column(table.schema.get_field_index("command"), table.schema.field("command"), cmd)
    write_parquet_shard(table, path)
    entry["sha256"], entry["bytes"] = sha256_of_file(path), path.stat().st_size
    (bad / MANIFEST_NAME).write_text(json.dumps(manifest))
    report = validate_dir(bad)
    assert not report.ok and any("sharp_left" in line for line in report.lines())
