"""What a run costs on object storage: tiles and store requests per 1,000 frames, bytes per frame per prior.

- Tiles per 1,000 frames: the demo's Argoverse 2 log (10 Hz, 160 frames over ~16 s of driving) and the
  lanes config's poses (every 0.5 m along the lanes), with the default ``mapbox-satellite`` preset
  (512 px ``@2x`` tiles), from :func:`priorkit.fetch.plan_tiles` (no network).
- Store requests per 1,000 frames: an extract of the demo (``frames_per_shard`` 100, Parquet) into the moto
  S3 server on 127.0.0.1, counting the HTTP requests the server saw (first run, and a rerun that skips).
- Bytes per frame per prior: compressed Parquet column-chunk bytes of each prior's columns, demo log.

    .venv/bin/python benchmarks/bench_costs.py
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from s3server import make_bucket, s3_server  # noqa: E402


class _Count(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.n = 0
        self.methods: dict[str, int] = {}

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        for m in ("GET", "PUT", "POST", "HEAD", "DELETE"):
            if f'"{m} ' in text:
                self.n += 1
                self.methods[m] = self.methods.get(m, 0) + 1


def tiles_per_1000(config_name: str) -> dict[str, float]:
    from priorkit import load_config
    from priorkit.config import SatelliteConfig
    from priorkit.fetch import plan_tiles
    from priorkit.pipeline.frames import iter_log_frames

    cfg = load_config(ROOT / "examples/pittsburgh" / config_name)
    sat = SatelliteConfig(tiles="mapbox-satellite")
    frames = next(f for f in iter_log_frames(cfg) if not isinstance(f, Exception))
    plan = plan_tiles(sat, cfg.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad, Path("/nonexistent"))
    per_frame = [len(plan.tiles_for_frame(f)) for f in range(len(frames))]
    return {"frames": len(frames), "unique_tiles": len(plan.tiles), "zooms": list(plan.zooms),
            "unique_tiles_per_1000_frames": 1000 * len(plan.tiles) / len(frames),
            "tile_reads_per_frame": sum(per_frame) / len(per_frame)}


def main() -> None:
    from priorkit import extract, load_config
    from bench_cluster import _bytes_per_prior

    out: dict[str, object] = {"tiles_demo_av2": tiles_per_1000("demo.toml"), "tiles_lanes": tiles_per_1000("lanes.toml")}
    counter = _Count()
    logging.getLogger("werkzeug").addHandler(counter)
    logging.getLogger("werkzeug").setLevel(logging.INFO)
    cfg = load_config(ROOT / "examples/pittsburgh/demo.toml")
    with s3_server():
        make_bucket("costs")
        counter.n, counter.methods = 0, {}
        report = extract(cfg, "s3://costs/demo")
        first = (counter.n, dict(counter.methods))
        counter.n, counter.methods = 0, {}
        again = extract(cfg, "s3://costs/demo")
        rerun = (counter.n, dict(counter.methods))
    frames = report.frames_written
    out["s3_first_run"] = {"frames": frames, "shards": len(report.written), "requests": first[0],
                           "requests_per_1000_frames": 1000 * first[0] / frames, "by_method": first[1]}
    out["s3_rerun_skipping"] = {"skipped": len(again.skipped), "requests": rerun[0],
                                "requests_per_1000_frames": 1000 * rerun[0] / frames, "by_method": rerun[1]}
    import tempfile

    tmp = Path(tempfile.mkdtemp()) / "demo"
    extract(cfg, tmp)
    sizes = _bytes_per_prior(tmp)
    out["bytes_per_frame_demo"] = {k: round(v / frames, 1) for k, v in sizes.items()}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
