"""priorkit.torch: the batch contract from real and synthetic shards, Parquet and MCAP alike, padding and
masks, DataLoader workers, the iterable split, corrupt shards, schema versions, SourceDropout."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import torch

from torch.utils.data import DataLoader  # noqa: E402

from priorkit.errors import SchemaError, ShardError  # noqa: E402
from priorkit.shards.files import sha256_of_file  # noqa: E402
from priorkit.shards.manifest import MANIFEST_NAME  # noqa: E402
from priorkit.shards.parquet import read_parquet_shard, write_parquet_shard  # noqa: E402
from priorkit.shards.schema import METADATA_KEY  # noqa: E402
from priorkit.torch import PriorDataset, PriorIterableDataset, SourceDropout, collate_priors  # noqa: E402
from shardgen import load_shardgen




gen = load_shardgen()
PRIORS = ("hd", "sd", "satellite", "sd_raster")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return gen.demo_shard_dir(tmp_path_factory.mktemp("demo") / "out")


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two logs (130 + 40 frames), Parquet and MCAP, presence variety."""
    out = tmp_path_factory.mktemp("synth") / "out"
    gen.write_shard_dir(
        out,
        {"log-a": gen.make_records(130, seed=1, log_id="log-a"), "log-b": gen.make_records(40, seed=2, log_id="log-b")},
        formats=("parquet", "mcap"),
    )
    return out


def _records(synth_seed: int = 1, n: int = 130, log_id: str = "log-a"):
    return gen.make_records(n, seed=synth_seed, log_id=log_id)


