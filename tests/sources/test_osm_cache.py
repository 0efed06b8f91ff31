"""The tiled OSM road cache and `[sd] osm` lists (issue 11, "OSM of any size, read once").

Real extracts only: the bundled Pittsburgh extract, ``tests/data/kouvola.osm.pbf`` (cut without complete
ways) and ``west-oakland.osm.bz2`` (XML), and merges of them written with pyosmium at test time
(``tests/data/osm_synth.py``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import osmium
import pyarrow.parquet as pq
import pytest

import priorkit
import priorkit.pipeline.frames
from priorkit.config import SdConfig, load_config
from priorkit.errors import ConfigError, OsmError
from priorkit.sources import osm_cache, osm_log
from priorkit.sources.osm import _read, piece_bounds, project_roads, roads_in_bbox
from priorkit.sources.osm_cache import cache_folder, ensure_road_cache
from priorkit.sources.osm_log import OsmCoverageError, choose_extract, open_extract, roads_bbox_lonlat

ROOT = Path(__file__).parents[2]
sys.path.insert(0, str(ROOT / "tests" / "data"))
import bad_inputs as bad  # noqa: E402
from osm_synth import merge_extracts  # noqa: E402

DATA = ROOT / "examples/pittsburgh/data"
PITTSBURGH = DATA / "pittsburgh.osm.pbf"
KOUVOLA = ROOT / "tests/data/kouvola.osm.pbf"
OAKLAND = ROOT / "tests/data/west-oakland.osm.bz2"
DEMO = ROOT / "examples/pittsburgh/demo.toml"
FIELDS = ("lonlat", "offsets", "sd_class", "way_id")


def _same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in FIELDS)


@pytest.fixture(scope="module")
def merged(tmp_path_factory) -> Path:
    """Pittsburgh, Kouvola and West Oakland merged into one extract (sorted by id, no header box)."""
    out = tmp_path_factory.mktemp("merged") / "three-cities.osm.pbf"
    return merge_extracts([PITTSBURGH, KOUVOLA, OAKLAND], out)


def _demo(tmp_path: Path, osm: str, extra: str = "", name: str = "demo.toml") -> Path:
    """The demo config with ``[sd] osm = <osm>`` (TOML text), the cache in tmp_path and ``extra`` in [sd]."""
    text = DEMO.read_text().replace('"data/', f'"{DATA}/')
    text = text.replace(f'osm = "{DATA}/pittsburgh.osm.pbf"', f"osm = {osm}{extra}")
    text = text.replace('dir = ".priorkit-cache"', f'dir = "{tmp_path / "cache"}"')
    cfg = tmp_path / name
    cfg.write_text(text)
    return cfg


@pytest.mark.parametrize("path", [PITTSBURGH, KOUVOLA, OAKLAND], ids=lambda p: p.name)
def test_cache_holds_exactly_the_direct_reads_roads(tmp_path, path):
    direct = _read(path)
    cache = ensure_road_cache(path, tmp_path)
    whole = cache.roads(direct.bounds_lonlat)
    assert _same(whole, direct) and whole.describe() == direct.describe()
    assert cache.meta["bounds_source"] == direct.bounds_source and cache.meta["format_version"] == osm_cache.CACHE_FORMAT_VERSION
    # A small box: the tiles it touches, then the pieces whose box meets it, as from the direct read.
    b = direct.bounds_lonlat
    box = (b[0] + 0.3 * (b[2] - b[0]), b[1] + 0.3 * (b[3] - b[1]), b[0] + 0.4 * (b[2] - b[0]), b[1] + 0.35 * (b[3] - b[1]))
    near = roads_in_bbox(direct, box)
    assert near.count > 0 and _same(roads_in_bbox(cache.roads(box), box), near)


def test_a_disk_backed_node_index_gives_the_same_roads(tmp_path, monkeypatch):
    monkeypatch.setattr(osm_cache, "FILE_INDEX_BYTES", 0)
    cache = ensure_road_cache(KOUVOLA, tmp_path)
    assert cache.meta["node_index"] == "sparse_file_array"
    assert not list(tmp_path.rglob("nodes.idx")) and not list((tmp_path / "osm/roads").glob(".tmp-*"))
    direct = _read(KOUVOLA)
    assert _same(cache.roads(direct.bounds_lonlat), direct)
    assert (cache.meta["missing_node_refs"], cache.meta["hole_node_refs"], cache.meta["split_missing"]) == (446, 0, 54)


def test_a_piece_across_tiles_is_found_from_either_and_loaded_once(tmp_path):
    cache = ensure_road_cache(PITTSBURGH, tmp_path)
    direct = _read(PITTSBURGH)
    assert len(cache.tiles) > 1
    rows = sum(pq.read_metadata(cache.folder / f).num_rows for f in cache.meta["files"])
    assert rows > direct.count  # pieces that cross a tile edge are in both tiles
    # Every piece's own box finds it (a segment that crosses tiles is in every tile its box touches).
    b = piece_bounds(direct)
    for i in np.random.default_rng(0).choice(direct.count, 200, replace=False).tolist():
        got = cache.roads(tuple(b[i]))
        assert direct.way_id[i] in got.way_id
        assert np.unique(got.way_id, return_counts=True)[1].max() <= np.unique(direct.way_id, return_counts=True)[1].max()


def test_the_demo_sd_priors_from_the_cache_of_a_merged_extract_are_those_of_the_city_extract(tmp_path, merged):
    city = load_config(_demo(tmp_path, '"data/pittsburgh.osm.pbf"'.replace("data/", f"{DATA}/"), '\nosm_cache = "never"', "city.toml"))
    big = load_config(_demo(tmp_path, f'"{merged}"', '\nosm_cache = "always"', "merged.toml"))
    a = priorkit.extract(city, tmp_path / "city")
    b = priorkit.extract(big, tmp_path / "merged", workers=2)  # the cache is built once, before the workers fork
    assert a.ok and b.ok and len(list((tmp_path / "cache").glob("osm/roads/*/meta.json"))) == 1
    assert not list((tmp_path / "cache").glob("osm/roads/.tmp-*"))
    ta = pq.read_table(tmp_path / "city").sort_by("timestamp_ns")
    tb = pq.read_table(tmp_path / "merged").sort_by("timestamp_ns")
    sd_columns = [c for c in ta.column_names if c.startswith("sd")]
    assert sd_columns and ta.num_rows == tb.num_rows == 160
    for c in sd_columns:
        assert ta.column(c).equals(tb.column(c)), c
    n_present = sum(1 for v in ta.column("sd_present").to_pylist() if v) if "sd_present" in ta.column_names else None
    assert n_present is None or n_present > 0


def test_a_changed_extract_or_format_version_rebuilds(tmp_path, monkeypatch):
    path = tmp_path / "kouvola.osm.pbf"
    shutil.copy(KOUVOLA, path)
    first = ensure_road_cache(path, tmp_path / "c")
    assert first.folder == cache_folder(path, tmp_path / "c")
    # The same file in place: the same folder, not rebuilt.
    stamp = (first.folder / "meta.json").stat().st_mtime_ns
    assert ensure_road_cache(path, tmp_path / "c").folder == first.folder
    assert (first.folder / "meta.json").stat().st_mtime_ns == stamp
    # Another extract under the same name: a new fingerprint, a new folder with its roads.
    merge_extracts([OAKLAND], path)
    second = ensure_road_cache(path, tmp_path / "c")
    assert second.folder != first.folder and second.meta["pieces"] == _read(OAKLAND).count
    # Only the mtime changes: rebuilt too (an edit of the same size cannot hide).
    os.utime(path, ns=(stamp, stamp + 10**9))
    assert ensure_road_cache(path, tmp_path / "c").folder not in (first.folder, second.folder)
    # A new cache format: a new folder, and a folder whose meta says another version is not trusted.
    monkeypatch.setattr(osm_cache, "CACHE_FORMAT_VERSION", 99)
    v99 = ensure_road_cache(path, tmp_path / "c")
    assert v99.folder.name.endswith("-v99") and v99.meta["format_version"] == 99
    meta = json.loads((v99.folder / "meta.json").read_text())
    meta["format_version"] = 98
    (v99.folder / "meta.json").write_text(json.dumps(meta))
    rebuilt = ensure_road_cache(path, tmp_path / "c")
    assert rebuilt.meta["format_version"] == 99 and _same(rebuilt.roads(rebuilt.bounds_lonlat), _read(OAKLAND))


_BUILDER = """
import logging, sys
logging.basicConfig(level=logging.INFO, format="%(message)s")
from priorkit.sources.osm_cache import ensure_road_cache
cache = ensure_road_cache(sys.argv[1], sys.argv[2])
print(cache.folder, cache.meta["pieces"])
"""


def test_concurrent_builders_build_once_and_agree(tmp_path):
    procs = [
        subprocess.Popen([sys.executable, "-c", _BUILDER, str(PITTSBURGH), str(tmp_path)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
        for _ in range(3)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], outs
    assert len({o[0] for o in outs}) == 1  # one folder, one piece count
    assert sum(o[1].count("building the OSM road cache") for o in outs) == 1
    roads_dir = tmp_path / "osm/roads"
    assert [p.name for p in roads_dir.iterdir() if p.is_dir()] == [Path(outs[0][0].split()[0]).name]
    cache = ensure_road_cache(PITTSBURGH, tmp_path)
    assert _same(cache.roads(cache.bounds_lonlat), _read(PITTSBURGH))


def test_a_damaged_or_truncated_tile_is_an_error_naming_it_never_other_roads(tmp_path):
    config = load_config(_demo(tmp_path, f'"{PITTSBURGH}"', '\nosm_cache = "always"'))
    frames = next(iter(priorkit.pipeline.frames.iter_log_frames(config)))
    cache = ensure_road_cache(PITTSBURGH, config.cache.dir)
    box = roads_bbox_lonlat(frames, config.window, config.sd.line_width_m)
    tile = osm_cache.tiles_of_bbox(box)[0]
    (name,) = [n for n in cache.meta["files"] if n.startswith(f"tiles/{tile[0]}/{tile[1]}/")]
    file = cache.folder / name
    good = file.read_bytes()
    for damaged in (good[: len(good) // 2], good[:100] + bytes([good[100] ^ 1]) + good[101:]):
        file.write_bytes(damaged)
        osm_cache._TILES.clear()  # a fresh process
        with pytest.raises(OsmError, match=f"{file}.*missing or damaged.*delete the folder"):
            cache.roads(box)
        report = priorkit.extract(config, tmp_path / "out", overwrite=True)
        assert not report.ok and name.split("/")[-1] in report.failures[0]["error"]
    file.write_bytes(good)
    osm_cache._TILES.clear()
    assert priorkit.extract(config, tmp_path / "out", overwrite=True).ok


def test_a_log_outside_every_extract_is_reported_by_plan_and_extract(tmp_path):
    cfg = load_config(_demo(tmp_path, f'["{KOUVOLA}", "{OAKLAND}"]'))
    (entry,) = priorkit.plan(cfg)
    msg = entry["sd"]["error"]
    assert "adcf7d18-0510-35b0-a2fa-b4cea13a6d76" in msg and "no [sd] osm extract holds all its windows" in msg
    assert "kouvola.osm.pbf (bounds" in msg and "west-oakland.osm.bz2 (bounds" in msg and "outside all of them" in msg
    assert "hd" in entry and "error" not in entry  # the rest of the log still plans
    report = priorkit.extract(cfg, tmp_path / "out")
    assert report.failures and not report.written  # each of the log's shards fails, naming it and the extracts
    for failure in report.failures:
        assert "no [sd] osm extract holds all its windows" in failure["error"] and "kouvola.osm.pbf" in failure["error"]


def _retagged(src: Path, out: Path, way_ids: set[int]) -> Path:
    """``src`` with the given ways' highway tag set to "service" (another version of the same city)."""
    writer = osmium.SimpleWriter(str(out))
    try:
        for obj in osmium.FileProcessor(str(src)):
            if obj.is_way() and obj.id in way_ids:
                tags = {t.k: t.v for t in obj.tags}
                tags["highway"] = "service" if tags.get("highway") != "service" else "residential"
                writer.add_way(obj.replace(tags=tags))
            elif obj.is_way():
                writer.add_way(obj)
            elif obj.is_node():
                writer.add_node(obj)
    finally:
        writer.close()
    return out


