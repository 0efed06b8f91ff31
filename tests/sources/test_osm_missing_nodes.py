"""Roads are not lost without a word: OSM extracts whose ways name nodes the file lacks (issue 10, item 8).

The broken files are real extracts with a fifth of their nodes removed (``tests/data/bad_inputs.py``); the
cut extract is ``tests/data/kouvola.osm.pbf`` as shipped (cut without complete ways).
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from pathlib import Path

import pytest

import priorkit
from priorkit.config import DEFAULT_MAX_MISSING_NODE_FRACTION, SdConfig, load_config
from priorkit.errors import ConfigError, OsmError
from priorkit.sources.osm import read_osm_roads

ROOT = Path(__file__).parents[2]
sys.path.insert(0, str(ROOT / "tests" / "data"))
import bad_inputs as bad  # noqa: E402

KOUVOLA = ROOT / "tests/data/kouvola.osm.pbf"


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def test_complete_extracts_read_quietly_with_zero_counts(caplog):
    caplog.set_level(logging.WARNING)
    for path, refs in ((bad.PITTSBURGH_OSM, 108_866), (bad.OAKLAND_OSM, 256)):
        d = read_osm_roads(path).describe()
        assert (d["way_node_refs"], d["missing_node_refs"], d["missing_nodes"], d["hole_node_refs"]) == (refs, 0, 0, 0)
        assert d["ways_missing_nodes"] == 0
    assert _warnings(caplog) == []


def test_cut_extract_warns_with_the_counts_but_reads(caplog):
    caplog.set_level(logging.WARNING)
    from priorkit.sources import osm

    osm._read_cached.cache_clear()  # the warning is given once per parse
    roads = read_osm_roads(KOUVOLA)
    assert (roads.way_node_refs, roads.missing_node_refs, roads.missing_nodes, roads.hole_node_refs) == (2452, 446, 434, 0)
    assert roads.describe()["ways_missing_nodes"] == roads.split_missing == 54
    (warning,) = [w for w in _warnings(caplog) if "kouvola.osm.pbf" in w]
    assert "54 of 342 road ways reference 434 node(s) the file does not hold" in warning
    assert "446 of 2452 node references, 18.19%: 446 at a way's end, 0 holes" in warning
    assert "looks cut without complete ways (osmium extract --strategy complete_ways)" in warning


def test_a_fifth_of_the_nodes_removed_is_refused(tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    broken = bad.write_osm_without_nodes(bad.OAKLAND_OSM, tmp_path / "west-oakland-holes.osm")
    with pytest.raises(OsmError) as exc:
        read_osm_roads(broken)
    msg = str(exc.value)
    assert str(broken) in msg and "looks broken: 37 of the 256 node references of its road ways (14.5%) are holes" in msg
    assert "above [sd] max_missing_node_fraction = 0.01" in msg
    assert "osmium extract --strategy complete_ways" in msg and "osmconvert --complete-ways" in msg
    assert any("west-oakland-holes.osm: 20 of 31 road ways" in w for w in _warnings(caplog))
    # Accepted with a looser threshold; the threshold is checked on every call although the parse is cached.
    roads = read_osm_roads(broken, max_missing_node_fraction=0.2)
    assert (roads.missing_node_refs, roads.hole_node_refs, roads.split_missing) == (48, 37, 20)
    with pytest.raises(OsmError, match="looks broken"):
        read_osm_roads(broken)


def test_threshold_setting():
    assert SdConfig(osm=Path("x.osm.pbf")).max_missing_node_fraction == DEFAULT_MAX_MISSING_NODE_FRACTION == 0.01
    with pytest.raises(ConfigError, match=r"max_missing_node_fraction must be within \[0, 1\]"):
        SdConfig(osm=Path("x.osm.pbf"), max_missing_node_fraction=1.5)
    # It decides whether a run starts, not what the shards hold: not part of the config hash.
    config = load_config(ROOT / "examples/pittsburgh/demo.toml")
    looser = config.replace(sd=dataclasses.replace(config.sd, max_missing_node_fraction=0.5))
    assert looser.config_hash() == config.config_hash()


def _demo_config_with(tmp_path: Path, osm: Path, max_fraction: float | None = None) -> Path:
    text = (ROOT / "examples/pittsburgh/demo.toml").read_text()
    text = text.replace('"data/', f'"{ROOT / "examples/pittsburgh/data"}/')
    setting = "" if max_fraction is None else f"\nmax_missing_node_fraction = {max_fraction}"
    text = text.replace(f'osm = "{ROOT / "examples/pittsburgh/data"}/pittsburgh.osm.pbf"', f'osm = "{osm}"{setting}')
    cfg = tmp_path / "demo-holes.toml"
    cfg.write_text(text)
    return cfg


def test_extract_and_plan_refuse_a_broken_extract(tmp_path):
    broken = bad.write_osm_without_nodes(bad.PITTSBURGH_OSM, tmp_path / "pittsburgh-holes.osm.pbf")
    config = load_config(_demo_config_with(tmp_path, broken))
    assert config.sd.osm == (broken,)
    with pytest.raises(OsmError, match=r"pittsburgh-holes.osm.pbf looks broken: 10,433 of the 108,866"):
        priorkit.extract(config, tmp_path / "out")
    assert not any((tmp_path / "out").glob("*.parquet"))
    (entry,) = priorkit.plan(config)
    assert "pittsburgh-holes.osm.pbf looks broken" in entry["error"]


def test_plan_and_extract_follow_the_configured_threshold(tmp_path):
    # Looser than the default: plan reads the extract with 9.6 % holes.
    broken = bad.write_osm_without_nodes(bad.PITTSBURGH_OSM, tmp_path / "pittsburgh-holes.osm.pbf")
    (entry,) = priorkit.plan(load_config(_demo_config_with(tmp_path, broken, max_fraction=0.2)))
    assert "error" not in entry and entry["sd"]["osm"] == "pittsburgh-holes.osm.pbf"
    # Stricter than the default: 1 % of the nodes removed (0.4 % holes) passes 0.01 but not 0.001.
    damaged = bad.write_osm_without_nodes(bad.PITTSBURGH_OSM, tmp_path / "pittsburgh-1pc.osm.pbf", fraction=0.01)
    assert 0.001 < read_osm_roads(damaged).hole_fraction < 0.01
    config = load_config(_demo_config_with(tmp_path, damaged, max_fraction=0.001))
    (entry,) = priorkit.plan(config)
    assert "max_missing_node_fraction = 0.001" in entry["error"]
    # extract reads the run's extract once, up front, with the configured threshold: no shard is written.
    with pytest.raises(OsmError, match="pittsburgh-1pc.osm.pbf looks broken"):
        priorkit.extract(config, tmp_path / "out")
    assert not list((tmp_path / "out").glob("*.parquet"))
