"""Tile sources: HTTP, MBTiles and folder read the same tiles; spec parsing; the cache's entries."""

from __future__ import annotations

import pickle
import sqlite3
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.append(str(Path(__file__).resolve().parents[1]))  # tests/servers.py
from servers import TileServer, coord_tile_png  # noqa: E402

from priorkit.config import EgoWindow, SatelliteConfig  # noqa: E402
from priorkit.errors import AuthError, CacheError, ConfigError  # noqa: E402
from priorkit.fetch import fetch_tiles, plan_tiles  # noqa: E402
from priorkit.geometry.projection import transverse_mercator_crs  # noqa: E402
from priorkit.priors.base import Absent, Pose  # noqa: E402
from priorkit.priors.satellite import SatelliteRenderer  # noqa: E402
from priorkit.sources.tiles import (  # noqa: E402
    MISSING,
    NOT_FOUND,
    DirTileSource,
    HttpTileSource,
    MBTilesSource,
    TileCache,
    TileSource,
    decode_tile,
    open_tile_source,
    parse_tile_source,
    redact,
)

WINDOW = EgoWindow()
CRS = transverse_mercator_crs(60.17, 24.94)


def _write_mbtiles(path: Path, tiles: dict[tuple[int, int, int], bytes]) -> None:
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE metadata (name TEXT, value TEXT)")
    con.execute("CREATE TABLE tiles (zoom_level INTEGER, tile_column INTEGER, tile_row INTEGER, tile_data BLOB)")
    con.executemany("INSERT INTO metadata VALUES (?, ?)", [("name", "test"), ("format", "png"),
                                                          ("attribution", "© test imagery")])
    con.executemany(
        "INSERT INTO tiles VALUES (?, ?, ?, ?)",
        [(z, x, (1 << z) - 1 - y, sqlite3.Binary(data)) for (z, x, y), data in tiles.items()],
    )
    con.commit()
    con.close()


def _write_dir(root: Path, tiles: dict[tuple[int, int, int], bytes]) -> None:
    for (z, x, y), data in tiles.items():
        p = root / str(z) / str(x) / f"{y}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A fetched HTTP cache plus an MBTiles file and a folder holding the bytes the server served."""
    tmp = tmp_path_factory.mktemp("sources")
    with TileServer() as server:
        cfg = SatelliteConfig(tiles=server.template(), encoding="png", tile_size_px=256, requests_per_second=1000.0)
        x = np.array([10.0, 60.0, 110.0])
        y = np.array([-20.0, 5.0, 30.0])
        yaw = np.array([0.3, 1.7, -2.5])
        plan = plan_tiles(cfg, WINDOW, CRS, x, y, yaw, tmp / "cache")
        assert fetch_tiles(cfg, plan, tmp / "cache", None, backoff_base_s=0.01).ok
        http = HttpTileSource(parse_tile_source(cfg.tiles, 256))
        served = {t: http.read(*t) for t in plan.tiles}
        http.close()
    _write_mbtiles(tmp / "imagery.mbtiles", served)
    _write_dir(tmp / "tiles", served)
    poses = [Pose(i, i, float(x[i]), float(y[i]), float(yaw[i]), 0.0, 60.17) for i in range(3)]
    return tmp, cfg, plan, served, poses


def test_mbtiles_and_folder_read_the_same_tiles_as_http(setup):
    tmp, cfg, plan, served, _ = setup
    mb = open_tile_source(parse_tile_source(f"mbtiles:{tmp / 'imagery.mbtiles'}", 256))
    folder = open_tile_source(parse_tile_source(f"dir:{tmp / 'tiles'}", 256))
    assert isinstance(mb, MBTilesSource) and isinstance(folder, DirTileSource)
    assert isinstance(mb, TileSource) and isinstance(folder, TileSource)
    cache = TileCache(tmp / "cache", parse_tile_source(cfg.tiles, 256))
    for t, data in served.items():
        assert data == coord_tile_png(*t, 256)
        assert mb.read(*t) == data == folder.read(*t) == cache.lookup(*t)
    z, x, y = plan.tiles[0]
    assert mb.read(z, x + 1000, y) is None and folder.read(z, x + 1000, y) is None
    # the TMS flip is real: reading the XYZ row directly from the table finds nothing
    con = sqlite3.connect(tmp / "imagery.mbtiles")
    assert con.execute("SELECT COUNT(*) FROM tiles WHERE zoom_level=? AND tile_column=? AND tile_row=?",
                       (z, x, y)).fetchone()[0] == 0
    con.close()
    assert mb.metadata()["attribution"] == "© test imagery"
    assert pickle.loads(pickle.dumps(mb)).read(*plan.tiles[0]) == served[plan.tiles[0]]


