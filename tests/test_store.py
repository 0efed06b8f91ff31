"""priorkit.torch.PriorStore: priors by (log_id, timestamp_ns) on the real demo shards (and the synthetic
two-log folder): exact and nearest lookups equal the PriorDataset item, misses, the key-only index, the LRU
bound, collation and the model, DataLoader workers under fork and spawn."""

from __future__ import annotations

import multiprocessing as mp
import pickle
from pathlib import Path

import numpy as np
import pytest

import torch
from torch.utils.data import DataLoader, Dataset

import priorkit
from priorkit.errors import MissingSampleError, PriorkitError, ShardError
from priorkit.torch import PriorDataset, PriorStore, collate_priors
from priorkit.torch import dataset as dataset_module
from shardgen import load_shardgen

PRIORS = ("hd", "sd", "satellite", "sd_raster")
DEMO = Path(__file__).resolve().parents[1] / "examples" / "pittsburgh" / "demo.toml"




@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("store-demo") / "out"
    report = priorkit.extract(priorkit.load_config(DEMO), out)
    assert report.ok, report
    return out


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    gen = load_shardgen()
    out = tmp_path_factory.mktemp("store-synth") / "out"
    gen.write_shard_dir(
        out,
        {"log-a": gen.make_records(130, seed=1, log_id="log-a"), "log-b": gen.make_records(40, seed=2, log_id="log-b")},
        formats=("parquet", "mcap"),
    )
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert isinstance(b[key], torch.Tensor) and a[key].dtype == b[key].dtype, key
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


# ------------------------------------------------------------------------------------------ lookups
def test_get_equals_the_dataset_item_for_every_frame(demo: Path) -> None:
    ds = PriorDataset(demo, priors=PRIORS, max_polylines=64)
    store = PriorStore(demo, priors=PRIORS, max_polylines=64)
    assert len(store) == len(ds) == 160
    keys = store.keys()
    assert len(keys) == 160 and len(set(keys)) == 160
    for i in range(len(ds)):
        item = ds[i]
        key = (item["log_id"], item["timestamp_ns"])
        assert key in store
        _assert_same(store.get(*key), item)
    # the demo's frames carry the priors: the check compared real data
    assert any(bool(ds[i]["present"][1]) for i in range(len(ds)))
    assert store.timestamps(keys[0][0]).tolist() == sorted(t for _, t in keys)


def test_get_across_logs_and_shards(synth: Path) -> None:
    ds = PriorDataset(synth, format="parquet", max_polylines=8)
    store = PriorStore(synth, max_polylines=8)
    assert store.logs == ["log-a", "log-b"] and len(store) == 170
    for i in (0, 63, 64, 129, 130, 169):
        item = ds[i]
        _assert_same(store.get(item["log_id"], item["timestamp_ns"]), item)


