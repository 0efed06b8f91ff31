"""All four priors and the ground truth, end to end through the CLI, against loopback servers.

The demo log's frames; OSM from an Overpass-compatible server and tiles from an XYZ server, both on
127.0.0.1 and answering from real data (the Pittsburgh extract) or tiles the tests make.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from typer.testing import CliRunner

from priorkit.cli import app
from priorkit.render import decode_image
from priorkit.shards.manifest import load_manifest
from priorkit.shards.mcap import read_mcap_shard

ROOT = Path(__file__).parents[1]
DATA = ROOT / "examples/pittsburgh/data"
LOG = DATA / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
sys.path.append(str(Path(__file__).resolve().parent))
from servers import OverpassServer, TileServer  # noqa: E402

TOKEN = "pk.FAKE-TOKEN-4f9a1c77e2"
runner = CliRunner()


def _config(tmp_path: Path, overpass: str, tiles: str, extra: str = "") -> Path:
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        f"""
[frames]
source = "av2"
logs = ["{LOG}"]
[sd]
overpass = "{overpass}"
[hd]
{extra}
[satellite]
tiles = "{tiles}"
tile_size_px = 512
encoding = "png"
requests_per_second = 200.0
[output]
format = ["parquet", "mcap"]
frames_per_shard = 80
[cache]
dir = "cache"
"""
    )
    return cfg


def _rows(out: Path) -> list[dict]:
    manifest = load_manifest(out)
    rows = []
    for name in sorted(n for n in manifest.shards if n.endswith(".parquet")):
        rows += pq.read_table(out / name).to_pylist()
    return rows


def test_plan_fetch_extract_with_every_prior(tmp_path, monkeypatch):
    monkeypatch.delenv("MAPBOX_ACCESS_TOKEN", raising=False)
    with OverpassServer(DATA / "pittsburgh.osm.pbf") as overpass, TileServer(token=TOKEN) as tiles:
        cfg = _config(tmp_path, overpass.endpoint, tiles.template(with_token=True))
        # Before fetch: plan says what is missing; extract runs offline and records why priors are absent.
        plan = runner.invoke(app, ["plan", str(cfg), "--json"])
        assert plan.exit_code == 0, plan.output
        entry = json.loads(plan.stdout.strip().splitlines()[0])
        assert entry["sd"]["cached"] is False and entry["sd"]["reason"] == "OSM not fetched (run priorkit fetch)"
        assert entry["satellite"]["tiles_missing"] == entry["satellite"]["tiles_needed"] > 0
        # 512 px tiles at 40.44° N: z 18 gives 156543.034·cos(40.44°)/2^18/2 = 0.227 m/px <= 0.3, z 17 0.45
        assert entry["satellite"]["zooms"] == [18]
        assert TOKEN not in plan.output
        out = tmp_path / "out"
        # Unfetched inputs: extract refuses to start, naming what is missing and the fetch to run.
        refused = runner.invoke(app, ["extract", str(cfg), "--out", str(out)])
        assert refused.exit_code == 1, refused.output
        said = refused.output.replace("\n", "")
        assert f"{entry['satellite']['tiles_needed']} satellite tile(s)" in said and "priorkit fetch" in said
        assert "Overpass" in said and not out.exists()  # refused before writing: no folder left behind
        # --allow-missing: extract runs offline, records why priors are absent and says so at the end.
        offline = runner.invoke(app, ["extract", str(cfg), "--out", str(out), "--allow-missing"])
        assert offline.exit_code == 0, offline.output
        assert "satellite: present in 0 of 160 frames (absent: 160 tile not cached)" in offline.output
        assert "incomplete until fetched" in offline.output
        rows = _rows(out)
        assert {r["absent_reason"]["sd"] for r in rows} == {"OSM not fetched (run priorkit fetch)"}
        assert {r["absent_reason"]["satellite"] for r in rows} == {"tile not cached"}
        assert all(r["present"]["hd"] and r["present"]["gt"] for r in rows)
        assert overpass.requests_for("/api/interpreter") == 0 and tiles.requests_for("/") == 0

        # fetch: a missing token stops at once with a message about it.
        no_token = runner.invoke(app, ["fetch", str(cfg)])
        assert no_token.exit_code == 1 and "token" in no_token.output.lower()
        fetched = runner.invoke(app, ["fetch", str(cfg), "--token", TOKEN, "--json"])
        assert fetched.exit_code == 0, fetched.output
        report = json.loads(fetched.stdout.strip().splitlines()[0])
        assert report["tiles"]["done"] == entry["satellite"]["tiles_needed"] and report["tiles"]["failed"] == []
        sent_osm, sent_tiles = overpass.requests_for("/api/interpreter"), tiles.requests_for("/")
        assert sent_osm >= 1 and sent_tiles == report["tiles"]["done"]
        # A second fetch sends nothing.
        again = runner.invoke(app, ["fetch", str(cfg), "--token", TOKEN, "--json"])
        assert again.exit_code == 0
        assert overpass.requests_for("/api/interpreter") == sent_osm and tiles.requests_for("/") == sent_tiles
        replan = json.loads(runner.invoke(app, ["plan", str(cfg), "--json"]).stdout.strip().splitlines()[0])
        assert replan["sd"]["cached"] is True and replan["satellite"]["tiles_missing"] == 0

    # A plain rerun from the cache alone (servers are gone) redoes exactly the incomplete shards: every
    # prior present in every frame.
    done = runner.invoke(app, ["extract", str(cfg), "--out", str(out)])
    assert done.exit_code == 0, done.output
    assert "re-extracted incomplete 2" in done.output and "skipped 0" in done.output
    rows = _rows(out)
    assert len(rows) == 160
    for r in rows:
        assert all(r["present"].values()), r["absent_reason"]
        assert len(r["sd_class"]) > 0 and len(r["hd_class"]) > 0 and len(r["gt_class"]) > 0
        assert set(r["hd_class"]) == {2}
    sat = decode_image(__import__("priorkit").EncodedImage(rows[0]["satellite"], "png"))
    assert sat.shape == (200, 100, 3)
    # The MCAP shards hold exactly what the Parquet shards hold.
    manifest = load_manifest(out)
    for name in sorted(n for n in manifest.shards if n.endswith(".mcap")):
        table, md = read_mcap_shard(out / name)
        assert name.startswith("__mcap__/")  # beside Parquet, MCAP shards live where Parquet readers skip them
        twin = pq.read_table(out / name[len("__mcap__/"):].replace(".mcap", ".parquet"))
        assert table.to_pylist() == twin.to_pylist()
    valid = runner.invoke(app, ["validate", str(out)])
    assert valid.exit_code == 0 and "ok" in valid.output
    # The token is nowhere: not in a shard, the manifest, a cache file name or content.
    for path in list(out.rglob("*")) + list((tmp_path / "cache").rglob("*")):
        assert TOKEN not in str(path)
        if path.is_file():
            assert TOKEN.encode() not in path.read_bytes()
    md = pq.ParquetFile(out / sorted(n for n in manifest.shards if n.endswith(".parquet"))[0]).schema_arrow.metadata
    sources = json.loads(md[b"priorkit"])["sources"]
    assert sources["satellite"]["zooms"] == [18] and sources["sd"]["endpoint"].startswith("http://127.0.0.1")
    png = tmp_path / "frame.png"
    assert runner.invoke(app, ["render", str(out), "--frame", "10", "--out", str(png)]).exit_code == 0


def test_perturbed_hd_prior_records_its_offset(tmp_path):
    cfg = tmp_path / "perturbed.toml"
    cfg.write_text(
        f"""