def test_satellite_prior_is_identical_from_every_source(setup):
    tmp, cfg, _, _, poses = setup
    out = {}
    for name, tiles in [("http", cfg.tiles), ("mbtiles", f"mbtiles:{tmp / 'imagery.mbtiles'}"),
                        ("dir", f"dir:{tmp / 'tiles'}")]:
        c = SatelliteConfig(tiles=tiles, encoding="png", tile_size_px=256)
        prior = SatelliteRenderer(c, WINDOW, CRS, tmp / "cache", interpolation=cv2.INTER_NEAREST)
        out[name] = [prior.extract(p).data for p in poses]
    assert out["http"] == out["mbtiles"] == out["dir"]
    mb = SatelliteRenderer(SatelliteConfig(tiles=f"mbtiles:{tmp / 'imagery.mbtiles'}", tile_size_px=256),
                        WINDOW, CRS, tmp / "cache")
    assert mb.describe()["attribution"] == "© test imagery"
    # a local source that lacks the tile: no coverage
    far = Pose(9, 9, 5000.0, 5000.0, 0.0, 0.0, 60.2)
    assert mb.extract(far) == Absent("no imagery coverage")


def test_cache_statuses_and_integrity(tmp_path):
    spec = parse_tile_source("http://127.0.0.1:9/{z}/{x}/{y}{scale}.png", 512)
    cache = TileCache(tmp_path, spec)
    assert cache.lookup(3, 1, 2) == MISSING and cache.status(3, 1, 2) == "missing"
    data = coord_tile_png(3, 1, 2, 512)
    p = cache.put(3, 1, 2, data)
    assert p.name == "2@2x.png" and cache.status(3, 1, 2) == "cached" and cache.lookup(3, 1, 2) == data
    # an entry without its sha256 (crash between the two writes) is incomplete, not cached
    p.with_name(p.name + ".sha256").unlink()
    assert cache.status(3, 1, 2) == "missing"
    cache.put(3, 1, 2, data)
    p.write_bytes(b"x" + data[1:])
    with pytest.raises(CacheError, match="sha256"):
        cache.lookup(3, 1, 2)
    cache.put_not_found(4, 0, 0, "http://127.0.0.1:9/4/0/0.png")
    assert cache.lookup(4, 0, 0) == NOT_FOUND and cache.status(4, 0, 0) == "not_found"


def test_cache_key_is_request_identity_not_token(tmp_path):
    a = parse_tile_source("https://tiles.example.com/{z}/{x}/{y}{scale}.jpg?access_token={token}", 512)
    b = parse_tile_source("https://tiles.example.com/{z}/{x}/{y}{scale}.jpg?access_token={token}", 256)
    c = parse_tile_source("https://tiles.example.com/v2/{z}/{x}/{y}{scale}.jpg?access_token={token}", 512)
    pa, pb, pc = (TileCache(tmp_path, s).path(1, 2, 3) for s in (a, b, c))
    assert pa.name == "3@2x.jpg" and pb.name == "3.jpg" and pa != pb
    assert pa.parent != pc.parent  # another tileset, another folder
    mapbox = parse_tile_source("mapbox-satellite", 512)
    assert TileCache(tmp_path, mapbox).path(18, 5, 7) == tmp_path / "tiles/mapbox/mapbox.satellite/18/5/7@2x.jpg"
    assert mapbox.url(18, 5, 7, "tok") == "https://api.mapbox.com/v4/mapbox.satellite/18/5/7@2x.jpg?access_token=tok"
    assert mapbox.url(18, 5, 7, None).endswith("access_token=REDACTED")


def test_presets_and_errors(tmp_path):
    esri = parse_tile_source("esri-world-imagery", 256)
    assert esri.url(17, 3, 4, None).endswith("/tile/17/4/3") and not esri.needs_token
    with pytest.raises(ConfigError, match="tile_size_px = 256"):
        parse_tile_source("esri-world-imagery", 512)
    with pytest.raises(ConfigError, match="not a preset"):
        parse_tile_source("bing")
    with pytest.raises(ConfigError, match=r"\{y\}"):
        parse_tile_source("https://example.com/{z}/{x}.png")
    with pytest.raises(ConfigError, match="does not exist"):
        open_tile_source(parse_tile_source(f"mbtiles:{tmp_path / 'nope.mbtiles'}"))
    with pytest.raises(AuthError, match="MAPBOX_ACCESS_TOKEN"):
        HttpTileSource(parse_tile_source("mapbox-satellite"), token=None)
    assert "tok123" not in repr(HttpTileSource(parse_tile_source("mapbox-satellite"), token="tok123"))
    assert redact("GET /a.png?access_token=abc.def&x=1 then abc.def", "abc.def") == (
        "GET /a.png?access_token=REDACTED&x=1 then REDACTED"
    )


def test_decode_tile_rejects_non_images_and_wrong_sizes():
    arr = decode_tile(coord_tile_png(5, 1, 1, 256), 256)
    assert arr.shape == (256, 256, 3) and arr.dtype == np.uint8
    with pytest.raises(Exception, match="not an image"):
        decode_tile(b"<html>nope</html>", 256)
    with pytest.raises(Exception, match="tile_size_px"):
        decode_tile(coord_tile_png(5, 1, 1, 256), 512)