def test_nearest_within_and_outside_the_tolerance(demo: Path) -> None:
    store = PriorStore(demo, priors=("sd",))
    log = store.logs[0]
    ts = store.timestamps(log)
    step = int(np.diff(ts).min())
    t = int(ts[10])
    assert store.nearest(log, t, 0)["timestamp_ns"] == t
    assert store.nearest(log, t + step // 4, step // 2)["timestamp_ns"] == t  # just after
    assert store.nearest(log, t - step // 4, step // 2)["timestamp_ns"] == t  # just before
    assert store.nearest(log, int(ts[0]) - 10**6, 10**6)["frame_index"] == store.get(log, int(ts[0]))["frame_index"]
    assert store.nearest(log, int(ts[-1]) + 5, 5)["timestamp_ns"] == int(ts[-1])
    with pytest.raises(MissingSampleError) as err:
        store.nearest(log, t + step // 4, step // 8)
    assert f"timestamp_ns={t}" in str(err.value) and log in str(err.value) and err.value.nearest_ns == t
    with pytest.raises(MissingSampleError):
        store.nearest(log, int(ts[-1]) + 10**9, 10**8)
    with pytest.raises(ValueError, match="tolerance"):
        store.nearest(log, t, -1)


def test_misses_are_clear_key_errors(demo: Path) -> None:
    store = PriorStore(demo, priors=("sd",))
    log = store.logs[0]
    t = int(store.timestamps(log)[3])
    with pytest.raises(KeyError) as err:
        store.get(log, t + 7)
    exc = err.value
    assert isinstance(exc, MissingSampleError) and isinstance(exc, PriorkitError)
    msg = str(exc)
    assert log in msg and f"timestamp_ns={t + 7}" in msg and f"nearest is at timestamp_ns={t}" in msg
    assert (exc.log_id, exc.timestamp_ns, exc.nearest_ns) == (log, t + 7, t)
    assert pickle.loads(pickle.dumps(exc)).nearest_ns == t
    with pytest.raises(MissingSampleError, match="'no-such-log' is not in"):
        store.get("no-such-log", t)
    with pytest.raises(MissingSampleError, match="not in"):
        store.nearest("no-such-log", t, 10**9)
    assert (log, t + 7) not in store and ("no-such-log", t) not in store


def test_the_index_reads_only_the_key_columns(demo: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("a prior was decoded to build the index")

    monkeypatch.setattr(dataset_module, "_block_from_table", refuse)
    store = PriorStore(demo)
    assert len(store) == 160 and store.cache_info()["row_groups"] == 0 and store.cache_info()["open_files"] == 0
    pickle.dumps(store)


def test_mcap_only_folder_is_refused(tmp_path: Path) -> None:
    gen = load_shardgen()
    gen.write_shard_dir(tmp_path / "out", {"log-a": gen.make_records(10, seed=1, log_id="log-a")}, formats=("mcap",))
    with pytest.raises(ShardError, match="Parquet"):
        PriorStore(tmp_path / "out")


# ------------------------------------------------------------------------------------------ LRU
def test_the_lru_bounds_open_files_and_decoded_row_groups(demo: Path, synth: Path) -> None:
    store = PriorStore(synth, cache_row_groups=1, max_open_files=1, max_polylines=4)
    seen_files, seen_groups = set(), set()
    for log, t in store.keys()[::7]:
        s = store.get(log, t)
        info = store.cache_info()
        assert info["open_files"] <= 1 and info["row_groups"] <= 1, info
        assert s["timestamp_ns"] == t
        local = store._ds._local
        seen_files |= set(local.files)
        seen_groups |= set(local.blocks)
    assert len(seen_files) > 1 and len(seen_groups) > 2  # the lookups did cross files and row groups
    big = PriorStore(demo, cache_row_groups=2, max_open_files=2, priors=("sd",))
    for log, t in big.keys():
        big.get(log, t)
    assert big.cache_info()["row_groups"] == 2 and big.cache_info()["open_files"] == 2
    with pytest.raises(ValueError):
        PriorStore(demo, cache_row_groups=0)


# ------------------------------------------------------------------------------------------ contract
def test_samples_collate_and_feed_the_model(demo: Path) -> None:
    store = PriorStore(demo, priors=PRIORS, max_polylines=64)
    ds = PriorDataset(demo, priors=PRIORS, max_polylines=64)
    keys = store.keys()[60:68]  # across the row-group boundary
    batch = collate_priors([store.get(*k) for k in keys])
    ref = collate_priors([ds[i] for i in range(60, 68)])
    _assert_same(batch, ref)
    from priorkit.model import UMPE, UMPEConfig

    config = UMPEConfig.small()
    model = UMPE(config).eval()
    with torch.no_grad():
        out = model(torch.zeros(len(keys), config.grid.num_tokens, config.channels), batch)
    assert out.x.shape == (len(keys), config.grid.num_tokens, config.channels) and torch.isfinite(out.x).all()


# ------------------------------------------------------------------------------------------ workers
class ByKey(Dataset):
    """A user's own dataset that adds priors by key (module level: picklable under spawn)."""

    def __init__(self, store: PriorStore, keys: list[tuple[str, int]]) -> None:
        self.store, self.keys = store, keys

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int) -> dict:
        log, t = self.keys[i]
        return self.store.nearest(log, t + 1000, 10_000)


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_dataloader_workers_fork_and_spawn(synth: Path, method: str) -> None:
    if method not in mp.get_all_start_methods():
        pytest.skip(f"{method} is not available on this platform")
    store = PriorStore(synth, max_polylines=8, cache_row_groups=2)
    keys = store.keys()[::3]
    store.get(*keys[0])  # the parent opened a file: the workers must not inherit it
    assert store.cache_info()["open_files"] == 1
    loader = DataLoader(
        ByKey(store, keys), batch_size=8, num_workers=2, collate_fn=collate_priors,
        multiprocessing_context=method,
    )
    got = []
    sd = []
    for batch in loader:
        got += list(zip(batch["log_id"], batch["timestamp_ns"].tolist()))
        sd.append(batch["sd_points"].sum().item())
    assert got == keys
    ref = [collate_priors([store.get(*k) for k in keys[s:s + 8]])["sd_points"].sum().item() for s in range(0, len(keys), 8)]
    assert sd == ref
