"""Runs a user can trust, before and after: three silent failures of round 1, each version's own CLI.

    .venv/bin/python benchmarks/bench_trust.py --baseline /path/to/r1/.venv/bin/priorkit

1. two extracts of different configs started together into one folder (exit codes);
2. one flipped byte in a finished shard, then a plain rerun (exit code, its last line, file restored?);
3. satellite tiles never fetched (exit code, last line), then fetched and a plain rerun (frames with the
   satellite present). Also the cost of hashing one shard, which every rerun now pays per shard.

Prints JSON; not a test.
"""
import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from servers import TileServer  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--baseline", required=True, help="another installed priorkit executable (round 1)")
args = ap.parse_args()
V = {"baseline": args.baseline, "this": str(Path(sys.executable).parent / "priorkit")}
DEMO = REPO / "examples/pittsburgh/demo.toml"
W = Path(tempfile.mkdtemp(prefix="bench-trust-"))
def cfg(name, extra=""):
    t = DEMO.read_text().replace('"data/', f'"{DEMO.parent}/data/').replace('dir = ".priorkit-cache"', f'dir = "{W}/cache-{name}"') + extra
    p = W / f"{name}.toml"; p.write_text(t); return p
def run(exe, *a):
    p = subprocess.run([exe, *map(str, a)], capture_output=True, text=True); return p.returncode, (p.stdout + p.stderr).strip()
res = {}
for v, exe in V.items():
    r = {}
    # Item 1: two configs started together into one folder.
    a, b = cfg(f"{v}-a"), cfg(f"{v}-b").rename(W / f"{v}-b.toml")
    (W / f"{v}-b.toml").write_text((W / f"{v}-b.toml").read_text().replace("rate_hz = 10.0", "rate_hz = 5.0"))
    out = W / f"{v}-mix"
    ps = [subprocess.Popen([exe, "extract", str(c), "--out", str(out), "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in (a, W / f"{v}-b.toml")]
    codes = [p.wait() for p in ps]
    r["1_two_runs_exit_codes"] = codes
    # Item 2: one flipped byte, then a plain rerun.
    out = W / f"{v}-flip"
    run(exe, "extract", a, "--out", out)
    shard = sorted(out.glob("*.parquet"))[0]
    data = bytearray(shard.read_bytes()); data[len(data) // 2] ^= 0xFF; shard.write_bytes(bytes(data))
    code, msg = run(exe, "extract", a, "--out", out)
    import pyarrow.parquet as pq
    r["2_rerun_after_flip"] = [code, msg.splitlines()[-1][:160] if msg else ""]
    r["2_file_restored"] = hashlib.sha256(shard.read_bytes()).hexdigest() != hashlib.sha256(bytes(data)).hexdigest()
    res[v] = r
# Item 3: tiles never fetched, then fetched.
with TileServer() as srv:
    for v, exe in V.items():
        c = cfg(f"{v}-sat", f'\n[satellite]\ntiles = "{srv.template()}"\ntile_size_px = 512\n')
        out = W / f"{v}-sat"
        code, msg = run(exe, "extract", c, "--out", out)
        res[v]["3_unfetched_extract"] = [code, msg.splitlines()[-1][:200] if msg else ""]
        if code != 0:
            code2, _ = run(exe, "extract", c, "--out", out, "--allow-missing")
        run(exe, "fetch", c)
        code3, msg3 = run(exe, "extract", c, "--out", out)
        import pyarrow.parquet as pq
        rows = [r for p in sorted(out.glob("*.parquet")) for r in pq.read_table(p, columns=["present"]).column("present").to_pylist()]
        res[v]["3_after_fetch_rerun"] = [code3, f"satellite present in {sum(r['satellite'] for r in rows)} of {len(rows)}", msg3.splitlines()[0][:160] if msg3 else ""]
# The cost of checking a shard's sha256 (a 100-frame demo shard; time scales with bytes, about 1 GB/s).
p = sorted((W / "this-flip").glob("*.parquet"))[0]
t = time.perf_counter()
hashlib.sha256(p.read_bytes()).hexdigest()
res["sha256_of_a_shard"] = f"{p.stat().st_size / 1e6:.2f} MB in {(time.perf_counter() - t) * 1e3:.2f} ms"
print(json.dumps(res, indent=1))
shutil.rmtree(W, ignore_errors=True)