[frames]
source = "av2"
logs = ["{LOG}"]
[hd.perturb]
sigma_x_m = 1.0
sigma_y_m = 0.5
sigma_theta_rad = 0.02
seed = 7
"""
    )
    for name in ("a", "b"):
        assert runner.invoke(app, ["extract", str(cfg), "--out", str(tmp_path / name)]).exit_code == 0
    a, b = _rows(tmp_path / "a"), _rows(tmp_path / "b")
    offsets = np.array([[r["hd_offset"]["x_m"], r["hd_offset"]["y_m"], r["hd_offset"]["theta_rad"]] for r in a])
    assert offsets.shape == (160, 3)
    assert 0.6 < offsets[:, 0].std() < 1.4 and 0.3 < offsets[:, 1].std() < 0.7
    assert [r["hd_offset"] for r in a] == [r["hd_offset"] for r in b]  # seeded: the same every run
    assert all(r["present"]["gt"] for r in a)


def test_lane_frames_give_thousands_of_split_frames(tmp_path):
    # The demo map's lanes sampled every metre: 4,179 poses, of which 2,080 see the archive's crop cut in
    # their window and are left out; the area split of the other 2,099 (100 m tiles, a 33.5 m buffer between
    # train and val so no val window overlaps a train one) keeps 783 train and 280 val frames.
    cfg = tmp_path / "lanes.toml"
    cfg.write_text(
        f"""
