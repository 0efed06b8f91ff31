"""Before/after figures for issue 10, items 6 and 8: what each damaged real input does to a run.

For every damaged copy that ``tests/data/bad_inputs.py`` writes (the demo Argoverse 2 log, the demo GPS
drive, the nuScenes fixture, real OSM extracts with a fifth of their nodes removed), this reads it with
the priorkit on ``sys.path`` and prints one JSON line: the exit code the CLI would give (0 read, 1 a
PriorkitError, 2 any other exception), the frames read, the frames that differ from the clean input's,
the WARNINGs logged and the first line of the error. Run it against round 1 and against now::

    git worktree add /tmp/r1-poses baf0e9a
    PYTHONPATH=/tmp/r1-poses .venv/bin/python benchmarks/bench_bad_inputs.py   # before
    .venv/bin/python benchmarks/bench_bad_inputs.py                            # after
"""

from __future__ import annotations

import json
import logging
import math
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(1, str(ROOT / "tests" / "data"))

import bad_inputs as bad  # noqa: E402
import priorkit  # noqa: E402
from priorkit.errors import PriorkitError  # noqa: E402
from priorkit.sources.av2 import read_av2_log  # noqa: E402
from priorkit.sources.logs import read_gps_log  # noqa: E402
from priorkit.sources.nuscenes import read_nuscenes_scenes  # noqa: E402
from priorkit.sources.osm import read_osm_roads  # noqa: E402


class _Count(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _affected(frames: Any, clean: Any) -> int | None:
    """Frames (matched by frame_index) whose time changed, position moved > 1 m or yaw > 1e-6 rad; missing
    ones count."""
    if frames is None or clean is None:
        return None
    ref = {int(k): i for i, k in enumerate(clean.frame_index)}
    n = 0
    for i, k in enumerate(frames.frame_index):
        j = ref.get(int(k))
        if j is None:
            n += 1
            continue
        moved = math.hypot(frames.lon_deg[i] - clean.lon_deg[j], frames.lat_deg[i] - clean.lat_deg[j]) * 111_000 > 1.0
        turned = abs((frames.yaw_rad[i] - clean.yaw_rad[j] + math.pi) % (2 * math.pi) - math.pi) > 1e-6
        retimed = int(frames.timestamp_ns[i]) != int(clean.timestamp_ns[j])
        n += bool(moved or turned or retimed)
    return n + max(0, len(clean) - len(frames))


def _run(case: str, read: Callable[[], Any], clean: Any = None) -> None:
    handler = _Count()
    logging.getLogger("priorkit").addHandler(handler)
    out: dict[str, Any] = {"case": case}
    try:
        frames = read()
        out.update(exit=0, frames=len(frames), affected=_affected(frames, clean))
    except PriorkitError as exc:
        out.update(exit=1, error=str(exc).split(": ", 1)[-1][:220])
    except Exception as exc:  # what round 1 let escape
        out.update(exit=2, error=f"{type(exc).__name__}: {exc}"[:220])
    finally:
        logging.getLogger("priorkit").removeHandler(handler)
    out["warnings"] = [m[:160] for m in handler.messages]
    print(json.dumps(out, ensure_ascii=False), flush=True)


def _nuscenes(root: Path, mutate: Callable[[dict], None] | None) -> Path:
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_nuscenes", ROOT / "tests/data/nuscenes/make_nuscenes.py")
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    mk.make_nuscenes(root)
    folder = root / mk.VERSION
    tables = {p.stem: json.loads(p.read_text()) for p in folder.glob("*.json")}
    if mutate:
        mutate(tables)
    for name, records in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(records))
    return root


def _rescale(scale: float) -> Callable[[dict], None]:
    def go(t: dict) -> None:
        for name in ("sample", "sample_data", "ego_pose"):
            for rec in t[name]:
                rec["timestamp"] = int(rec["timestamp"] * scale)

    return go


def _zero_rotation(t: dict) -> None:
    key = next(sd for sd in t["sample_data"] if sd["sample_token"] == "sample-1-003" and sd["is_key_frame"]
               and sd["calibrated_sensor_token"] == "calib-lidar")
    next(p for p in t["ego_pose"] if p["token"] == key["ego_pose_token"])["rotation"] = [0.0, 0.0, 0.0, 0.0]


def _collide(t: dict) -> None:
    samples = {s["token"]: s for s in t["sample"]}
    samples["sample-0-005"]["timestamp"] = samples["sample-0-004"]["timestamp"]


def _sd_by_frame(out_dir: Path) -> dict[int, tuple]:
    import pyarrow.parquet as pq

    rows: dict[int, tuple] = {}
    for shard in sorted(out_dir.rglob("*.parquet")):
        t = pq.read_table(shard, columns=["frame_index", "sd_points", "sd_class"]).to_pylist()
        for r in t:
            rows[r["frame_index"]] = (json.dumps(r["sd_points"]), tuple(r["sd_class"]))
    return rows


def _extract_demo(tmp: Path, osm: Path, name: str) -> dict[int, tuple]:
    text = (ROOT / "examples/pittsburgh/demo.toml").read_text()
    data = ROOT / "examples/pittsburgh/data"
    text = text.replace('"data/', f'"{data}/').replace(f'osm = "{data}/pittsburgh.osm.pbf"', f'osm = "{osm}"')
    cfg = tmp / f"{name}.toml"
    cfg.write_text(text)
    priorkit.extract(priorkit.load_config(cfg), tmp / name)
    return _sd_by_frame(tmp / name)


