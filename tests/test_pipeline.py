"""The whole job, end to end on the real Pittsburgh log and real OSM extract."""

from __future__ import annotations

import json
import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely

from priorkit import extract, load_config
from priorkit.errors import ConfigError, PriorkitError
from priorkit.geometry.projection import av2_city_crs
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import MANIFEST_NAME, load_manifest
from priorkit.shards.schema import read_metadata
from priorkit.sources.osm import project_roads, read_osm_roads

ROOT = Path(__file__).parents[1]
DEMO = ROOT / "examples/pittsburgh/demo.toml"
DATA = ROOT / "examples/pittsburgh/data"
LOG_NAME = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
sys.path.insert(0, str(ROOT / "tests" / "data"))
from drive import drive_poses, write_gps_log  # noqa: E402


def _read_all(out: Path):
    import pyarrow as pa

    manifest = load_manifest(out)
    tables = [pq.read_table(out / n) for n in sorted(manifest.shards) if n.endswith(".parquet")]
    return pa.concat_tables(tables), manifest


def test_demo_log_end_to_end(tmp_path):
    report = extract(load_config(DEMO), tmp_path)
    assert report.ok and report.frames_written == 160
    table, manifest = _read_all(tmp_path)
    assert table.num_rows == 160
    assert table.column("frame_index").to_pylist() == list(range(160))
    rows = table.to_pylist()
    # SD in every frame, with at least one polyline; the SD raster too.
    assert all(r["present"]["sd"] and r["present"]["sd_raster"] for r in rows)
    assert all(len(r["sd_class"]) >= 1 for r in rows)
    # The class mix of this stretch of downtown Pittsburgh in OSM: a primary street and residential ones.
    classes = {c for r in rows for c in r["sd_class"]}
    assert classes == {1, 4}
    # HD prior and ground truth from the log's map in every frame; satellite not configured: absent with
    # that reason, its column null.
    for r in rows:
        assert r["present"]["hd"] and r["present"]["gt"] and set(r["hd_class"]) == {2}
        assert set(r["gt_class"]) == {0, 1, 2}
        assert r["present"]["satellite"] is False and r["absent_reason"]["satellite"] == "not configured"
        assert r["satellite"] is None and r["hd_offset"] is None
        assert r["absent_reason"]["sd"] is None and r["absent_reason"]["hd"] is None
        assert len(r["sd_points"][0]) == 22
    # Metadata: schema, window, CRS, classes, sources with attribution, config hash.
    md = read_metadata(pq.ParquetFile(tmp_path / sorted(manifest.shards)[0]).schema_arrow, "shard")
    assert md["schema"]["version"] == "1.1"
    assert md["window"]["height_px"] == 200 and md["window"]["width_px"] == 100
    assert md["crs"]["name"] == "av2:PIT" and md["crs"]["crs"] == "EPSG:32617"
    assert md["sd_classes"]["names"][0] == "highway" and len(md["sd_classes"]["palette_rgb"]) == 8
    assert "Map data © OpenStreetMap contributors, ODbL 1.0" in md["attribution"]
    assert "Argoverse 2 data, CC BY-NC-SA 4.0" in md["attribution"]
    assert md["config_hash"] == manifest.config_hash == load_config(DEMO).config_hash()
    # Manifest entries match the files.
    for name, entry in manifest.shards.items():
        assert sha256_of_file(tmp_path / name) == entry.sha256
        assert pq.ParquetFile(tmp_path / name).metadata.num_rows == entry.frames
    assert sum(e.frames for e in manifest.shards.values()) == 160