def test_two_extracts_that_hold_a_log_with_different_roads_are_refused_same_roads_are_fine(tmp_path, merged):
    base = load_config(_demo(tmp_path, f'"{PITTSBURGH}"'))
    frames = next(iter(priorkit.pipeline.frames.iter_log_frames(base)))
    near = choose_extract(base, frames)[1]
    other = _retagged(PITTSBURGH, tmp_path / "pittsburgh-other.osm.pbf", {int(near.way_id[0])})
    cfg = load_config(_demo(tmp_path, f'["{PITTSBURGH}", "{other}"]', name="two.toml"))
    with pytest.raises(OsmCoverageError) as exc:
        choose_extract(cfg, frames)
    msg = str(exc.value)
    assert "adcf7d18" in msg and "pittsburgh.osm.pbf and pittsburgh-other.osm.pbf both hold all" in msg and "differ" in msg
    assert "differ" in priorkit.plan(cfg)[0]["sd"]["error"]
    # The city and a merge holding it: the same roads near the log, the first listed is used.
    same = load_config(_demo(tmp_path, f'["{merged}", "{PITTSBURGH}"]', '\nosm_cache = "always"', name="same.toml"))
    extract, roads = choose_extract(same, frames)
    assert extract.path == merged and _same(roads, near) and extract.cache is not None
    (entry,) = priorkit.plan(same)
    assert entry["sd"]["osm"] == merged.name and entry["sd"]["frames_in_coverage"] == 160
    assert entry["sd"]["ways"] == _read(merged).count > entry["sd"]["ways_near_log"] > 0