def main() -> None:
    print(json.dumps({"priorkit": str(Path(priorkit.__file__).parent)}), flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="priorkit-bad-inputs-"))
    d = lambda name: (tmp / name).mkdir() or (tmp / name)  # noqa: E731
    clean_av2 = read_av2_log(bad.AV2_LOG)
    clean_gps = read_gps_log(bad.GPS_DRIVE)
    _run("av2: clean demo log", lambda: read_av2_log(bad.AV2_LOG), clean_av2)
    _run("av2: 35 timestamps repeated with a pose 50 m east (wrong first)", lambda: read_av2_log(bad.write_av2_conflicting_duplicates(d("a1"))), clean_av2)
    _run("av2: 35 rows repeated exactly", lambda: read_av2_log(bad.write_av2_exact_duplicates(d("a2"))), clean_av2)
    _run("av2: all-zero quaternion at frame 17", lambda: read_av2_log(bad.write_av2_bad_quaternion(d("a3"), scale=0.0)), clean_av2)
    _run("av2: quaternion x2 at frame 17", lambda: read_av2_log(bad.write_av2_bad_quaternion(d("a4"), scale=2.0)), clean_av2)
    _run("av2: timestamps in milliseconds", lambda: read_av2_log(bad.write_av2_time_unit(d("a5"), 1_000_000)), clean_av2)
    _run("av2: timestamps in seconds", lambda: read_av2_log(bad.write_av2_time_unit(d("a6"), 1_000_000_000)), clean_av2)
    _run("gps: clean demo drive", lambda: read_gps_log(bad.GPS_DRIVE), clean_gps)
    _run("gps: lat/lon swapped (in range)", lambda: read_gps_log(bad.write_gps_swapped(tmp / "swapped.csv")), clean_gps)
    _run("gps: heading in radians", lambda: read_gps_log(bad.write_gps_heading_radians(tmp / "radians.csv")), clean_gps)
    _run("gps: heading ccw from east", lambda: read_gps_log(bad.write_gps_heading_ccw_from_east(tmp / "ccw.csv")), clean_gps)
    _run("gps: ms as timestamp_ns, rate_hz 10", lambda: read_gps_log(bad.write_gps_ms_as_ns(tmp / "ms.csv"), rate_hz=10.0), clean_gps)
    _run("gps: 10 rows repeated exactly", lambda: read_gps_log(bad.write_gps_duplicates(tmp / "dups.csv", exact=True)), clean_gps)
    _run("gps: 10 timestamps with a fix 50 m north", lambda: read_gps_log(bad.write_gps_duplicates(tmp / "two.csv", exact=False)), clean_gps)
    _run("gps: one fix at (0, 0)", lambda: read_gps_log(bad.write_gps_null_island(tmp / "null.csv")), clean_gps)
    clean_nu = read_nuscenes_scenes(_nuscenes(d("n0"), None))
    clean_nu_10 = read_nuscenes_scenes(tmp / "n0", rate_hz=10.0)[0]
    _run("nuscenes: zero rotation at key frame 3 (westbound scene)", lambda: read_nuscenes_scenes(_nuscenes(d("n1"), _zero_rotation))[1], clean_nu[1])
    clean_nu = clean_nu[0]
    _run("nuscenes: timestamps in milliseconds", lambda: read_nuscenes_scenes(_nuscenes(d("n2"), _rescale(1e-3)))[0], clean_nu)
    _run("nuscenes: timestamps in milliseconds, rate_hz 10", lambda: read_nuscenes_scenes(tmp / "n2", rate_hz=10.0)[0], clean_nu_10)
    _run("nuscenes: timestamps in nanoseconds", lambda: read_nuscenes_scenes(_nuscenes(d("n3"), _rescale(1e3)))[0], clean_nu)
    _run("nuscenes: two key frames at one time", lambda: read_nuscenes_scenes(_nuscenes(d("n4"), _collide))[0], clean_nu)

    def osm_read(path: Path) -> list[int]:  # "frames" here: the road way pieces read
        return list(range(read_osm_roads(path).count))

    _run("osm: west-oakland as shipped", lambda: osm_read(bad.OAKLAND_OSM))
    _run("osm: kouvola as shipped (cut without complete ways)", lambda: osm_read(ROOT / "tests/data/kouvola.osm.pbf"))
    oak = bad.write_osm_without_nodes(bad.OAKLAND_OSM, tmp / "west-oakland-holes.osm")
    _run("osm: west-oakland XML, 20% of nodes removed", lambda: osm_read(oak))
    clean_sd = _extract_demo(tmp, bad.PITTSBURGH_OSM, "demo-clean")
    holes = bad.write_osm_without_nodes(bad.PITTSBURGH_OSM, tmp / "pittsburgh-holes.osm.pbf")

    def extract_holes() -> Any:
        sd = _extract_demo(tmp, holes, "demo-holes")
        changed = sum(1 for k, v in sd.items() if clean_sd.get(k) != v)
        print(json.dumps({"case": "osm: demo extract, SD frames changed by the holes", "changed": changed, "of": len(sd)}), flush=True)
        return list(sd)

    _run("osm: demo extract with pittsburgh 20% of nodes removed", extract_holes)


if __name__ == "__main__":
    main()