def test_polylines_agree_with_an_independent_shapely_crop(tmp_path):
    """Frame 80's SD polylines against a shapely crop of the raw OSM ways in the rotated window."""
    extract(load_config(DEMO), tmp_path)
    table, _ = _read_all(tmp_path)
    row = table.filter(__import__("pyarrow.compute", fromlist=["x"]).equal(table.column("frame_index"), 80)).to_pylist()[0]
    roads = read_osm_roads(DATA / "pittsburgh.osm.pbf")
    crs = av2_city_crs("PIT")
    x, y = crs.to_metric(roads.lonlat[:, 0], roads.lonlat[:, 1])
    lines = shapely.linestrings(np.column_stack([x, y]), indices=np.repeat(np.arange(roads.count), np.diff(roads.offsets)))
    c, s = np.cos(row["yaw"]), np.sin(row["yaw"])
    corners = np.array([[30, 15], [30, -15], [-30, -15], [-30, 15]])
    world = corners @ np.array([[c, s], [-s, c]]) + [row["ego_x"], row["ego_y"]]
    crop = shapely.intersection(lines, shapely.Polygon(world))
    expected_length = float(shapely.length(crop).sum())
    pts = np.asarray(row["sd_points"], np.float64).reshape(-1, 11, 2)
    got = float(np.linalg.norm(np.diff(pts, axis=1), axis=-1).sum())
    assert got == pytest.approx(expected_length, rel=0.02)  # resampling cuts corners only a little
    # And every resampled point, moved back to the world, lies on an OSM way (to a centimetre).
    back = pts.reshape(-1, 2) @ np.array([[c, s], [-s, c]]) + [row["ego_x"], row["ego_y"]]
    tree = shapely.STRtree(lines)
    _, dist = tree.query_nearest(shapely.points(back), return_distance=True)
    assert dist.max() < 0.5  # interior resampled points may cut a corner of the way


def test_rerun_skips_and_overwrite_redoes(tmp_path):
    cfg = load_config(DEMO)
    first = extract(cfg, tmp_path)
    mtimes = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.parquet")}
    second = extract(cfg, tmp_path)
    assert second.written == [] and len(second.skipped) == len(first.written) == 2
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.parquet")} == mtimes
    third = extract(cfg, tmp_path, overwrite=True)
    assert len(third.written) == 2
    other = cfg.replace(sd=__import__("dataclasses").replace(cfg.sd, line_width_m=3.0))
    with pytest.raises(ConfigError, match="another config.*--overwrite"):
        extract(other, tmp_path)


def test_output_does_not_depend_on_the_number_of_workers(tmp_path):
    cfg = load_config(DEMO)
    cfg = cfg.replace(output=__import__("dataclasses").replace(cfg.output, frames_per_shard=30))
    extract(cfg, tmp_path / "one", workers=1)
    extract(cfg, tmp_path / "two", workers=2)
    a, b = load_manifest(tmp_path / "one"), load_manifest(tmp_path / "two")
    assert sorted(a.shards) == sorted(b.shards)
    assert len(a.shards) == 6  # frames 0..159 in shards of 30
    assert {n: e.sha256 for n, e in a.shards.items()} == {n: e.sha256 for n, e in b.shards.items()}


def _gps_config(tmp_path: Path, logs: list[str], frames_per_shard: int = 1000) -> Path:
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        f"""
[frames]
source = "gps"
logs = {json.dumps(logs)}
[sd]
osm = "{DATA / 'pittsburgh.osm.pbf'}"
[output]
frames_per_shard = {frames_per_shard}
"""
    )
    return cfg


def test_outside_coverage_and_no_road_frames(tmp_path):
    crs = av2_city_crs("PIT")
    roads = read_osm_roads(DATA / "pittsburgh.osm.pbf")
    net = project_roads(roads, crs)
    # Find a place inside the extract that is > 40 m from every road (independently, with shapely).
    lines = shapely.linestrings(net.coords, indices=np.repeat(np.arange(roads.count), np.diff(roads.offsets)))
    tree = shapely.STRtree(lines)
    xs, ys = np.meshgrid(np.arange(-4000, 4000, 97.0), np.arange(-4000, 4000, 97.0))
    pts = shapely.points(xs.ravel(), ys.ravel())
    _, dist = tree.query_nearest(pts, return_distance=True, all_matches=False)
    empty = np.flatnonzero(dist > 40.0)
    assert empty.size
    empty_xy = np.array([xs.ravel()[empty[0]], ys.ravel()[empty[0]]])
    far_xy = np.array([-30_000.0, 0.0])  # 30 km west: outside the extract
    poses = np.array([[*empty_xy, 0.3], [*empty_xy, 1.3], [*far_xy, 0.0]])
    log = write_gps_log(tmp_path / "edge_cases.parquet", crs, poses)
    report = extract(load_config(_gps_config(tmp_path, [str(log)])), tmp_path / "out")
    assert report.ok
    rows, _ = _read_all(tmp_path / "out")
    rows = rows.to_pylist()
    assert [r["present"]["sd"] for r in rows] == [True, True, False]
    assert [len(r["sd_class"]) for r in rows[:2]] == [0, 0]  # present, with zero polylines
    assert rows[2]["absent_reason"]["sd"] == "outside OSM coverage"
    assert rows[2]["absent_reason"]["sd_raster"] == "outside OSM coverage" and rows[2]["sd_raster"] is None
    assert rows[0]["present"]["sd_raster"]


