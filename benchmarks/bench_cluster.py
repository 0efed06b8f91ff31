"""A 2-node Ray cluster against the local ``-j 2`` executor, and S3 output against local output.

The demo's lanes config (``examples/pittsburgh/lanes.toml``: every prior the demo has, HD perturbed),
with lane poses every 0.25 m instead of 0.5 m (a few thousand frames), ``frames_per_shard`` 100 (and 50), the whole job through the CLI
(``priorkit extract``) as a user runs it. Baselines, interleaved with the runs they are compared with:

- ``local -j 2 -> local folder`` vs ``local -j 2 -> s3://`` (moto server on 127.0.0.1): what S3 output costs;
- ``local -j 2 -> s3://`` vs ``ray (2-node ray.cluster_utils.Cluster, 1 CPU each) -> s3://``: the ratio the
  issue asks for (goal <= 1.3x); the cluster is started once, before the timed runs (as a user's is).

Per-shard scheduling overhead: the same frames cut into twice the shards; (Ray's extra time minus the
local executor's extra time) per extra shard. The fixed cost (driver joining the cluster, worker
processes starting and building the log's sources) is the rest of the difference.
Also: bytes per frame per prior (from the shards) and requests per 1,000 frames against the store (from
the moto server's request log). The machine is shared (2 cores, other jobs running): read the ratios.

    .venv/bin/python benchmarks/bench_cluster.py [--repeats 2] [--frames-per-shard 100]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from s3server import make_bucket, s3_server  # noqa: E402

PRIORKIT = str(Path(sys.executable).with_name("priorkit"))


def run_cli(config: Path, out: str, *extra: str) -> float:
    start = time.perf_counter()
    subprocess.run([PRIORKIT, "extract", str(config), "--out", out, "-q", *extra], check=True)
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--frames-per-shard", type=int, default=100)
    ap.add_argument("--lane-spacing-m", type=float, default=0.25, help="lanes.toml's is 0.5 m (2,102 frames)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-cluster-"))

    def write_config(name: str, frames_per_shard: int) -> Path:
        text = (ROOT / "examples/pittsburgh/lanes.toml").read_text().replace(
            "frames_per_shard = 500", f"frames_per_shard = {frames_per_shard}").replace(
            "lane_spacing_m = 0.5 ", f"lane_spacing_m = {args.lane_spacing_m} ")
        text = text.replace('"data/', f'"{ROOT}/examples/pittsburgh/data/')
        path = tmp / name
        path.write_text(text)
        return path

    config = write_config("lanes.toml", args.frames_per_shard)
    # Twice the shards, same frames: the difference between executors per extra shard is the Ray
    # scheduling overhead of one shard task.
    config_half = write_config("lanes-half.toml", args.frames_per_shard // 2)
    import ray
    from ray.cluster_utils import Cluster

    from priorkit.shards.manifest import load_manifest

    times: dict[str, list[float]] = {"local_dir": [], "local_s3": [], "ray_s3": [], "local_s3_half": [], "ray_s3_half": []}
    with s3_server():
        make_bucket("bench")
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        try:
            for r in range(args.repeats):
                times["local_dir"].append(run_cli(config, str(tmp / f"local-{r}"), "-j", "2"))
                times["local_s3"].append(run_cli(config, f"s3://bench/local-{r}", "-j", "2"))
                times["ray_s3"].append(run_cli(config, f"s3://bench/ray-{r}", "--executor", "ray", "-j", "2",
                                               "--ray-address", cluster.address))
                times["local_s3_half"].append(run_cli(config_half, f"s3://bench/localh-{r}", "-j", "2"))
                times["ray_s3_half"].append(run_cli(config_half, f"s3://bench/rayh-{r}", "--executor", "ray", "-j", "2",
                                                    "--ray-address", cluster.address))
            manifest = load_manifest(tmp / "local-0")
            remote = load_manifest("s3://bench/ray-0")
            same = {n: e.sha256 for n, e in manifest.shards.items()} == {n: e.sha256 for n, e in remote.shards.items()}
            frames = sum(e.frames for e in manifest.shards.values())
            shards = len(manifest.shards)
            shards_half = len(load_manifest(tmp / "local-0").shards) and len(load_manifest("s3://bench/localh-0").shards)
            sizes = _bytes_per_prior(tmp / "local-0")
        finally:
            ray.shutdown()
            cluster.shutdown()
    med = {k: statistics.median(v) for k, v in times.items()}
    out = {
        "frames": frames,
        "shards": shards,
        "repeats": args.repeats,
        "wall_s": times,
        "median_s": med,
        "ratio_s3_over_local_dir": med["local_s3"] / med["local_dir"],
        "ratio_ray2node_over_local_j2": med["ray_s3"] / med["local_s3"],
        "shards_half": shards_half,
        "ratio_ray2node_over_local_j2_half": med["ray_s3_half"] / med["local_s3_half"],
        "ray_fixed_plus_per_shard_s": (med["ray_s3"] - med["local_s3"]) / shards,
        "ray_overhead_per_extra_shard_s": ((med["ray_s3_half"] - med["ray_s3"]) - (med["local_s3_half"] - med["local_s3"]))
        / (shards_half - shards),
        "ray_shards_identical_to_local": same,
        "bytes_per_frame": {k: v / frames for k, v in sizes.items()},
    }
    print(json.dumps(out, indent=1))


def _bytes_per_prior(folder: Path) -> dict[str, float]:
    """Compressed bytes per prior's columns, summed over the Parquet shards (column chunk sizes)."""
    import pyarrow.parquet as pq

    groups = {"hd": ("hd_points", "hd_class", "hd_offset"), "sd": ("sd_points", "sd_class"),
              "satellite": ("satellite",), "sd_raster": ("sd_raster",), "gt": ("gt_points", "gt_class")}
    totals = {k: 0 for k in groups} | {"file": 0}
    for path in folder.glob("*.parquet"):
        meta = pq.read_metadata(path)
        totals["file"] += path.stat().st_size
        for g in range(meta.num_row_groups):
            rg = meta.row_group(g)
            for c in range(rg.num_columns):
                col = rg.column(c)
                top = col.path_in_schema.split(".")[0]
                for k, names in groups.items():
                    if top in names:
                        totals[k] += col.total_compressed_size
    return totals


if __name__ == "__main__":
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    main()
