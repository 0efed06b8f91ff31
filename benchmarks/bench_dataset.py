"""Dataset decode + collate samples/s per core (batch 8) and MCAP write frames/s, each against a naive
baseline in the same run, on the real demo shards.

    .venv/bin/python benchmarks/bench_dataset.py [--rounds 7] [--epochs 3]

Everything runs in one process on one core (torch and OpenCV limited to one thread). Each figure is the
best of ``--rounds`` rounds (the median beside it): a shared machine's load only ever slows a round down.

- read, priorkit: ``PriorDataset`` (all four priors, decoded images, Q = 20) + ``collate_priors`` over
  the demo's Parquet shards, in order, batch 8, one row group cached (so every epoch reads and decodes
  every row group again); the per-process state (open files, decoded row groups, sha256 checks) is
  dropped before every round. The
  same over the demo converted to MCAP is reported beside it, and over 256 synthetic frames with every
  prior and the ground truth present (the demo has SD only, about 2 polylines a frame).
- read, baseline "naive-pylist": the shard table read once, then per sample ``table.slice(i, 1).to_pylist()``,
  tensors built from Python lists, PNG/JPEG decoded with PIL, the ground truth resampled element by
  element with ``np.interp``, and a collate that pads with per-sample ``torch`` copies.
- write, priorkit: ``write_mcap_shard`` of each demo shard (Foxglove protobuf messages, zstd chunks,
  full index, atomic rename). Also on 256 synthetic frames with every prior present (HD, SD, GT,
  satellite JPEG/PNG, SD raster) for the heavier case.
- write, baseline "naive-jsonl": per row ``to_pylist()`` + ``json.dumps`` (images base64) written as JSON
  lines, zstd-compressed as a whole (no Foxglove schemas, no index).

Targets: >= 2,000 samples/s per core (read) and >= 2,000 frames/s (MCAP write). Not a timed test.
"""

from __future__ import annotations

import argparse
import base64
import importlib.util
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import torch  # noqa: E402

from priorkit.config import load_config  # noqa: E402
from priorkit.pipeline import extract  # noqa: E402
from priorkit.shards.files import sha256_of_file  # noqa: E402
from priorkit.shards.manifest import Manifest, ShardEntry, load_manifest  # noqa: E402
from priorkit.shards.mcap import write_mcap_shard  # noqa: E402
from priorkit.shards.parquet import read_parquet_shard  # noqa: E402
from priorkit.shards.schema import arrow_schema, records_to_table  # noqa: E402
from priorkit.torch import PriorDataset, collate_priors  # noqa: E402

BATCH = 8
Q = 20


CPU_RATES: dict[int, float] = {}


def _best(fn: Callable[[], int], rounds: int) -> tuple[float, float]:
    """(best, median) wall-clock items/s of ``fn`` (returns the items it processed); the best rate by
    this process's CPU time is kept in ``CPU_RATES[id(fn)]`` (a shared machine steals wall time)."""
    rates, cpu = [], []
    for _ in range(rounds):
        t0, c0 = time.perf_counter(), time.process_time()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
        cpu.append(n / max(time.process_time() - c0, 1e-9))
    CPU_RATES[id(fn)] = max(cpu)
    return max(rates), statistics.median(rates)


def _timed(fn: Callable[[], int], rounds: int) -> tuple[float, float, float]:
    best, median = _best(fn, rounds)
    return best, median, CPU_RATES[id(fn)]


# ------------------------------------------------------------------------------------------ read
def _priorkit_epoch(ds: PriorDataset, epochs: int) -> Callable[[], int]:
    def run() -> int:
        ds._local = None  # cold per-process state: reopen, re-verify, re-decode
        n = 0
        for _ in range(epochs):
            for s in range(0, len(ds), BATCH):
                batch = collate_priors([ds[i] for i in range(s, min(s + BATCH, len(ds)))])
                n += batch["present"].shape[0]
        return n

    return run


def _naive_resample(coords: np.ndarray, q: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(coords, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0, cum[-1], q)
    return np.stack([np.interp(t, cum, coords[:, 0]), np.interp(t, cum, coords[:, 1])], -1)


def _naive_image(data: bytes | None, h: int, w: int) -> torch.Tensor:
    from PIL import Image

    if data is None:
        return torch.zeros(3, h, w, dtype=torch.uint8)
    return torch.tensor(np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))).permute(2, 0, 1)