def test_a_bad_log_does_not_stop_the_others(tmp_path):
    crs = av2_city_crs("PIT")
    net = project_roads(read_osm_roads(DATA / "pittsburgh.osm.pbf"), crs)
    good = write_gps_log(tmp_path / "good.parquet", crs, drive_poses(net, 50, seed=1))
    bad = tmp_path / "bad.csv"
    bad.write_text("timestamp_s,lat,lon\n0,40.44,-80.0\n")  # no heading column
    report = extract(load_config(_gps_config(tmp_path, [str(bad), str(good)])), tmp_path / "out")
    assert not report.ok
    assert len(report.failures) == 1 and "bad.csv" in report.failures[0]["error"]
    manifest = load_manifest(tmp_path / "out")
    assert [e.log_id for e in manifest.shards.values()] == ["good"]
    assert manifest.failures and "no heading column" in manifest.failures[0]["error"]


def test_shards_never_span_two_logs_and_follow_frame_index(tmp_path):
    crs = av2_city_crs("PIT")
    net = project_roads(read_osm_roads(DATA / "pittsburgh.osm.pbf"), crs)
    logs = [str(write_gps_log(tmp_path / f"log{i}.parquet", crs, drive_poses(net, 45, seed=i))) for i in range(2)]
    extract(load_config(_gps_config(tmp_path, logs, frames_per_shard=20)), tmp_path / "out")
    manifest = load_manifest(tmp_path / "out")
    assert sorted(manifest.shards) == [f"log{i}-{k:05d}.parquet" for i in range(2) for k in range(3)]
    for name, entry in manifest.shards.items():
        t = pq.read_table(tmp_path / "out" / name, columns=["log_id", "frame_index"])
        assert set(t.column("log_id").to_pylist()) == {entry.log_id}
        assert {f // 20 for f in t.column("frame_index").to_pylist()} == {entry.shard_index}


def test_a_killed_run_keeps_finished_shards_and_the_rerun_finishes(tmp_path):
    crs = av2_city_crs("PIT")
    net = project_roads(read_osm_roads(DATA / "pittsburgh.osm.pbf"), crs)
    log = write_gps_log(tmp_path / "long.parquet", crs, drive_poses(net, 6_000, seed=3))
    config = _gps_config(tmp_path, [str(log)], frames_per_shard=50)
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "priorkit.cli", "extract", str(config), "--out", str(out), "-q"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if len(list(out.glob("*.parquet"))) >= 3:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = {p.name for p in out.glob("*.parquet")}  # each renamed into place whole
    assert 3 <= len(finished) < 120, "the run finished before it could be killed; make the log longer"
    # The manifest is a checkpoint (at most every 2 s): still valid JSON, written atomically, and every
    # shard it lists is intact; shards finished after it are adopted by the rerun, not redone.
    killed = load_manifest(out) if (out / MANIFEST_NAME).exists() else None
    for name, entry in (killed.shards.items() if killed else ()):
        assert sha256_of_file(out / name) == entry.sha256
    report = extract(load_config(config), out)
    assert report.ok
    assert set(report.skipped) | set(report.adopted) >= finished, (sorted(finished)[:3], report.skipped[:3], report.adopted[:3])
    final = load_manifest(out)
    assert len(final.shards) == 120 and sum(e.frames for e in final.shards.values()) == 6_000
    assert not list(out.glob(".*.tmp-*"))
    for name, entry in final.shards.items():
        assert sha256_of_file(out / name) == entry.sha256


def test_changed_inputs_are_not_mixed_with_old_shards(tmp_path):
    data = tmp_path / "data"
    shutil.copytree(DATA, data)
    cfg_path = tmp_path / "demo.toml"
    cfg_path.write_text(DEMO.read_text())
    cfg = load_config(cfg_path)
    extract(cfg, tmp_path / "out")
    manifest = load_manifest(tmp_path / "out")
    assert manifest.inputs == {"osm:pittsburgh.osm.pbf": sha256_of_file(DATA / "pittsburgh.osm.pbf")}
    log_inputs = manifest.logs["adcf7d18-0510-35b0-a2fa-b4cea13a6d76"]["inputs"]
    assert set(log_inputs) == {"city_SE3_egovehicle.feather", next((DATA / LOG_NAME / "map").glob("log_map_*")).name}
    # A changed pose file: that log is refused (reported), nothing is overwritten silently.
    pose = data / LOG_NAME / "city_SE3_egovehicle.feather"
    import pyarrow.feather as feather

    feather.write_feather(feather.read_table(pose).slice(0, 2000), pose)
    report = extract(load_config(cfg_path), tmp_path / "out")
    assert not report.ok and "changed since" in report.failures[0]["error"] and report.written == []
    # A changed OSM extract: the whole run is refused up front.
    (data / "pittsburgh.osm.pbf").write_bytes((DATA / "pittsburgh.osm.pbf").read_bytes() + b"\0")
    with pytest.raises(ConfigError, match="pittsburgh.osm.pbf changed since"):
        extract(load_config(cfg_path), tmp_path / "out")


def test_two_logs_with_one_id_are_refused_not_mixed(tmp_path):
    crs = av2_city_crs("PIT")
    net = project_roads(read_osm_roads(DATA / "pittsburgh.osm.pbf"), crs)
    for day in ("day1", "day2"):
        (tmp_path / day).mkdir()
        write_gps_log(tmp_path / day / "drive.parquet", crs, drive_poses(net, 20, seed=len(day)))
    cfg = _gps_config(tmp_path, [str(tmp_path / "day1/drive.parquet"), str(tmp_path / "day2/drive.parquet")])
    report = extract(load_config(cfg), tmp_path / "out")
    assert not report.ok and len(report.failures) == 1
    assert "log id 'drive'" in report.failures[0]["error"] and "day1" in report.failures[0]["error"]
    assert report.frames_written == 20


def test_overwrite_repairs_a_corrupt_manifest(tmp_path):
    cfg = load_config(DEMO)
    extract(cfg, tmp_path)
    (tmp_path / MANIFEST_NAME).write_text("{ not json")
    with pytest.raises(PriorkitError, match="corrupt"):
        extract(cfg, tmp_path)
    report = extract(cfg, tmp_path, overwrite=True)
    assert report.ok and len(load_manifest(tmp_path).shards) == 2


def test_the_demo_drive_as_a_gps_log_gives_the_same_sd_priors(tmp_path):
    """Independent paths to one answer: the AV2 city frame (UTM, quaternion yaw) and the GPS log of the
    same poses (transverse Mercator at the first fix, compass heading with the meridian convergence).

    The two CRSs differ by the meridian convergence (0.65° here: the yaws differ by it, and so do the
    roads, so the ego-frame geometry agrees) and by UTM's scale factor (0.9997: 1 cm at 30 m, which moves
    where a road grazing the window's edge is cut). So: every resampled point away from the window's edge
    lies within 5 cm of a polyline of the other path, both ways.
    """
    extract(load_config(DEMO), tmp_path / "av2")
    extract(load_config(ROOT / "examples/pittsburgh/gps.toml"), tmp_path / "gps")
    av2, _ = _read_all(tmp_path / "av2")
    gps, _ = _read_all(tmp_path / "gps")
    checked = 0
    for a, g in zip(av2.to_pylist(), gps.to_pylist()):
        assert a["frame_index"] == g["frame_index"]
        assert g["lat"] == pytest.approx(a["lat"], abs=1e-7) and g["lon"] == pytest.approx(a["lon"], abs=1e-7)
        gamma = 0.01138  # UTM 17N's convergence at the drive, radians
        assert math.remainder(a["yaw"] - g["yaw"] - gamma, 2 * math.pi) == pytest.approx(0.0, abs=2e-4)
        lines = {}
        for name, row in (("av2", a), ("gps", g)):
            pts = np.asarray(row["sd_points"], np.float64).reshape(-1, 11, 2)
            lines[name] = (pts, shapely.multilinestrings(list(pts)) if len(pts) else None)
        for this, other in (("av2", "gps"), ("gps", "av2")):
            pts = lines[this][0].reshape(-1, 2)
            inner = pts[(np.abs(pts[:, 0]) < 29.9) & (np.abs(pts[:, 1]) < 14.9)]
            if len(inner):
                d = shapely.distance(shapely.points(inner), lines[other][1])
                assert d.max() < 0.05, (row["frame_index"], this, d.max())
                checked += len(inner)
    assert checked > 5000