def test_a_log_projects_only_the_roads_near_it_with_the_same_priors():
    config = load_config(DEMO)
    frames = next(iter(priorkit.pipeline.frames.iter_log_frames(config)))
    full = _read(PITTSBURGH)
    near = choose_extract(config, frames)[1]
    assert 0 < near.count < full.count / 10 and near.describe() == full.describe()
    from priorkit.priors.sd_vector import batch_segments, sd_vector_priors, window_corners_world

    def priors(roads):
        net = project_roads(roads, frames.crs)
        corners = window_corners_world(config.window, frames.x_m, frames.y_m, frames.yaw_rad, margin_m=1.05)
        off, chunks = net.query_windows(corners)
        batch = batch_segments(net, off, chunks, np.arange(len(frames)), frames.x_m, frames.y_m, frames.yaw_rad)
        return sd_vector_priors(batch, config.window, net.sd_class)

    for p, q in zip(priors(full), priors(near)):
        assert np.array_equal(p.points, q.points) and np.array_equal(p.classes, q.classes)


def test_globs_and_one_string_in_sd_osm(tmp_path):
    for name in ("a.osm.pbf", "b.osm.pbf"):
        shutil.copy(KOUVOLA, tmp_path / name)
    cfg = load_config(_demo(tmp_path, '["*.osm.pbf", "' + str(OAKLAND) + '"]'))
    assert cfg.sd.osm == (tmp_path / "a.osm.pbf", tmp_path / "b.osm.pbf", OAKLAND)
    with pytest.raises(ConfigError, match=r"\[sd\] osm glob 'none\*.osm.pbf' matches no extract"):
        load_config(_demo(tmp_path, '["none*.osm.pbf"]', name="none.toml"))
    # One path as a string or a list of one: the same config, hashed as before lists existed.
    one = load_config(_demo(tmp_path, f'"{PITTSBURGH}"', name="one.toml"))
    listed = load_config(_demo(tmp_path, f'["{PITTSBURGH}"]', name="listed.toml"))
    assert one.sd.osm == listed.sd.osm == (PITTSBURGH,) and one.config_hash() == listed.config_hash()
    # How the roads are read is not what they are.
    cached = one.replace(sd=dataclasses.replace(one.sd, osm_cache="always"))
    assert cached.config_hash() == one.config_hash()
    with pytest.raises(ConfigError, match="osm_cache must be one of auto, always, never"):
        SdConfig(osm=PITTSBURGH, osm_cache="sometimes")


