"""Fleet benchmark: K synthetic GPS logs along real Pittsburgh roads through ``priorkit extract``, end to end.

Each log is a drive over the real road graph of examples/pittsburgh/data/pittsburgh.osm.pbf (a random
route over connected OSM ways, tests/data/drive.py), 10 Hz, a smooth random speed profile of 3..16 m/s,
heading noise of 1 degree (sd), seeded per log, written as a GPS log (Parquet: timestamp_ns, lat, lon,
heading_deg clockwise from true north). The run has SD vector + SD raster and (unless ``--no-satellite``)
satellite tiles from a loopback XYZ server with generated tiles (tests/servers.py), fetched first with
``priorkit fetch``. Every measured run is the CLI in a fresh process, one shard per log.

Reported:
- frames/s/core at ``-j 1`` and the ``-j 2`` speed-up, at K logs x F frames;
- peak RSS (the largest process of the run: driver or worker, /usr/bin/time) against K;
- the per-log overhead: a least-squares fit ``T = c + K * (a + b * F)`` over runs at two K and two
  frames per log (``rate_hz`` 10 and 2.5 over the same logs);
- the baseline: the SD stage alone (one long log of K x F frames, SD vector + raster + Parquet, in
  process, sources built once), and the fleet's SD-only frames/s as a fraction of it;
- a per-log breakdown over ``--profile`` logs (read frames, build the log's sources, extract the
  frames, build and write the shard), in process, and the top of a cProfile of the same.

    python benchmarks/bench_fleet.py                       # K = 500 logs x 200 frames (the issue's run)
    python benchmarks/bench_fleet.py --logs 50 --frames 100 --rss-ks 10 50 --no-satellite
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import os
import pstats
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data"))
sys.path.insert(0, str(ROOT / "tests"))

from drive import drive_poses  # noqa: E402

from priorkit.geometry.projection import av2_city_crs, transverse_mercator_crs  # noqa: E402
from priorkit.sources.osm import project_roads, read_osm_roads  # noqa: E402

OSM = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"
PRIORKIT = Path(sys.executable).parent / "priorkit"
RATE_HZ = 10.0


# ----------------------------------------------------------------------------------------- the fleet


def fleet_drive(network, n_frames: int, seed: int) -> np.ndarray:
    """[n_frames, 3] (x_m, y_m, heading-free yaw_rad) of one drive at 10 Hz along real roads."""
    rng = np.random.default_rng(seed)
    # A smooth speed profile: an Ornstein-Uhlenbeck process around 9 m/s, clipped to 3..16 m/s.
    v = np.empty(n_frames)
    v[0] = rng.uniform(4.0, 14.0)
    for k in range(1, n_frames):
        v[k] = v[k - 1] + 0.05 * (9.0 - v[k - 1]) + rng.normal(0.0, 0.3)
    v = np.clip(v, 3.0, 16.0)
    s = np.concatenate([[0.0], np.cumsum(v[:-1] / RATE_HZ)])
    spacing = 0.5
    path = drive_poses(network, int(math.ceil(s[-1] / spacing)) + 4, spacing_m=spacing, seed=seed)
    arc = np.arange(path.shape[0]) * spacing
    x = np.interp(s, arc, path[:, 0])
    y = np.interp(s, arc, path[:, 1])
    yaw = np.interp(s, arc, np.unwrap(path[:, 2]))
    return np.column_stack([x, y, yaw])


def write_fleet(folder: Path, k: int, n_frames: int) -> float:
    """Write k GPS logs ``log_0000.parquet`` ... into folder; returns the seconds it took."""
    t0 = time.perf_counter()
    crs = av2_city_crs("PIT")
    network = project_roads(read_osm_roads(OSM), crs)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(k):
        poses = fleet_drive(network, n_frames, seed=1000 + i)
        lon, lat = crs.to_lonlat(poses[:, 0], poses[:, 1])
        gamma = crs.meridian_convergence_rad(lon, lat)
        rng = np.random.default_rng(i)
        heading = (np.degrees(math.pi / 2 - poses[:, 2] + gamma) + rng.normal(0.0, 1.0, n_frames)) % 360.0
        t = 1_700_000_000_000_000_000 + i * 3_600_000_000_000 + np.arange(n_frames, dtype=np.int64) * 100_000_000
        pq.write_table(pa.table({"timestamp_ns": t, "lat": lat, "lon": lon, "heading_deg": heading}),
                       folder / f"log_{i:04d}.parquet")
    return time.perf_counter() - t0


def subset(fleet: Path, root: Path, k: int) -> Path:
    """A folder of symlinks to the first k logs."""
    out = root / f"K{k}"
    out.mkdir(parents=True, exist_ok=True)
    for p in sorted(fleet.glob("log_*.parquet"))[:k]:
        link = out / p.name
        if not link.exists():
            link.symlink_to(p)
    return out


def write_config(path: Path, logs: Path, cache: Path, tiles: str | None, rate_hz: float | None = None) -> Path:
    rate = f"rate_hz = {rate_hz}\n" if rate_hz else ""
    sat = (f'\n[satellite]\ntiles = "{tiles}"\ntile_size_px = 256\nrequests_per_second = 5000.0\n'
           "max_concurrency = 8\n") if tiles else ""
    path.write_text(
        f'[frames]\nsource = "gps"\nlogs = ["{logs}/*.parquet"]\n{rate}\n[sd]\nosm = "{OSM}"\n{sat}\n'
        f'[output]\nframes_per_shard = 100000\n\n[cache]\ndir = "{cache}"\n'
    )
    return path


# ----------------------------------------------------------------------------------------- runs


LAST_CPU_S: list[float] = [float("nan")]  # user + sys seconds of the last run_cli, all its processes


def run_cli(args: list[str], exe: Path = PRIORKIT) -> tuple[float, float, dict]:
    """(wall s, peak RSS MiB of the largest process, --json report) of one CLI run in a fresh process.

    Its CPU time (user + sys over the run's processes, waited-for workers included) is left in
    ``LAST_CPU_S[0]``: on a shared machine, frames per CPU second is steadier than frames per wall second.
    """
    t0 = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-f", "MAXRSS_KB=%M CPU_S=%U+%S", str(exe), *args], capture_output=True, text=True,
                          cwd=tempfile.gettempdir())  # never import the checkout from the current folder
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"priorkit {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    m = re.findall(r"MAXRSS_KB=(\d+)", proc.stderr)
    cpu = re.findall(r"CPU_S=([0-9.]+)\+([0-9.]+)", proc.stderr)
    LAST_CPU_S[0] = float(cpu[-1][0]) + float(cpu[-1][1]) if cpu else float("nan")
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip().startswith("{")]
    report = json.loads(lines[-1]) if lines else {}
    return wall, int(m[-1]) / 1024.0 if m else float("nan"), report


def extract(config: Path, out: Path, jobs: int, exe: Path = PRIORKIT) -> tuple[float, float, int]:
    wall, rss, report = run_cli(["extract", str(config), "--out", str(out), "--overwrite", "-j", str(jobs), "--json"], exe)
    if not report.get("ok", False):
        raise SystemExit(f"extract {config} reported failures: {report.get('failures', [])[:3]}")
    return wall, rss, int(report["frames_written"])


def sd_stage_baseline(fleet: Path, k: int, out: Path) -> tuple[float, int]:
    """The SD stage alone: all K logs' poses as ONE log (one CRS, sources built once), in process."""
    from priorkit.config import FramesConfig, OutputConfig, RunConfig, SdConfig
    from priorkit.pipeline import LogExtractor, shard_tasks
    from priorkit.pipeline.writer import write_shard
    from priorkit.sources.logs import LogFrames, read_gps_log

    logs = [read_gps_log(p) for p in sorted(fleet.glob("log_*.parquet"))[:k]]
    crs = transverse_mercator_crs(float(logs[0].lat_deg[0]), float(logs[0].lon_deg[0]), name="tmerc@first-fix")
    lon = np.concatenate([f.lon_deg for f in logs])
    lat = np.concatenate([f.lat_deg for f in logs])
    x, y = crs.to_metric(lon, lat)
    yaw = np.concatenate([f.yaw_rad for f in logs])  # the logs' tmerc frames are within a few km: < 0.05 deg off
    n = x.shape[0]
    frames = LogFrames(log_id="sd-stage", source_path=fleet, crs=crs, frame_index=np.arange(n),
                       timestamp_ns=np.arange(n, dtype=np.int64) * 100_000_000, x_m=np.asarray(x), y_m=np.asarray(y),
                       yaw_rad=yaw, lon_deg=lon, lat_deg=lat, split=np.array([None] * n, dtype=object))
    config = RunConfig(frames=FramesConfig(source="gps"), sd=SdConfig(osm=OSM), output=OutputConfig(frames_per_shard=1000))
    read_osm_roads(OSM)  # parsed once per process: the stage, not the file read
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    extractor = LogExtractor.for_log(config, frames)
    for shard_index, positions in shard_tasks(frames, 1000):
        result = write_shard(extractor, out, shard_index, positions)
        assert result.error is None, result.error
    return time.perf_counter() - t0, n


def breakdown(config_path: Path, out: Path, n_logs: int, top: int) -> str:
    """Per-log costs over the config's first n_logs logs, in process (cache warm: one log run first)."""
    from priorkit.config import load_config
    from priorkit.pipeline import LogExtractor, shard_tasks
    from priorkit.pipeline.frames import read_log_frames
    from priorkit.pipeline.writer import write_shard

    config = load_config(config_path)
    paths = list(config.frames.logs)[: n_logs + 1]
    out.mkdir(parents=True, exist_ok=True)
    cost = {"read frames": 0.0, "build sources (LogExtractor.for_log)": 0.0, "extract + encode + write shard": 0.0}
    frames_n = 0

    def one(path: Path, timed: bool) -> None:
        nonlocal frames_n
        t0 = time.perf_counter()
        frames = read_log_frames(config, path)[0]
        t1 = time.perf_counter()
        ex = LogExtractor.for_log(config, frames)
        t2 = time.perf_counter()
        for shard_index, positions in shard_tasks(frames, config.output.frames_per_shard):
            r = write_shard(ex, out, shard_index, positions)
            assert r.error is None, r.error
        t3 = time.perf_counter()
        if timed:
            frames_n += len(frames)
            cost["read frames"] += t1 - t0
            cost["build sources (LogExtractor.for_log)"] += t2 - t1
            cost["extract + encode + write shard"] += t3 - t2

    one(paths[0], False)  # warm: the OSM extract parsed, imports done
    prof = cProfile.Profile()
    prof.enable()
    for p in paths[1:]:
        one(p, True)
    prof.disable()
    n = len(paths) - 1
    lines = [f"per-log breakdown over {n} logs ({frames_n / n:.0f} frames each), in process, cProfile on:"]
    for k, v in cost.items():
        lines.append(f"  {k:<40s} {v / n * 1e3:8.1f} ms/log")
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(top)
    lines.append(s.getvalue())
    return "\n".join(lines)


def fit(rows: list[tuple[int, float, float]]) -> tuple[float, float, float]:
    """Least squares ``wall = c + K * a + (K * F) * b`` over (K, F, wall) rows: (c, a, b) in seconds."""
    A = np.array([[1.0, k, k * f] for k, f, _ in rows])
    y = np.array([w for _, _, w in rows])
    (c, a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(c), float(a), float(b)


def compare(baseline: Path, fleet: Path, work: Path, cache: Path, tiles: str | None, k: int, repeat: int) -> dict:
    """This priorkit against another installed one, interleaved: -j 1 runs at K/4 and K logs, 10 and 2.5 Hz."""
    runs: dict[str, list[tuple[int, float, float]]] = {"this": [], "baseline": []}
    for rep in range(repeat):
        for kk in (max(k // 4, 1), k):
            for rate in (None, 2.5):
                cfg = write_config(work / f"cmp-K{kk}-{rate}.toml", subset(fleet, work, kk), cache, tiles, rate_hz=rate)
                for name, exe in (("this", PRIORKIT), ("baseline", baseline)) if rep % 2 == 0 else (("baseline", baseline), ("this", PRIORKIT)):
                    wall, _, n = extract(cfg, work / f"cmp-out-{name}", 1, exe)
                    runs[name].append((kk, n / kk, wall))
                    print(f"  {name:8s} K={kk:4d} {n / kk:5.0f} frames/log: {wall:7.2f} s", flush=True)
    out = {}
    for name, rows in runs.items():
        c, a, b = fit(rows)
        full = [w for kk, f, w in rows if kk == k and f > 100]
        out[name] = {"per_log_ms": round(a * 1e3, 2), "per_frame_ms": round(b * 1e3, 4), "run_fixed_s": round(c, 3),
                     "K_full_rate_wall_s": round(float(np.median(full)), 2)}
    out["per_log_ratio_this_over_baseline"] = round(out["this"]["per_log_ms"] / out["baseline"]["per_log_ms"], 3)
    out["wall_ratio_baseline_over_this"] = round(out["baseline"]["K_full_rate_wall_s"] / out["this"]["K_full_rate_wall_s"], 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=500, help="K, the fleet's logs (default 500)")
    ap.add_argument("--frames", type=int, default=200, help="frames per log (default 200)")
    ap.add_argument("--rss-ks", type=int, nargs="*", default=None, help="K values for peak RSS (default 50 200 K)")
    ap.add_argument("--no-satellite", action="store_true", help="SD vector + SD raster only")
    ap.add_argument("--sd-only-too", action="store_true", help="also run the fleet without satellite (for the SD baseline ratio)")
    ap.add_argument("--profile", type=int, default=20, help="logs in the per-log breakdown (0: none)")
    ap.add_argument("--top", type=int, default=25, help="cProfile rows to print")
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (default: a temporary one)")
    ap.add_argument("--baseline", type=Path, default=None, help="another installed priorkit executable to compare "
                    "against, interleaved (per-log overhead and wall time at --compare-logs)")
    ap.add_argument("--compare-logs", type=int, default=100, help="K of the comparison runs (and K/4)")
    ap.add_argument("--compare-only", action="store_true", help="only the comparison with --baseline")
    ap.add_argument("--repeat", type=int, default=2, help="repetitions of the comparison (alternating order)")
    args = ap.parse_args()
    K, F = args.logs, args.frames
    rss_ks = args.rss_ks if args.rss_ks is not None else sorted({min(50, K), min(200, K), K})
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_fleet_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"bench_fleet: K={K} logs x {F} frames, satellite={'no' if args.no_satellite else 'yes'}, "
          f"{os.cpu_count()} CPUs (shared machine: timings are noisy), work {work}", flush=True)
    fleet = work / "fleet"
    if not (fleet / f"log_{K - 1:04d}.parquet").exists():
        gen_s = write_fleet(fleet, K, F)
        print(f"wrote the fleet in {gen_s:.1f} s", flush=True)
    cache = work / "cache"
    server = None
    tiles = None
    if not args.no_satellite:
        from servers import TileServer

        server = TileServer(max_requests=10_000_000, lifetime_s=7200.0).__enter__()
        tiles = server.template()
    results: dict[str, object] = {"K": K, "frames_per_log": F, "satellite": not args.no_satellite}
    try:
        cfg_k = write_config(work / f"K{K}.toml", subset(fleet, work, K), cache, tiles)
        if tiles:
            wall, rss, rep = run_cli(["fetch", str(cfg_k), "--json"])
            print(f"fetch: {wall:.1f} s, peak RSS {rss:.0f} MiB", flush=True)
        if args.baseline is not None:
            print(f"this priorkit ({PRIORKIT}) against {args.baseline}, interleaved, -j 1:", flush=True)
            results["compare"] = compare(args.baseline, fleet, work, cache, tiles, min(args.compare_logs, K), args.repeat)
            print("compare " + json.dumps(results["compare"]), flush=True)
            if args.compare_only:
                print("RESULTS " + json.dumps(results))
                return
        rows = []
        # -j 1 and -j 2 at K, interleaved with the smaller K (peak RSS) and the 2.5 Hz runs (per-log overhead).
        for k in rss_ks:
            cfg = write_config(work / f"K{k}.toml", subset(fleet, work, k), cache, tiles)
            wall, rss, n = extract(cfg, work / f"out{k}", 1)
            rows.append((k, n / k, wall))
            print(f"extract -j 1  K={k:4d}: {n:7d} frames in {wall:7.2f} s = {n / wall:7.0f} frames/s/core, "
                  f"{n / LAST_CPU_S[0]:7.0f} frames per CPU s, peak RSS {rss:6.0f} MiB", flush=True)
            cpu1 = LAST_CPU_S[0]
            results.setdefault("rss_mib_by_K", {})[k] = round(rss, 1)
            if k == K:
                results["j1"] = {"wall_s": round(wall, 2), "frames": n, "frames_per_s_core": round(n / wall, 1),
                                 "cpu_s": round(cpu1, 2)}
                wall2, rss2, n2 = extract(cfg, work / f"out{k}j2", 2)
                results["j2"] = {"wall_s": round(wall2, 2), "frames_per_s": round(n2 / wall2, 1), "speedup": round(wall / wall2, 3),
                                 "peak_rss_mib": round(rss2, 1), "cpu_s": round(LAST_CPU_S[0], 2)}
                print(f"extract -j 2  K={k:4d}: {n2:7d} frames in {wall2:7.2f} s = {n2 / wall2:7.0f} frames/s, "
                      f"{wall / wall2:.2f}x -j 1, CPU {LAST_CPU_S[0]:.1f} s against {cpu1:.1f} s at -j 1, "
                      f"peak RSS {rss2:.0f} MiB", flush=True)
        for k in sorted({rss_ks[0], K}):
            cfg = write_config(work / f"K{k}-2.5Hz.toml", subset(fleet, work, k), cache, tiles, rate_hz=2.5)
            wall, rss, n = extract(cfg, work / f"out{k}r", 1)
            rows.append((k, n / k, wall))
            print(f"extract -j 1  K={k:4d} at 2.5 Hz: {n:7d} frames in {wall:7.2f} s", flush=True)
        c, a, b = fit(rows)
        results["fit"] = {"run_fixed_s": round(c, 3), "per_log_ms": round(a * 1e3, 2), "per_frame_ms": round(b * 1e3, 4)}
        print(f"fit T = c + K (a + b F) over {len(rows)} runs: c = {c:.2f} s, per-log overhead a = {a * 1e3:.1f} ms, "
              f"per-frame b = {b * 1e3:.3f} ms ({1 / b:,.0f} frames/s/core net of per-log costs)", flush=True)
        base_s, base_n = sd_stage_baseline(fleet, K, work / "sd_stage")
        results["sd_stage_frames_per_s"] = round(base_n / base_s, 1)
        print(f"baseline, SD stage alone (one {base_n}-frame log, vector + raster + Parquet, in process): "
              f"{base_n / base_s:,.0f} frames/s", flush=True)
        if args.no_satellite or args.sd_only_too:
            cfg_sd = write_config(work / f"K{K}-sd.toml", subset(fleet, work, K), cache, None)
            wall, rss, n = extract(cfg_sd, work / "out_sd", 1)
            results["sd_only_j1_frames_per_s"] = round(n / wall, 1)
            print(f"fleet SD only -j 1: {n / wall:,.0f} frames/s/core = {n / wall / (base_n / base_s):.0%} of the SD stage alone",
                  flush=True)
        if args.profile:
            print(breakdown(cfg_k, work / "profile", min(args.profile, K - 1), args.top), flush=True)
    finally:
        if server is not None:
            server.__exit__(None, None, None)
    print("RESULTS " + json.dumps(results))


if __name__ == "__main__":
    main()