def _naive_sample(row: dict[str, Any], p: int, h: int, w: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    pres = row["present"]
    for src in ("hd", "sd"):
        pts = torch.tensor(row[f"{src}_points"], dtype=torch.float32).reshape(-1, p, 2)
        out[f"{src}_points"] = pts
        out[f"{src}_class"] = torch.tensor(row[f"{src}_class"], dtype=torch.int64)
        out[f"{src}_mask"] = torch.ones(pts.shape[0], dtype=torch.bool) & pres[src]
    for src in ("satellite", "sd_raster"):
        out[src] = _naive_image(row[src], h, w)
    gts = [torch.tensor(_naive_resample(np.asarray(e, np.float64), Q), dtype=torch.float32) for e in row["gt_points"]]
    out["gt_points"] = torch.stack(gts) if gts else torch.zeros(0, Q, 2)
    out["gt_class"] = torch.tensor(row["gt_class"], dtype=torch.int64)
    out["present"] = torch.tensor([pres[k] for k in ("hd", "sd", "satellite", "sd_raster")])
    out["gt_present"] = torch.tensor(pres["gt"])
    out["frame_index"], out["log_id"] = row["frame_index"], row["log_id"]
    return out


def _naive_collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in ("hd_points", "sd_points", "gt_points", "hd_class", "sd_class", "gt_class"):
        n = max(s[key].shape[0] for s in samples)
        padded = []
        for s in samples:
            t = s[key]
            pad = torch.zeros((n - t.shape[0], *t.shape[1:]), dtype=t.dtype)
            padded.append(torch.cat([t, pad]))
        out[key] = torch.stack(padded)
    for key in ("satellite", "sd_raster", "present", "gt_present"):
        out[key] = torch.stack([s[key] for s in samples])
    return out


def _naive_epoch(paths: list[Path], epochs: int) -> Callable[[], int]:
    def run() -> int:
        n = 0
        for _ in range(epochs):
            for path in paths:
                table, md = read_parquet_shard(path)
                p = md["window"]["points_per_polyline"]
                h, w = md["window"]["height_px"], md["window"]["width_px"]
                for s in range(0, table.num_rows, BATCH):
                    rows = [table.slice(i, 1).to_pylist()[0] for i in range(s, min(s + BATCH, table.num_rows))]
                    batch = _naive_collate([_naive_sample(r, p, h, w) for r in rows])
                    n += batch["present"].shape[0]
        return n

    return run


# ------------------------------------------------------------------------------------------ write
def _mcap_write(tables: list[tuple[Any, dict]], out: Path) -> Callable[[], int]:
    def run() -> int:
        n = 0
        for i, (table, md) in enumerate(tables):
            write_mcap_shard(table, md, out / f"w{i}.mcap")
            n += table.num_rows
        return n

    return run


def _jsonl_write(tables: list[tuple[Any, dict]], out: Path) -> Callable[[], int]:
    import zstandard

    def run() -> int:
        n = 0
        for i, (table, md) in enumerate(tables):
            lines = []
            for s in range(table.num_rows):
                row = table.slice(s, 1).to_pylist()[0]
                for k in ("satellite", "sd_raster"):
                    if row[k] is not None:
                        row[k] = base64.b64encode(row[k]).decode()
                lines.append(json.dumps(row))
            blob = zstandard.ZstdCompressor().compress(("\n".join(lines) + "\n").encode())
            (out / f"w{i}.jsonl.zst").write_bytes(blob)
            n += table.num_rows
        return n

    return run


def _mcap_dir(src: Path, dst: Path) -> Path:
    """The demo's shards converted to MCAP, with their manifest."""
    dst.mkdir(parents=True)
    m = load_manifest(src)
    out = Manifest(config_hash=m.config_hash, priorkit_version=m.priorkit_version, schema_version=m.schema_version)
    for e in m.shards.values():
        table, md = read_parquet_shard(src / e.name)
        path = dst / e.name.replace(".parquet", ".mcap")
        write_mcap_shard(table, md, path)
        out.add(ShardEntry(**{**e.__dict__, "name": path.name, "format": "mcap", "sha256": sha256_of_file(path),
                              "bytes": path.stat().st_size}))
    out.save(dst)
    return dst


def _shardgen() -> Any:
    spec = importlib.util.spec_from_file_location("shardgen", REPO / "tests" / "shards" / "conftest.py")
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    return gen


def _synthetic_tables(n: int) -> list[tuple[Any, dict]]:
    gen = _shardgen()
    md = gen.metadata_for("synthetic-log")
    return [(records_to_table(gen.make_records(n, seed=1, all_present=True), arrow_schema(gen.P, md)), md)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--epochs", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        demo = tmp / "demo"
        extract(load_config(REPO / "examples/pittsburgh/demo.toml"), demo)
        paths = sorted(demo / e.name for e in load_manifest(demo).shards.values())
        mcap = _mcap_dir(demo, tmp / "demo-mcap")
        # one cached row group: reading in order, every epoch decodes every row group again
        kw = dict(priors=("hd", "sd", "satellite", "sd_raster"), decode_images=True, gt_points=Q, cache_row_groups=1)
        ds = PriorDataset(demo, **kw)
        ds_mcap = PriorDataset(mcap, **kw)
        frames = len(ds)
        read_pk, read_pk_med, read_pk_cpu = _timed(_priorkit_epoch(ds, args.epochs), args.rounds)
        read_mc, read_mc_med, read_mc_cpu = _timed(_priorkit_epoch(ds_mcap, args.epochs), args.rounds)
        read_nv, read_nv_med, read_nv_cpu = _timed(_naive_epoch(paths, 1), max(2, args.rounds // 2))
        gen = _shardgen()
        heavy_dir = tmp / "heavy"
        gen.write_shard_dir(heavy_dir, {"synthetic-log": gen.make_records(256, seed=1, all_present=True)},
                            frames_per_shard=1000)
        ds_heavy = PriorDataset(heavy_dir, **kw)
        heavy_paths = sorted(heavy_dir.glob("*.parquet"))
        read_hv, _, read_hv_cpu = _timed(_priorkit_epoch(ds_heavy, 1), args.rounds)
        read_hv_nv, _, read_hv_nv_cpu = _timed(_naive_epoch(heavy_paths, 1), max(2, args.rounds // 2))
        tables = [read_parquet_shard(p) for p in paths]
        wdir = tmp / "w"
        wdir.mkdir()
        write_pk, write_pk_med, write_pk_cpu = _timed(_mcap_write(tables, wdir), args.rounds)
        write_nv, write_nv_med, write_nv_cpu = _timed(_jsonl_write(tables, wdir), args.rounds)
        heavy = _synthetic_tables(256)
        write_hv, write_hv_med, write_hv_cpu = _timed(_mcap_write(heavy, wdir), args.rounds)
        write_hv_nv, _, write_hv_nv_cpu = _timed(_jsonl_write(heavy, wdir), max(2, args.rounds // 2))
    result = {
        "frames": frames,
        "batch": BATCH,
        "read_samples_per_s_per_core": {
            "priorkit_parquet": round(read_pk), "priorkit_parquet_median": round(read_pk_med),
            "priorkit_parquet_by_cpu_time": round(read_pk_cpu),
            "priorkit_mcap": round(read_mc), "priorkit_mcap_median": round(read_mc_med),
            "priorkit_mcap_by_cpu_time": round(read_mc_cpu),
            "naive_pylist": round(read_nv), "naive_pylist_median": round(read_nv_med),
            "naive_pylist_by_cpu_time": round(read_nv_cpu),
            "ratio_parquet_vs_naive": round(read_pk / read_nv, 1),
            "priorkit_all_present_256": round(read_hv), "priorkit_all_present_256_by_cpu_time": round(read_hv_cpu),
            "naive_pylist_all_present_256": round(read_hv_nv),
            "naive_pylist_all_present_256_by_cpu_time": round(read_hv_nv_cpu),
            "ratio_all_present_vs_naive": round(read_hv / read_hv_nv, 1),
            "target": 2000, "meets_target": read_pk >= 2000,
        },
        "mcap_write_frames_per_s": {
            "priorkit_demo": round(write_pk), "priorkit_demo_median": round(write_pk_med),
            "priorkit_demo_by_cpu_time": round(write_pk_cpu),
            "naive_jsonl_demo": round(write_nv), "naive_jsonl_demo_median": round(write_nv_med),
            "naive_jsonl_demo_by_cpu_time": round(write_nv_cpu),
            "ratio_demo_vs_naive": round(write_pk / write_nv, 2),
            "priorkit_all_present_256": round(write_hv), "priorkit_all_present_256_median": round(write_hv_med),
            "priorkit_all_present_256_by_cpu_time": round(write_hv_cpu),
            "naive_jsonl_all_present_256": round(write_hv_nv),
            "naive_jsonl_all_present_256_by_cpu_time": round(write_hv_nv_cpu),
            "ratio_all_present_vs_naive": round(write_hv / write_hv_nv, 2),
            "target": 2000, "meets_target": write_pk >= 2000,
        },
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