def test_holes_are_refused_through_the_cache_as_by_the_direct_read(tmp_path):
    broken = bad.write_osm_without_nodes(bad.OAKLAND_OSM, tmp_path / "west-oakland-holes.osm")
    sd = SdConfig(osm=broken, osm_cache="always")
    with pytest.raises(OsmError, match=r"west-oakland-holes.osm looks broken: 37 of the 256 node references"):
        open_extract(broken, sd, tmp_path / "cache")
    assert open_extract(broken, dataclasses.replace(sd, max_missing_node_fraction=0.2), tmp_path / "cache").cache is not None


def test_auto_reads_small_extracts_directly_and_large_ones_through_the_cache(tmp_path, monkeypatch):
    sd = SdConfig(osm=KOUVOLA)
    assert open_extract(KOUVOLA, sd, tmp_path).roads is not None and not (tmp_path / "osm").exists()
    monkeypatch.setattr(osm_log, "OSM_CACHE_AUTO_BYTES", KOUVOLA.stat().st_size)
    assert open_extract(KOUVOLA, sd, tmp_path).cache is not None


@pytest.mark.parametrize("source", ["demo", "gps", "utm-edge"])
def test_the_degree_box_holds_the_exact_box_of_every_window(source):
    """The conservative box from the frames' own WGS84 fixes holds the exact box (pyproj's inverse of every
    window corner), so the quick coverage test never calls a window inside that is not."""
    from priorkit.geometry.projection import LogCRS, utm_epsg
    from priorkit.priors.sd_vector import window_corners_world

    config = load_config(DEMO if source != "gps" else ROOT / "examples/pittsburgh/gps.toml")
    frames = next(iter(priorkit.pipeline.frames.iter_log_frames(config)))
    if source == "utm-edge":  # the demo drive moved 4.4 degrees west: 3.4 degrees off UTM 17's central meridian
        crs = LogCRS(name="utm-edge", crs=utm_epsg(17))
        lon0 = frames.lon_deg - 4.4
        x, y = crs.to_metric(lon0, frames.lat_deg)
        frames = dataclasses.replace(frames, crs=crs, x_m=x, y_m=y, lon_deg=lon0)
    w = config.window
    corners = window_corners_world(w, frames.x_m, frames.y_m, frames.yaw_rad)
    lon, lat = frames.crs.to_lonlat(corners[..., 0], corners[..., 1])
    box = osm_log.degree_box(frames, w.half_diagonal_m)
    assert box[0] < lon.min() and box[1] < lat.min() and lon.max() < box[2] and lat.max() < box[3]
    assert osm_log._contains(box, osm_log.log_bbox_lonlat(frames, w))
    # Not wastefully large: within twice the exact box's margin.
    exact = osm_log.log_bbox_lonlat(frames, w)
    assert (exact[1] - box[1]) < 2 * w.half_diagonal_m / 110_574
    # The quick test says inside for the demo inside Pittsburgh, and "check exactly" for a box at its edge.
    city = _read(PITTSBURGH).bounds_lonlat
    if source != "utm-edge":
        assert osm_log.windows_surely_inside(city, frames, w)
        edge = (city[0], city[1], city[2], float(frames.lat_deg.max()))
        assert not osm_log.windows_surely_inside(edge, frames, w)