[frames]
source = "lanes"
logs = ["{LOG}"]
lane_spacing_m = 1.0
[sd]
osm = "{DATA / 'pittsburgh.osm.pbf'}"
[hd]
[output]
frames_per_shard = 1000
"""
    )
    result = runner.invoke(app, ["extract", str(cfg), "--out", str(tmp_path / "out"), "--workers", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads(runner.invoke(app, ["inspect", str(tmp_path / "out"), "--json"]).stdout)
    assert summary["frames"] == 783 + 280
    assert summary["frame_sources"] == {"lanes": summary["frames"]}
    assert summary["splits"] == {"train": 783, "val": 280}
    plan = json.loads(runner.invoke(app, ["plan", str(cfg), "--json"]).stdout.strip().splitlines()[0])
    assert plan["splits"] == {"train": 783, "val": 280}
    report = plan["area_split"]
    assert (report["train"], report["val"], report["dropped"], report["total"]) == (783, 280, 1036, 2099)
    assert report["at_crop_cut"] == 2080
    assert summary["presence"]["hd"] == {"present": summary["frames"]}


def test_nuscenes_dataroot_end_to_end(tmp_path):
    """A synthetic dataroot in the documented nuScenes format: one log per scene, keyframes, HD and GT."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_nuscenes", ROOT / "tests/data/nuscenes/make_nuscenes.py")
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    dataroot = mk.make_nuscenes(tmp_path / "nuscenes")
    cfg = tmp_path / "nuscenes.toml"
    cfg.write_text(
        f"""
[frames]
source = "nuscenes"
logs = ["{dataroot}"]
nuscenes_version = "v1.0-mini"
[hd]
corrections = {{ boston-seaport = [0.0, 0.0, 0.0] }}
"""
    )
    result = runner.invoke(app, ["extract", str(cfg), "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    summary = json.loads(runner.invoke(app, ["inspect", str(tmp_path / "out"), "--json"]).stdout)
    assert summary["logs"] == {"scene-0061": mk.KEYFRAMES, "scene-0103": mk.KEYFRAMES}  # 2 Hz keyframes
    assert summary["presence"]["hd"] == {"present": 2 * mk.KEYFRAMES}
    assert set(summary["gt_elements_per_class"]) == {"divider", "ped_crossing", "boundary"}
    assert {c["name"] for c in summary["crs"].values()} == {"nuscenes:boston-seaport"}
    bad = tmp_path / "bad.toml"
    bad.write_text(cfg.read_text().replace("boston-seaport = ", "boston = "))
    # A typo in a location's name is an error that lists the known ones.
    typo = runner.invoke(app, ["extract", str(bad), "--out", str(tmp_path / "out2")])
    assert typo.exit_code == 1 and "unknown nuScenes location 'boston'" in typo.output
    assert "boston-seaport, singapore-hollandvillage" in typo.output.replace("\n", "")


def test_overlapping_maps_share_one_area_split(tmp_path):
    """Two logs of one place: a place is val in both or train in both, never val in one and train in the other."""
    import shutil

    for name in ("log-a", "log-b"):
        shutil.copytree(LOG, tmp_path / name)
    cfg = tmp_path / "lanes.toml"
    cfg.write_text(
        """
[frames]
source = "lanes"
logs = ["log-a", "log-b"]
lane_spacing_m = 2.0
[hd]
"""
    )
    plan = [json.loads(line) for line in runner.invoke(app, ["plan", str(cfg), "--json"]).stdout.strip().splitlines()]
    assert [p["log_id"] for p in plan] == ["log-a-lanes", "log-b-lanes"]
    assert all(p["area_split"]["split_over_maps"] == 2 for p in plan)
    assert runner.invoke(app, ["extract", str(cfg), "--out", str(tmp_path / "out")]).exit_code == 0
    rows = _rows(tmp_path / "out")
    by_log: dict[str, dict[tuple[float, float], str]] = {}
    for r in rows:
        by_log.setdefault(r["log_id"], {})[(round(r["ego_x"], 2), round(r["ego_y"], 2))] = r["split"]
    a, b = by_log["log-a-lanes"], by_log["log-b-lanes"]
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert {"train", "val"} <= set(a.values())


def test_a_real_frame_at_the_archive_crop_has_no_hd_prior(tmp_path):
    """An ego on the map whose window holds a crop cut: the HD prior and GT are absent with that reason."""
    import shutil

    import pyarrow as pa
    import pyarrow.feather as feather

    from priorkit.sources.av2 import read_av2_log
    from priorkit.sources.hd_loader import load_hd_map

    log = tmp_path / LOG.name
    shutil.copytree(LOG, log)
    hd = load_hd_map(read_av2_log(LOG))
    cut = hd.cut_points[0]
    inside = np.array([np.mean(read_av2_log(LOG).x_m), np.mean(read_av2_log(LOG).y_m)])
    poses = np.array([inside, cut + (cut - inside) / np.linalg.norm(cut - inside) * -10.0])  # 10 m short of the cut
    feather.write_feather(
        pa.table({"timestamp_ns": [0, 100_000_000], "qw": [1.0, 1.0], "qx": [0.0, 0.0], "qy": [0.0, 0.0], "qz": [0.0, 0.0],
                  "tx_m": poses[:, 0], "ty_m": poses[:, 1], "tz_m": [0.0, 0.0]}),
        log / "city_SE3_egovehicle.feather",
    )
    cfg = tmp_path / "crop.toml"
    cfg.write_text(f'[frames]\nsource = "av2"\nlogs = ["{log}"]\n[hd]\n')
    assert runner.invoke(app, ["extract", str(cfg), "--out", str(tmp_path / "out")]).exit_code == 0
    first, second = _rows(tmp_path / "out")
    assert first["present"]["hd"] and first["present"]["gt"]
    assert hd.contains(*poses[1])  # on the map...
    assert second["absent_reason"]["hd"] == second["absent_reason"]["gt"] == "window reaches the HD map's crop edge"
    assert second["hd_points"] == [] and second["gt_points"] == []
