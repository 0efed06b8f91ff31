"""The OSM source: real extracts in every format, way filtering, splitting, coverage, bad files."""

from __future__ import annotations

import bz2
from pathlib import Path

import numpy as np
import pytest

from priorkit.errors import OsmError, PriorkitError
from priorkit.geometry.projection import transverse_mercator_crs
from priorkit.schemas import SD_CLASS_NAMES
from priorkit.sources.osm import read_osm_roads, project_roads

ROOT = Path(__file__).parents[2]
PITTSBURGH = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"
OAKLAND = ROOT / "tests/data/west-oakland.osm.bz2"
KOUVOLA = ROOT / "tests/data/kouvola.osm.pbf"


def test_pittsburgh_extract_reads_every_road_way():
    roads = read_osm_roads(PITTSBURGH)
    # The data README: 29,834 highway ways. 27 are dropped as not roads on the ground (construction etc.).
    assert roads.count + roads.dropped + roads.skipped_short == 29834
    assert roads.dropped == 27
    counts = roads.class_counts()
    assert counts["residential"] > counts["service"] > counts["tertiary"] > counts["secondary"] > counts["primary"]
    assert counts["highway"] > 0 and sum(counts.values()) == roads.count
    # No header box in this file: the coverage is its nodes' bounding box (README: -80.106..-79.855, 40.355..40.507).
    assert roads.bounds_source == "nodes"
    min_lon, min_lat, max_lon, max_lat = roads.bounds_lonlat
    assert -80.106 < min_lon < -80.10 and -79.86 < max_lon < -79.855
    assert 40.353 < min_lat < 40.36 and 40.50 < max_lat < 40.509


def test_bz2_xml_and_header_bounds():
    roads = read_osm_roads(OAKLAND)
    assert roads.bounds_source == "header"
    assert roads.bounds_lonlat == pytest.approx((-122.30258, 37.80615, -122.29825, 37.80914))
    assert roads.count > 10
    assert all(np.diff(roads.offsets) >= 2)


def test_plain_osm_xml_reads_the_same_as_bz2(tmp_path):
    xml = tmp_path / "oakland.osm"
    xml.write_bytes(bz2.decompress(OAKLAND.read_bytes()))
    a, b = read_osm_roads(xml), read_osm_roads(OAKLAND)
    np.testing.assert_array_equal(a.lonlat, b.lonlat)
    np.testing.assert_array_equal(a.sd_class, b.sd_class)


def _write_osm(path: Path, nodes: dict[int, tuple[float, float]], ways: list[tuple[int, list[int], dict[str, str]]]) -> Path:
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="priorkit-tests">']
    lines.append('<bounds minlat="40.0" minlon="-80.0" maxlat="40.01" maxlon="-79.99"/>')
    for nid, (lon, lat) in nodes.items():
        lines.append(f'<node id="{nid}" version="1" lat="{lat}" lon="{lon}"/>')
    for wid, refs, tags in ways:
        lines.append(f'<way id="{wid}" version="1">')
        lines += [f'<nd ref="{r}"/>' for r in refs]
        lines += [f'<tag k="{k}" v="{v}"/>' for k, v in tags.items()]
        lines.append("</way>")
    lines.append("</osm>")
    path.write_text("\n".join(lines))
    return path


def test_ways_filtered_split_and_counted(tmp_path):
    nodes = {i: (-80.0 + i * 1e-4, 40.0 + i * 1e-4) for i in range(1, 12)}
    ways = [
        (1, [1, 2, 3], {"highway": "primary"}),
        (2, [1, 2, 99, 3, 4, 5], {"highway": "residential"}),  # node 99 has no location: split in two
        (3, [4, 98, 5], {"highway": "service"}),  # split into two one-point pieces: both skipped
        (4, [6, 7], {"highway": "proposed"}),  # not a road on the ground
        (5, [7, 8, 9, 7], {"highway": "pedestrian", "area": "yes"}),  # an area outline
        (6, [9, 10], {"highway": "track"}),  # unknown to the 7 named classes: other
        (7, [10, 11], {"building": "yes"}),  # not a highway
        (8, [11], {"highway": "footway"}),  # one node only
    ]
    crafted = _write_osm(tmp_path / "crafted.osm", nodes, ways)
    with pytest.raises(OsmError, match="looks broken: 2 of the 15 node references"):
        read_osm_roads(crafted)  # 2 holes in 15 road way-node references: refused by default
    roads = read_osm_roads(crafted, max_missing_node_fraction=0.2)  # accepted: split at the holes
    assert roads.way_id.tolist() == [1, 2, 2, 6]
    assert [SD_CLASS_NAMES[c] for c in roads.sd_class] == ["primary", "residential", "residential", "other"]
    assert np.diff(roads.offsets).tolist() == [3, 2, 3, 2]
    assert roads.dropped == 2
    assert roads.skipped_short == 3  # two one-point pieces of way 3, and way 8
    assert roads.split_missing == 2
    assert (roads.way_node_refs, roads.missing_node_refs, roads.missing_nodes, roads.hole_node_refs) == (15, 2, 2, 2)
    assert roads.bounds_source == "header"


def test_missing_empty_and_truncated_files_name_the_file(tmp_path):
    with pytest.raises(OsmError, match="does not exist"):
        read_osm_roads(tmp_path / "nope.osm.pbf")
    empty = tmp_path / "empty.osm.pbf"
    empty.write_bytes(b"")
    with pytest.raises(OsmError, match="empty"):
        read_osm_roads(empty)
    truncated = tmp_path / "truncated.osm.pbf"
    truncated.write_bytes(PITTSBURGH.read_bytes()[: 300_000])
    with pytest.raises(OsmError) as info:
        read_osm_roads(truncated)
    assert "truncated.osm.pbf" in str(info.value) and "re-download" in str(info.value)
    garbage = tmp_path / "garbage.osm"
    garbage.write_text("this is not xml")
    with pytest.raises(PriorkitError, match="garbage.osm"):
        read_osm_roads(garbage)
    wrong = tmp_path / "roads.txt"
    wrong.write_text("x")
    with pytest.raises(OsmError, match="must end in"):
        read_osm_roads(wrong)


def test_projection_once_and_index_returns_the_nearby_chunks():
    roads = read_osm_roads(KOUVOLA)
    crs = transverse_mercator_crs(60.53, 26.95)
    net = project_roads(roads, crs)
    box = np.array([[[-100.0, -100.0], [100.0, -100.0], [100.0, 100.0], [-100.0, 100.0]]])
    offsets, chunks = net.query_windows(box)
    segs = net.segments_of_chunks(chunks[offsets[0] : offsets[1]])
    # Independent: brute force over every segment's bounding box.
    p0 = net.coords[net.seg_start]
    p1 = net.coords[net.seg_start + 1]
    lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
    hits = np.flatnonzero((lo[:, 0] <= 100) & (hi[:, 0] >= -100) & (lo[:, 1] <= 100) & (hi[:, 1] >= -100))
    assert set(hits.tolist()) <= set(segs.tolist())
    assert len(segs) < len(net.seg_start) / 5  # the index does prune


def test_a_malformed_coordinate_is_an_osm_error(tmp_path):
    bad = tmp_path / "bad.osm"
    bad.write_text('<?xml version="1.0"?><osm version="0.6"><node id="1" version="1" lat="north" lon="1.0"/>'
                   '<way id="1" version="1"><nd ref="1"/><tag k="highway" v="primary"/></way></osm>')
    with pytest.raises(OsmError, match="bad.osm"):
        read_osm_roads(bad)