def test_tiles_follow_the_slippy_map_formula_and_a_drive_loads_its_corridor():
    import math

    def slippy(lon, lat, z):  # the OSM wiki's formula, independently
        n = 2**z
        return int((lon + 180.0) / 360.0 * n), int((1.0 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2.0 * n)

    for lon, lat in ((-80.0, 40.44), (26.95, 60.53), (-122.3, 37.807), (179.99, -85.0), (-180.0, 0.0)):
        assert osm_cache.tiles_of_bbox((lon, lat, lon, lat)) == [slippy(lon, lat, osm_cache.TILE_ZOOM)]
    assert slippy(-80.0, 40.44, 12) == (1137, 1544)  # by hand: asinh(tan 40.44°) = 0.7717, (1 - 0.7717 / pi) / 2 * 4096 = 1544.9
    # A diagonal drive over 2 x 2 degrees: its windows' tiles, far fewer than its bounding rectangle's.
    t = np.linspace(0.0, 2.0, 2000)
    boxes = np.column_stack([-80.0 + t - 1e-3, 40.0 + t - 1e-3, -80.0 + t + 1e-3, 40.0 + t + 1e-3])
    corridor = osm_cache.tiles_of_boxes(boxes)
    rectangle = set(osm_cache.tiles_of_bbox((-80.001, 39.999, -77.999, 42.001)))
    assert corridor < rectangle and len(corridor) < len(rectangle) / 10
    assert all(set(osm_cache.tiles_of_bbox(tuple(b))) <= corridor for b in boxes[::97])


def test_a_truncated_extract_fails_the_build_and_leaves_no_cache(tmp_path):
    cut = tmp_path / "pittsburgh-cut.osm.pbf"
    cut.write_bytes(PITTSBURGH.read_bytes()[: PITTSBURGH.stat().st_size // 2])
    with pytest.raises(OsmError, match="pittsburgh-cut.osm.pbf cannot be read .*truncated"):
        ensure_road_cache(cut, tmp_path / "cache")
    assert [p.name for p in (tmp_path / "cache/osm/roads").iterdir() if p.is_dir()] == []