# ------------------------------------------------------------------------------------------ contract
def test_demo_batches_follow_the_contract(demo: Path) -> None:
    ds = PriorDataset(demo, priors=PRIORS, max_polylines=64, decode_images=True)
    assert len(ds) == 160
    table, _ = read_parquet_shard(demo / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76-00000.parquet")
    batch = collate_priors([ds[i] for i in range(8)])
    b = 8
    n = batch["sd_points"].shape[1]
    assert batch["sd_points"].shape == (b, n, 11, 2) and batch["sd_points"].dtype == torch.float32
    assert batch["sd_class"].shape == (b, n) and batch["sd_class"].dtype == torch.int64
    assert batch["sd_mask"].shape == (b, n) and batch["sd_mask"].dtype == torch.bool
    # The demo has an HD map: every frame's HD prior is present with real boundaries.
    assert batch["hd_points"].shape[:1] == (b,) and batch["hd_mask"].any(dim=1).all()
    assert bool(batch["present"][:, 0].all()) and bool(batch["gt_present"].all())
    assert set(batch["hd_class"][batch["hd_mask"]].tolist()) == {2}
    for key in ("satellite", "sd_raster"):
        assert batch[key].shape == (b, 3, 200, 100) and batch[key].dtype == torch.uint8
        assert batch[key].is_contiguous()
    assert batch["present"].shape == (b, 4) and batch["present"].dtype == torch.bool
    assert batch["gt_points"].shape[0] == b and batch["gt_points"].shape[2:] == (20, 2)
    assert batch["gt_present"].shape == (b,) and batch["gt_present"].dtype == torch.bool
    assert batch["frame_index"].tolist() == list(range(8)) and batch["timestamp_ns"].dtype == torch.int64
    assert batch["log_id"] == ["adcf7d18-0510-35b0-a2fa-b4cea13a6d76"] * b
    # values: the Parquet row, the PNG decoded as RGB
    present = table.column("present").to_pylist()
    assert batch["present"].tolist() == [[r[k] for k in PRIORS] for r in present[:8]]
    assert not batch["satellite"].any()  # absent ("not configured"): zeros, present false
    for i in range(8):
        row = table.slice(i, 1).to_pylist()[0]
        k = len(row["sd_class"])
        want = np.asarray(row["sd_points"], np.float32).reshape(-1, 11, 2)
        np.testing.assert_array_equal(batch["sd_points"][i, :k].numpy(), want)
        assert batch["sd_mask"][i].sum() == k and batch["sd_class"][i, :k].tolist() == row["sd_class"]
        import cv2

        rgb = cv2.imdecode(np.frombuffer(row["sd_raster"], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        np.testing.assert_array_equal(batch["sd_raster"][i].permute(1, 2, 0).numpy(), rgb)


def test_parquet_and_mcap_give_the_same_samples(synth: Path) -> None:
    a = PriorDataset(synth, format="parquet")
    b = PriorDataset(synth, format="mcap")
    assert len(a) == len(b) == 170
    for i in range(0, 170, 3):
        sa, sb = a[i], b[i]
        assert sa.keys() == sb.keys()
        for k, v in sa.items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, sb[k]), (i, k)
            else:
                assert v == sb[k], (i, k)


def test_padding_masks_and_presence(synth: Path) -> None:
    records = _records()
    ds = PriorDataset(synth, format="parquet")
    idx = list(range(20))
    batch = collate_priors([ds[i] for i in idx])
    for j, i in enumerate(idx):
        r = records[i]
        pres = r.presence()
        assert batch["present"][j].tolist() == [pres[k] for k in PRIORS]
        assert bool(batch["gt_present"][j]) == pres["gt"]
        for src in ("hd", "sd"):
            mask = batch[f"{src}_mask"][j]
            n = getattr(r, src).count if pres[src] else 0
            assert mask[:n].all() and not mask[n:].any()
            assert not batch[f"{src}_points"][j, n:].any() and not batch[f"{src}_class"][j, n:].any()
            if n:
                np.testing.assert_array_equal(batch[f"{src}_points"][j, :n].numpy(), getattr(r, src).points)
        m = r.gt.count if pres["gt"] else 0
        assert batch["gt_mask"][j, :m].all() and not batch["gt_mask"][j, m:].any()
        for e in range(m):  # resampled to Q points: the element's own end points kept
            coords = r.gt.coords[r.gt.offsets[e] : r.gt.offsets[e + 1]]
            np.testing.assert_allclose(batch["gt_points"][j, e, 0].numpy(), coords[0], atol=1e-5)
            np.testing.assert_allclose(batch["gt_points"][j, e, -1].numpy(), coords[-1], atol=1e-5)
        if not pres["satellite"]:
            assert not batch["satellite"][j].any()
    # a present SD prior with N = 0 (every fifth frame): present, no real polyline
    zero = [j for j in idx if records[j].presence()["sd"] and records[j].sd.count == 0]
    assert zero and all(batch["present"][j, 1] and not batch["sd_mask"][j].any() for j in zero)


def test_max_polylines_keeps_the_nearest(synth: Path) -> None:
    records = _records()
    ds = PriorDataset(synth, max_polylines=2)
    for i in range(30):
        s = ds[i]
        r = records[i]
        if r.presence()["sd"] and r.sd.count > 2:
            dist = np.linalg.norm(r.sd.points, axis=-1).min(-1)
            keep = np.sort(np.argsort(dist, kind="stable")[:2])
            np.testing.assert_array_equal(s["sd_points"].numpy(), r.sd.points[keep])
            assert s["sd_mask"].tolist() == [True, True]
        assert s["sd_points"].shape[0] <= 2 and s["hd_points"].shape[0] <= 2


def test_priors_subset_and_undecoded_images(synth: Path) -> None:
    records = _records()
    ds = PriorDataset(synth, priors=("sd", "satellite"), decode_images=False)
    s = ds[4]
    assert "hd_points" not in s and "sd_raster" not in s and "sd_points" in s
    assert s["present"].tolist() == [False, records[4].presence()["sd"], records[4].presence()["satellite"], False]
    sat = records[4].satellite
    assert s["satellite"] == (sat.data if records[4].presence()["satellite"] else None)
    batch = collate_priors([ds[i] for i in range(6)])
    assert isinstance(batch["satellite"], list) and len(batch["satellite"]) == 6
    with pytest.raises(ValueError, match="priors"):
        PriorDataset(synth, priors=("lidar",))


# ------------------------------------------------------------------------------------------ workers
def test_dataloader_with_two_workers(synth: Path) -> None:
    ds = PriorDataset(synth, max_polylines=16)
    ds[0]  # the parent opened files: the workers must not inherit them
    pickle.loads(pickle.dumps(ds))  # nothing unpicklable
    loader = DataLoader(ds, batch_size=8, num_workers=2, collate_fn=collate_priors, shuffle=False)
    got_index, got_sd = [], []
    for batch in loader:
        got_index += list(zip(batch["log_id"], batch["frame_index"].tolist()))
        got_sd.append(batch["sd_points"].sum().item())
    want = [(ds[i]["log_id"], ds[i]["frame_index"]) for i in range(len(ds))]
    assert got_index == want
    ref = [collate_priors([ds[i] for i in range(s, min(s + 8, len(ds)))])["sd_points"].sum().item() for s in range(0, len(ds), 8)]
    assert got_sd == ref


def test_iterable_split_by_rank_and_worker(synth: Path) -> None:
    it = PriorIterableDataset(synth, shuffle=True, seed=5, max_polylines=8)
    n_units = len(it.dataset.units)
    parts = [it.units_for(r, 2, w, 2) for r in range(2) for w in range(2)]
    flat = sorted(u for p in parts for u in p)
    assert flat == list(range(n_units))  # disjoint, complete
    assert parts == [it.units_for(r, 2, w, 2) for r in range(2) for w in range(2)]  # deterministic
    it.set_epoch(1)
    assert sorted(u for r in range(2) for w in range(2) for u in it.units_for(r, 2, w, 2)) == flat
    # two ranks x two DataLoader workers read every frame exactly once
    seen = []
    for rank in range(2):
        ds = PriorIterableDataset(synth, shuffle=True, seed=5, rank=rank, world_size=2, max_polylines=8)
        for batch in DataLoader(ds, batch_size=8, num_workers=2, collate_fn=collate_priors):
            seen += list(zip(batch["log_id"], batch["frame_index"].tolist()))
    assert len(seen) == 170 and len(set(seen)) == 170


def test_even_iterable_gives_every_rank_the_same_number_of_samples(synth: Path) -> None:
    counts, seen = [], []
    for rank in range(3):  # 3 ranks x 2 workers over 170 frames: the plain split is uneven
        ds = PriorIterableDataset(synth, shuffle=True, seed=5, rank=rank, world_size=3, even=True, max_polylines=8)
        plain = PriorIterableDataset(synth, shuffle=True, seed=5, rank=rank, world_size=3, max_polylines=8)
        n = 0
        for batch in DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate_priors):
            n += len(batch["log_id"])
            seen += list(zip(batch["log_id"], batch["frame_index"].tolist()))
        counts.append((n, sum(1 for _ in plain)))
    assert len({n for n, _ in counts}) == 1  # even: every rank the same
    assert len({p for _, p in counts}) > 1  # (and the case is one where the plain split is not)
    assert counts[0][0] == 2 * ds.samples_per_reader(3, 2)
    assert len(set(seen)) == len(seen)  # still disjoint


# ------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("fmt", ["parquet", "mcap"])
def test_corrupt_shard_names_shard_and_row_group(synth: Path, tmp_path: Path, fmt: str) -> None:
    out = gen.copy_dir(synth, tmp_path / "out")
    gen.flip_bytes(out / f"log-a-00000.{fmt}", at=0.5, count=64)
    ds = PriorDataset(out, format=fmt)
    with pytest.raises(ShardError, match=rf"log-a-00000\.{fmt} row group \d"):
        ds[10]
    # the decoders catch it without the sha256 check too (MCAP chunk CRCs; Parquet page decoding)
    if fmt == "mcap":
        with pytest.raises(ShardError, match=r"log-a-00000\.mcap row group \d"):
            for i in range(100):
                PriorDataset(out, format=fmt, verify_sha256=False)[i]
    skipping = PriorDataset(out, format=fmt, skip_corrupt=True)
    samples = [skipping[i] for i in range(len(skipping))]
    assert len(samples) == 170 and skipping.skip_count >= 1
    assert all(s["log_id"] != "log-a" or s["frame_index"] >= 100 for s in samples)
    assert all("log-a-00000" in name for name, _g, _why in skipping.skipped)


@pytest.mark.parametrize("fmt", ["parquet", "mcap"])
def test_truncated_shard(synth: Path, tmp_path: Path, fmt: str) -> None:
    out = gen.copy_dir(synth, tmp_path / "out")
    gen.truncate(out / f"log-b-00000.{fmt}", 0.5)
    with pytest.raises(ShardError, match=rf"log-b-00000\.{fmt}"):
        PriorDataset(out, format=fmt)
    ds = PriorDataset(out, format=fmt, skip_corrupt=True)
    assert len(ds) == 130 and ds.skip_count == 1
    it = PriorIterableDataset(out, format=fmt, skip_corrupt=True)
    assert sum(1 for _ in it) == 130


def _set_version(out: Path, version: str) -> None:
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    for entry in manifest["shards"]:
        if entry["format"] != "parquet":
            continue
        path = out / entry["name"]
        table, md = read_parquet_shard(path)
        md["schema"]["version"] = version
        write_parquet_shard(table.replace_schema_metadata({METADATA_KEY: json.dumps(md).encode()}), path)
        entry["sha256"], entry["bytes"] = sha256_of_file(path), path.stat().st_size
    (out / MANIFEST_NAME).write_text(json.dumps(manifest))


def test_schema_versions(synth: Path, tmp_path: Path) -> None:
    newer_minor = gen.copy_dir(synth, tmp_path / "minor")
    _set_version(newer_minor, "1.42")
    assert len(PriorDataset(newer_minor, format="parquet")) == 170
    newer_major = gen.copy_dir(synth, tmp_path / "major")
    _set_version(newer_major, "2.0")
    with pytest.raises(SchemaError, match=r"log-a-00000\.parquet uses frame schema v2\.0"):
        PriorDataset(newer_major, format="parquet")
    with pytest.raises(SchemaError):  # never skipped: the whole folder needs another priorkit
        PriorDataset(newer_major, format="parquet", skip_corrupt=True)


def test_no_manifest(tmp_path: Path) -> None:
    with pytest.raises(ShardError, match="priorkit extract"):
        PriorDataset(tmp_path)


# ------------------------------------------------------------------------------------------ dropout
def _full_batch(b: int) -> dict:
    return {
        "present": torch.ones(b, 4, dtype=torch.bool),
        "hd_mask": torch.ones(b, 5, dtype=torch.bool),
        "sd_mask": torch.ones(b, 3, dtype=torch.bool),
    }


def test_source_dropout_statistics() -> None:
    b = 40_000
    out = SourceDropout(p=0.3, seed=1)(_full_batch(b))
    dropped = ~out["present"]
    vec = dropped[:, :2].any(1).float().mean().item()
    ras = dropped[:, 2:].any(1).float().mean().item()
    assert abs(vec - 0.3) < 0.01 and abs(ras - 0.3) < 0.01
    for j in range(4):  # the dropped one is chosen uniformly
        assert abs(dropped[:, j].float().mean().item() - 0.15) < 0.01
    assert not (dropped[:, 0] & dropped[:, 1]).any() and not (dropped[:, 2] & dropped[:, 3]).any()
    both = (dropped[:, :2].any(1) & dropped[:, 2:].any(1)).float().mean().item()
    assert abs(both - 0.09) < 0.01  # the encoders draw independently
    # masks follow present; the input is not modified
    assert torch.equal(out["hd_mask"], out["present"][:, :1].expand(-1, 5))
    assert torch.equal(out["sd_mask"], out["present"][:, 1:2].expand(-1, 3))
    # a lone source is dropped with probability p (never with keep_one); absent stays absent
    lone = {"present": torch.tensor([[True, False, False, True]] * b)}
    out = SourceDropout(p=0.3, seed=2)(lone)["present"]
    assert abs((~out[:, 0]).float().mean().item() - 0.3) < 0.01 and not out[:, 1].any() and not out[:, 2].any()
    assert torch.equal(SourceDropout(p=0.3, seed=2, keep_one=True)(lone)["present"], lone["present"])
    assert torch.equal(SourceDropout(p=0.0, seed=0)(_full_batch(8))["present"], torch.ones(8, 4, dtype=torch.bool))
    all_drop = SourceDropout(p=1.0, seed=0)(_full_batch(100))["present"]
    assert (all_drop[:, :2].sum(1) == 1).all() and (all_drop[:, 2:].sum(1) == 1).all()
    with pytest.raises(ValueError):
        SourceDropout(p=1.5)


def test_source_dropout_determinism_and_samples(synth: Path) -> None:
    batch = _full_batch(64)
    a = [SourceDropout(p=0.3, seed=7)(batch)["present"] for _ in range(2)]
    assert torch.equal(a[0], a[1])
    d = SourceDropout(p=0.3, seed=7)
    first, second = d(batch)["present"], d(batch)["present"]
    assert torch.equal(first, a[0]) and not torch.equal(first, second)  # a stream, reproducible
    assert not torch.equal(SourceDropout(p=0.3, seed=8)(batch)["present"], a[0])
    assert torch.equal(batch["present"], torch.ones(64, 4, dtype=torch.bool))  # input untouched
    # on one sample from the Dataset ([4] present, [N] masks), and on its collated batch
    ds = PriorDataset(synth)
    sample = ds[3]
    out = SourceDropout(p=1.0, seed=0)(sample)
    assert out["present"].shape == (4,) and out["present"].sum() <= sample["present"].sum()
    for k, src in enumerate(("hd", "sd")):
        if not out["present"][k]:
            assert not out[f"{src}_mask"].any()
    collated = SourceDropout(p=0.3, seed=0)(collate_priors([ds[i] for i in range(8)]))
    assert collated["present"].shape == (8, 4)


def test_base_package_imports_without_torch() -> None:
    code = (
        "import sys, priorkit, priorkit.shards.mcap, priorkit.shards.validate, priorkit.pipeline\n"
        "assert 'torch' not in sys.modules, 'torch imported by the base package'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_splits_and_mcap_under_two_workers(synth: Path) -> None:
    pq_ds, mc_ds = PriorDataset(synth, format="parquet"), PriorDataset(synth, format="mcap")
    want = [r.split for r in _records()] + [r.split for r in _records(2, 40, "log-b")]
    assert pq_ds.splits == want and mc_ds.splits == want
    loader = DataLoader(mc_ds, batch_size=16, num_workers=2, collate_fn=collate_priors)
    frames = [f for batch in loader for f in batch["frame_index"].tolist()]
    assert frames == list(range(130)) + list(range(40))
