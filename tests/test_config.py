"""Config: TOML loading, paths relative to the file, overrides of the window, clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from priorkit.config import EgoWindow, load_config
from priorkit.errors import ConfigError

ROOT = Path(__file__).parents[1]


def test_demo_config_loads_with_paths_relative_to_the_file():
    cfg = load_config(ROOT / "examples/pittsburgh/demo.toml")
    assert cfg.window == EgoWindow()
    assert cfg.frames.source == "av2" and cfg.frames.effective_rate_hz == 10.0
    assert cfg.frames.logs[0] == (ROOT / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76").resolve()
    assert cfg.sd.osm[0].exists() and cfg.hd is not None and cfg.hd.perturb is None and cfg.satellite is None
    assert cfg.output.frames_per_shard == 100


def test_config_hash_is_location_independent_and_content_sensitive(tmp_path):
    text = (ROOT / "examples/pittsburgh/demo.toml").read_text()
    a = tmp_path / "a" / "demo.toml"
    b = tmp_path / "b" / "demo.toml"
    for p in (a, b):
        p.parent.mkdir()
        p.write_text(text)
    assert load_config(a).config_hash() == load_config(b).config_hash()
    b.write_text(text.replace("line_width_m = 1.5", "line_width_m = 2.1"))
    assert load_config(a).config_hash() != load_config(b).config_hash()
    c = tmp_path / "a" / "cache.toml"
    c.write_text(text.replace('dir = ".priorkit-cache"', 'dir = "elsewhere"'))
    assert load_config(c).config_hash() == load_config(a).config_hash()  # the cache location is not content


def test_window_override_and_canvas():
    w = EgoWindow(length_m=102.4, width_m=51.2, resolution_m=0.4, points_per_polyline=20)
    assert (w.height_px, w.width_px) == (256, 128)
    with pytest.raises(ConfigError, match="whole number of pixels"):
        EgoWindow(length_m=60.0, width_m=30.0, resolution_m=0.7)
    with pytest.raises(ConfigError, match="points_per_polyline"):
        EgoWindow(points_per_polyline=1)


def _write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "run.toml"
    p.write_text(body)
    return p


@pytest.mark.parametrize(
    "body, message",
    [
        ('[frames]\nsource = "av2"\n[windw]\n', "unknown section"),
        ('[frames]\nsource = "av2"\nlog = ["x"]\n', "unknown key.*log"),
        ('[frames]\nsource = "carla"\n', "not one of"),
        ('[frames]\nsource = "av2"\nrate_hz = "fast"\n', "must be a number"),
        ('[frames]\nsource = "av2"\nlogs = ["nothing*here"]\n', "matches no file"),
        ('[frames]\nsource = "av2"\n[sd]\nline_width_m = 1.0\n', "exactly one of osm"),
        ('[frames]\nsource = "av2"\n[satellite]\naccess_token = "pk.abc"\n', "secret"),
        ('[frames]\nsource = "av2"\n[window]\nresolution_m = -1\n', "positive"),
        ('[frames]\nsource = "av2"\n[output]\nformat = ["csv"]\n', "format"),
        ("[sd]\nosm = 'x.osm.pbf'\n", r"\[frames\] section is required"),
        ('[frames]\nsource = "av2"\n[hd.perturb]\ndropout = 1.5\n', r"dropout must be within \[0, 1\]"),
        ('[frames]\nsource = "av2"\n[hd.perturb]\nsigma_x_m = -1.0\n', "sigma_x_m must be a number >= 0"),
        ('[frames]\nsource = "av2"\n[satellite]\nrequests_per_second = 0\n', "requests_per_second must be positive"),
        ('[frames]\nsource = "av2"\n[hd]\ncorrections = { boston = [0.0, 0.0, 0.0] }\n', "unknown nuScenes location"),
        ("not toml ===", "not valid TOML"),
    ],
)
def test_bad_configs_say_what_is_wrong(tmp_path, body, message):
    with pytest.raises(ConfigError, match=message) as info:
        load_config(_write(tmp_path, body))
    assert "pk.abc" not in str(info.value)


def test_fetch_only_settings_do_not_change_the_config_hash(tmp_path):
    base = '[frames]\nsource = "av2"\n[satellite]\ntiles = "dir:tiles"\n'
    a = load_config(_write(tmp_path, base))
    b = load_config(_write(tmp_path, base + "requests_per_second = 2.0\nmax_retries = 9\ntimeout_s = 3.0\n"))
    c = load_config(_write(tmp_path, base + 'encoding = "png"\n'))
    assert a.config_hash() == b.config_hash() != c.config_hash()
    assert a.satellite.tiles == "dir:" + str((tmp_path / "tiles").resolve())  # resolved next to the config
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    assert load_config(_write(moved, base)).config_hash() == a.config_hash()  # and hashed relative to it


def test_package_version_matches_its_metadata():
    from importlib.metadata import version

    import priorkit

    assert priorkit.__version__ == version("priorkit")
