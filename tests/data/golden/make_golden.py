"""Make the golden shards that pin "keep the bytes" across the Prior-interface redesign (issue 9).

The shards in this folder were written by round 1's code (commit ``baf0e9a``, priorkit 0.1.0) with::

    git worktree add /tmp/r1 baf0e9a
    PYTHONPATH=/tmp/r1 python tests/data/golden/make_golden.py tests/data/golden

Each config extracts the bundled real Argoverse 2 demo log at 2 Hz (32 frames, 2 shards of 16) with
every prior: SD from the real Pittsburgh extract, HD and ground truth from the log's own map, satellite
from a ``dir:`` tile set of coordinate-coded tiles (``coord_tile_png``, lossless, remade by the test),
written as Parquet and MCAP. ``plain``: no HD perturbation; ``perturbed``: the seeded perturbation with
dropout. ``tests/test_golden.py`` re-extracts them with today's code and compares.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
sys.path.insert(0, str(REPO / "tests"))

DEMO_DATA = REPO / "examples" / "pittsburgh" / "data"

CONFIGS = {
    "plain": "",
    "perturbed": "perturb = { sigma_x_m = 1.0, sigma_y_m = 0.5, sigma_theta_rad = 0.02, dropout = 0.2, seed = 7 }\n",
}


def write_tiles(folder: Path) -> Path:
    """The coordinate-coded 512 px tiles every frame of the demo log needs at z 18, as ``dir:`` files."""
    from servers import coord_tile_png  # tests/servers.py

    # The demo drive near 40.4435 N, -79.9956 E lies in z 18 tile (72816, 98822); tiles are 116 m wide, so
    # these 10 x 10 cover every window with room to spare.
    for x in range(72812, 72822):
        for y in range(98818, 98828):
            path = folder / "18" / str(x) / f"{y}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(coord_tile_png(18, x, y, 512))
    return folder


def write_config(folder: Path, name: str, max_polyline_length_m: str | None = None) -> Path:
    """The config ``name`` in ``folder`` (data by absolute path, tiles in ``folder/tiles``)."""
    window = "" if max_polyline_length_m is None else f"max_polyline_length_m = {max_polyline_length_m}\n"
    text = f"""
[window]
{window}
[frames]
source = "av2"
logs = ["{DEMO_DATA / 'adcf7d18-0510-35b0-a2fa-b4cea13a6d76'}"]
rate_hz = 2.0

[sd]
osm = "{DEMO_DATA / 'pittsburgh.osm.pbf'}"

[hd]
{CONFIGS[name]}
[satellite]
tiles = "dir:tiles"
encoding = "jpeg"

[output]
format = ["parquet", "mcap"]
frames_per_shard = 16
"""
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def main(out: Path) -> None:
    from priorkit.config import load_config
    from priorkit.pipeline import extract

    work = out / "_work"
    shutil.rmtree(work, ignore_errors=True)
    write_tiles(work / "tiles")
    for name in CONFIGS:
        report = extract(load_config(write_config(work, name)), work / name)
        assert report.ok, report.failures
        for entry in report.written:
            shutil.copy(work / name / entry.name, out / f"{name}-{entry.name}")
    shutil.rmtree(work)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
