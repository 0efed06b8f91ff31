"""Overpass fetch against a loopback Overpass-compatible server answering from the Pittsburgh extract."""

from __future__ import annotations

import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

sys.path.append(str(Path(__file__).resolve().parents[1]))  # tests/servers.py
from servers import OverpassServer  # noqa: E402

from priorkit.errors import FetchError  # noqa: E402
from priorkit.fetch import fetch_overpass, overpass_osm_path  # noqa: E402
from priorkit.sources.overpass import build_query, merge_osm_xml, split_bbox  # noqa: E402
from priorkit.sources.osm import read_osm_roads  # noqa: E402

PBF = Path(__file__).resolve().parents[2] / "examples/pittsburgh/data/pittsburgh.osm.pbf"
BBOX = (-80.010, 40.435, -79.990, 40.450)  # downtown Pittsburgh, min_lon, min_lat, max_lon, max_lat
FAST = dict(timeout_s=2.0, max_retries=3, backoff_base_s=0.01, backoff_max_s=0.05)


@pytest.fixture()
def server():
    with OverpassServer(PBF) as s:
        yield s


def _way_ids(path: Path) -> set[int]:
    return {int(e.get("id")) for e in ET.parse(path).getroot().iter("way")}


def test_query_and_split():
    q = build_query(BBOX, timeout_s=60)
    assert q == "[out:xml][timeout:60];(way[highway](40.4350000,-80.0100000,40.4500000,-79.9900000);>;);out body;"
    parts = split_bbox(BBOX, 0.01)
    assert len(parts) == 4  # 0.02 x 0.015 degrees in 0.01 tiles: 2 x 2
    assert parts[0][:2] == BBOX[:2] and parts[-1][2:] == BBOX[2:]
    assert all(p[2] - p[0] <= 0.01 + 1e-12 and p[3] - p[1] <= 0.01 + 1e-12 for p in parts)
    assert split_bbox(BBOX, 1.0) == [BBOX]
    with pytest.raises(FetchError, match="min_lon"):
        split_bbox((1.0, 2.0, 0.5, 3.0), 0.1)


def test_fetch_tiles_merges_caches_and_reruns_nothing(server, tmp_path):
    progress = []
    out = fetch_overpass(server.endpoint, BBOX, tmp_path, 0.01, progress=lambda d, t, r: progress.append((d, t)), **FAST)
    assert out == overpass_osm_path(server.endpoint, BBOX, tmp_path, 0.01) and out.is_file()
    assert progress == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert len(server.log) == 4 and server.max_in_flight == 1  # one request at a time
    for path, form, _ in server.log:
        assert path == "/api/interpreter"
        assert form["data"].startswith("[out:xml]") and "(way[highway](" in form["data"]
        assert form["data"].endswith(";>;);out body;")
    # the merge is the whole bbox's answer: every way once, every node of every way present
    whole = ET.fromstring(server.answer(BBOX[1], BBOX[0], BBOX[3], BBOX[2]))
    merged = ET.parse(out).getroot()
    ways = [int(w.get("id")) for w in merged.iter("way")]
    assert len(ways) == len(set(ways)) > 50
    assert set(ways) == {int(w.get("id")) for w in whole.iter("way")}
    nodes = {int(n.get("id")) for n in merged.iter("node")}
    assert all(int(nd.get("ref")) in nodes for nd in merged.iter("nd"))
    # the existing OSM reader takes it unchanged, with the fetched bbox as its bounds
    roads = read_osm_roads(out)
    assert roads.count > 50 and roads.bounds_source == "header"
    assert roads.bounds_lonlat == pytest.approx(BBOX, abs=1e-6)
    assert out.with_name(out.name + ".sha256").is_file()
    assert not out.with_name(out.stem + ".parts").exists()
    # rerun: nothing sent
    again = fetch_overpass(server.endpoint, BBOX, tmp_path, 0.01, **FAST)
    assert again == out and len(server.log) == 4
    # another bbox or endpoint is another cache entry
    assert overpass_osm_path(server.endpoint, (-80.0, 40.4, -79.9, 40.5), tmp_path, 0.01) != out
    assert overpass_osm_path("https://overpass.example/api/interpreter", BBOX, tmp_path, 0.01) != out


def test_429_retry_after_and_504_backoff(server, tmp_path):
    server.retry_after = "1"
    server.faults["*"] = ["429", "504", "truncate"]
    t0 = time.monotonic()
    out = fetch_overpass(server.endpoint, BBOX, tmp_path, 1.0, **FAST)
    assert len(server.log) == 4  # 429, 504, truncated, then the answer
    stamps = [t for _, _, t in server.log]
    assert stamps[1] - stamps[0] >= 0.95  # Retry-After honoured
    assert stamps[2] - stamps[1] < 0.5  # 504 without Retry-After: short backoff (tiny in tests)
    assert time.monotonic() - t0 < 5
    assert _way_ids(out)


def test_interrupted_fetch_resumes_without_refetching_finished_parts(server, tmp_path):
    parts = split_bbox(BBOX, 0.01)
    s, w, n, e = parts[2][1], parts[2][0], parts[2][3], parts[2][2]
    key = tuple(float(f"{v:.7f}") for v in (s, w, n, e))
    server.always[key] = "504"
    with pytest.raises(FetchError, match="2 attempts") as info:
        fetch_overpass(server.endpoint, BBOX, tmp_path, 0.01, **{**FAST, "max_retries": 1})
    assert "overpass" in str(info.value).lower() or "Overpass" in str(info.value)
    assert len(server.log) == 2 + 2  # parts 0, 1, then part 2 twice
    assert not overpass_osm_path(server.endpoint, BBOX, tmp_path, 0.01).exists()
    del server.always[key]
    before = len(server.log)
    out = fetch_overpass(server.endpoint, BBOX, tmp_path, 0.01, **FAST)
    assert len(server.log) - before == 2  # parts 2 and 3 only
    assert out.is_file()


def test_runtime_error_remark_is_not_retried(server, tmp_path):
    server.always["*"] = "remark"
    with pytest.raises(FetchError, match="overpass_tile_deg"):
        fetch_overpass(server.endpoint, BBOX, tmp_path, 1.0, **FAST)
    assert len(server.log) == 1


def test_bad_request_names_the_endpoint(tmp_path):
    with OverpassServer(PBF) as server:
        with pytest.raises(FetchError, match="HTTP 400"):
            fetch_overpass(server.base_url + "/wrong", BBOX, tmp_path, 1.0, **FAST)


def test_merge_deduplicates():
    a = b'<osm version="0.6"><node id="2" lat="1" lon="1"/><node id="1" lat="0" lon="0"/><way id="9"><nd ref="1"/><nd ref="2"/><tag k="highway" v="service"/></way></osm>'
    b = b'<osm version="0.6"><node id="2" lat="1" lon="1"/><node id="3" lat="2" lon="2"/><way id="9"><nd ref="1"/><nd ref="2"/><tag k="highway" v="service"/></way><way id="4"><nd ref="2"/><nd ref="3"/></way></osm>'
    root = ET.fromstring(merge_osm_xml([a, b], (0.0, 0.0, 2.0, 2.0)))
    assert [int(n.get("id")) for n in root.iter("node")] == [1, 2, 3]
    assert [int(w.get("id")) for w in root.iter("way")] == [4, 9]
    assert root.find("bounds").get("maxlat") == "2.0000000"
