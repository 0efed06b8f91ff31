"""The fetch stage against hostile and failing tile servers (issue 10, items 4, 5, 7 and the tile "Also"s).

Real HTTP through requests to the loopback fault server of ``tests/servers.py`` (127.0.0.1 only, bounded in
requests and lifetime); no mocks. Memory is measured on child processes (``os.wait4`` gives a child's own
peak RSS) run under an address-space limit, so a regression fails the test instead of the machine.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.append(str(Path(__file__).resolve().parent))  # tests/servers.py
from servers import TileServer, bomb_png, coord_tile_png  # noqa: E402

import priorkit.fetch as fetch_module  # noqa: E402
from priorkit.config import EgoWindow, SatelliteConfig  # noqa: E402
from priorkit.errors import AuthError  # noqa: E402
from priorkit.fetch import fetch_tiles, plan_tiles  # noqa: E402
from priorkit.geometry.projection import av2_city_crs  # noqa: E402
from priorkit.sources import tiles as tiles_module  # noqa: E402
from priorkit.sources.tiles import (  # noqa: E402
    HttpTileSource,
    NotAnImageError,
    TileCache,
    TileSizeError,
    check_tile_header,
    decode_tile,
    parse_tile_source,
    tile_image_size,
)

WINDOW = EgoWindow()
CRS = av2_city_crs("PIT")
FAST = dict(backoff_base_s=0.01, backoff_max_s=0.05)
GIB = 1 << 30
FAKE = "pk.eyFAKE-FAULT-TOKEN-51d0c2"


def _cfg(server: TileServer, with_token: bool = False, **kw) -> SatelliteConfig:
    base = dict(tiles=server.template(with_token), encoding="png", tile_size_px=256, requests_per_second=1000.0,
                max_concurrency=2, timeout_s=2.0, max_retries=2)
    base.update(kw)
    return SatelliteConfig(**base)


def _poses(n: int):
    x = -300.0 + 40.0 * np.arange(n, dtype=float)
    return x, np.full(n, 120.0), np.linspace(0.0, 2.0, n)


def _plan(cfg: SatelliteConfig, cache: Path, n: int = 2):
    return plan_tiles(cfg, WINDOW, CRS, *_poses(n), cache)


def _cache(cfg: SatelliteConfig, cache_dir: Path) -> TileCache:
    return TileCache(cache_dir, parse_tile_source(cfg.tiles, cfg.tile_size_px))


def _tile_files(root: Path) -> list[Path]:
    """Every file of the tile cache but its lock."""
    return sorted(p for p in root.rglob("*") if p.is_file() and p.name != ".fetch.lock")


def _path(t: tuple[int, int, int]) -> str:
    return f"/{t[0]}/{t[1]}/{t[2]}"


@pytest.fixture()
def server():
    with TileServer(max_requests=500, lifetime_s=120.0) as s:
        yield s


def _measured(args: list[str], cwd: Path, as_limit_bytes: int, timeout_s: float = 120.0) -> tuple[int, int, str, str]:
    """Run ``args`` under an address-space limit (``prlimit --as``): (exit code, the child's own peak RSS
    in bytes, stdout, stderr)."""
    out, err = cwd / "child.out", cwd / "child.err"

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (as_limit_bytes, as_limit_bytes))

    env = {k: v for k, v in os.environ.items() if k != "MAPBOX_ACCESS_TOKEN"}
    with open(out, "wb") as fo, open(err, "wb") as fe:
        p = subprocess.Popen(args, cwd=cwd, stdout=fo, stderr=fe, preexec_fn=limit, env=env)
        deadline = time.monotonic() + timeout_s
        while True:
            pid, status, usage = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                p.kill()
                pid, status, usage = os.wait4(p.pid, 0)
                break
            time.sleep(0.05)
        p.returncode = os.waitstatus_to_exitcode(status)
    return p.returncode, usage.ru_maxrss * 1024, out.read_text(), err.read_text()


# ------------------------------------------------------------------------------ the fault server


def test_fault_server_is_loopback_bounded_and_stops_by_itself():
    import requests

    with TileServer(max_requests=3, lifetime_s=1.0) as s:
        assert s.httpd.server_address[0] == "127.0.0.1"
        url = f"{s.base_url}/5/1/1.png"
        assert [requests.get(url, timeout=5).status_code for _ in range(4)] == [200, 200, 200, 503]
        time.sleep(1.5)  # its lifetime is over: it has shut itself down
        with pytest.raises(requests.ConnectionError):
            requests.get(url, timeout=2)


# ------------------------------------------------------------------- item 4: decompression bombs


def test_tile_image_size_reads_the_header_only():
    bgr = np.zeros((256, 256, 3), np.uint8)
    assert tile_image_size(cv2.imencode(".png", bgr)[1].tobytes()) == ("png", 256, 256)
    assert tile_image_size(cv2.imencode(".jpg", bgr)[1].tobytes()) == ("jpeg", 256, 256)
    prog = cv2.imencode(".jpg", np.zeros((512, 256, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert tile_image_size(prog) == ("jpeg", 256, 512)
    assert tile_image_size(cv2.imencode(".webp", bgr, [cv2.IMWRITE_WEBP_QUALITY, 80])[1].tobytes()) == ("webp", 256, 256)
    assert tile_image_size(cv2.imencode(".webp", bgr, [cv2.IMWRITE_WEBP_QUALITY, 101])[1].tobytes()) == ("webp", 256, 256)
    assert tile_image_size(bomb_png()) == ("png", 30_000, 30_000)
    assert tile_image_size(b"<html>busy</html>") is None and tile_image_size(b"\x89PNG\r\n\x1a\n") is None
    assert tile_image_size(b"\xff\xd8\xff\xe0\x00") is None  # a JPEG cut before its frame header


def test_decode_tile_rejects_a_bomb_from_its_header_before_decoding():
    bomb = bomb_png()
    assert 100_000 < len(bomb) < 120_000
    t0 = time.perf_counter()
    with pytest.raises(TileSizeError, match="30000x30000") as info:
        decode_tile(bomb, 256, "tile (1, 2, 3)")
    assert time.perf_counter() - t0 < 0.5  # decoding it would take seconds and 2.7 GB
    assert "tile (1, 2, 3)" in str(info.value) and info.value.reason == "tile is not the expected size"
    assert isinstance(info.value, NotAnImageError)  # callers catching NotAnImageError keep working
    with pytest.raises(TileSizeError):
        check_tile_header(coord_tile_png(5, 1, 1, 512), 256)


def test_fetch_against_a_bomb_server_stays_small_caches_nothing_and_exits_1(tmp_path):
    """The issue's acceptance: every tile a 30,000 x 30,000 px PNG; ``priorkit fetch`` under a 4 GiB
    address-space limit peaks under 1 GiB RSS, caches nothing bad and exits 1 (round 1: 5.3 GB peak, and
    under a 3 GiB limit the whole fetch died with "Insufficient memory", 0 tiles cached)."""
    with TileServer(max_requests=200, lifetime_s=120.0) as server:
        server.always["*"] = "bomb"
        (tmp_path / "drive.csv").write_text(
            "timestamp_s,lat,lon,heading_deg\n0.0,40.44353510,-79.99559790,71.47\n0.1,40.44354,-79.99555,71.47\n"
        )
        (tmp_path / "run.toml").write_text(textwrap.dedent(f"""
            [frames]
            source = "gps"
            logs = ["drive.csv"]
            [satellite]
            tiles = "{server.template()}"
            tile_size_px = 256
            encoding = "png"
            requests_per_second = 1000.0
            max_concurrency = 4
            timeout_s = 10.0
            [cache]
            dir = "cache"
            """))
        code = "import sys; from priorkit.cli import main; sys.argv[0] = 'priorkit'; main()"
        rc, rss, out, err = _measured([sys.executable, "-c", code, "fetch", "run.toml"], tmp_path, 4 * GIB)
        paths = [p for p, _, _ in server.log]
    assert rc == 1, (out, err)
    assert rss < GIB, f"peak RSS {rss / 2**20:.0f} MiB"
    assert paths and len(paths) == len(set(paths))  # every tile asked for once: a bad body is never retried
    assert "rejected" in out + err and "30000x30000" in out + err
    assert "internal error" not in err and "Insufficient memory" not in err
    assert _tile_files(tmp_path / "cache") == []  # nothing bad cached, no .part left


def test_bomb_tiles_are_rejected_and_the_rest_cached(server, tmp_path):
    cfg = _cfg(server)
    plan = _plan(cfg, tmp_path, n=3)
    bombs = set(plan.tiles[::3])
    for t in bombs:
        server.always[t] = "bomb"
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert not report.ok and report.rejected == len(bombs)
    assert {t for t, _ in report.failed} == bombs
    assert all(r.startswith("rejected:") and "30000x30000" in r for _, r in report.failed)
    assert report.done == len(plan.tiles) - len(bombs) and report.retries == 0
    assert sum(server.requests_for(_path(t)) for t in bombs) == len(bombs)  # never retried
    cache = _cache(cfg, tmp_path)
    assert [cache.status(*t) for t in sorted(bombs)] == ["missing"] * len(bombs)
    assert report.to_json()["rejected"] == len(bombs)


_EXTRACT_SIDE = """
import json, sys
from pathlib import Path
from priorkit.config import EgoWindow, SatelliteConfig
from priorkit.geometry.projection import av2_city_crs
from priorkit.priors import satellite as sat
from priorkit.priors.base import Absent, Pose

window, crs = EgoWindow(), av2_city_crs("PIT")
cfg = SatelliteConfig(tiles=sys.argv[1], encoding="png", tile_size_px=256)
if hasattr(sat, "SatelliteRenderer"):
    prior = sat.SatelliteRenderer.from_config(cfg, window, crs, Path(sys.argv[2]))
else:
    prior = sat.SatellitePrior(cfg, window, crs, Path(sys.argv[2]))
out = prior.extract(Pose(0, 0, -300.0, 120.0, 0.0, 0.0, 40.44))
print(json.dumps({"absent": isinstance(out, Absent), "reason": getattr(out, "reason", None)}))
"""


@pytest.mark.parametrize("where", ["dir", "cache"])
def test_a_bomb_tile_makes_extract_absent_with_a_reason_in_bounded_memory(tmp_path, where):
    """Round 1: the same bomb from a ``dir:`` source took extract to 5,377 MiB."""
    cfg = SatelliteConfig(tiles="http://127.0.0.1:9/{z}/{x}/{y}.png", encoding="png", tile_size_px=256)
    tiles = _plan(cfg, tmp_path / "cache", n=1).tiles
    if where == "dir":
        source = f"dir:{tmp_path / 'tiles'}"
        for i, (z, x, y) in enumerate(tiles):
            p = tmp_path / "tiles" / str(z) / str(x) / f"{y}.png"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(bomb_png() if i == 0 else coord_tile_png(z, x, y, 256))
    else:  # a bomb cached (with a valid sha256) by a fetch that did not check it
        source = cfg.tiles
        cache = _cache(cfg, tmp_path / "cache")
        for i, t in enumerate(tiles):
            cache.put(*t, bomb_png() if i == 0 else coord_tile_png(*t, 256))
    script = tmp_path / "extract_one.py"
    script.write_text(_EXTRACT_SIDE)
    rc, rss, out, err = _measured([sys.executable, str(script), source, str(tmp_path / "cache")], tmp_path, 4 * GIB)
    assert rc == 0, err
    assert json.loads(out) == {"absent": True, "reason": "tile is not the expected size"}
    assert rss < GIB, f"peak RSS {rss / 2**20:.0f} MiB"


# ---------------------------------------------------------- item 5: size cap and total deadline


@pytest.mark.parametrize("fault", ["oversize", "oversize_nolength"])
def test_an_oversized_body_is_cut_at_max_tile_bytes(server, tmp_path, fault):
    """Round 1 read any body whole (a 400 MB one took 985 MiB)."""
    server.oversize_bytes = 64 * 2**20
    cfg = _cfg(server, max_tile_bytes=2**20, max_concurrency=1)
    plan = _plan(cfg, tmp_path, n=1)
    t = plan.tiles[0]
    server.always[t] = fault
    t0 = time.monotonic()
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert time.monotonic() - t0 < 5
    assert [x for x, _ in report.failed] == [t] and report.rejected == 1
    assert "max_tile_bytes" in report.failed[0][1]
    assert server.requests_for(_path(t)) == 1  # rejected, not retried
    time.sleep(0.3)
    assert server.bytes_sent < 16 * 2**20  # the stream was abandoned near the cap, not read to its end
    assert _cache(cfg, tmp_path).status(*t) == "missing"


@pytest.mark.parametrize("fault", ["drip", "drip_head"])
def test_a_dripping_server_is_cut_at_the_total_deadline(server, tmp_path, fault):
    """One byte every 1.5 s against a 2 s timeout held a request 36 s in round 1 (a per-read timeout)."""
    server.drip_s = 1.5
    server.slow_max_s = 8.0  # bounds round 1's wait too
    cfg = _cfg(server, timeout_s=2.0, max_retries=0, max_concurrency=1)
    plan = _plan(cfg, tmp_path, n=1)
    t = plan.tiles[0]
    server.always[t] = fault
    t0 = time.monotonic()
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    elapsed = time.monotonic() - t0
    assert elapsed < 3.5, f"held {elapsed:.1f} s"
    assert [x for x, _ in report.failed] == [t] and "timeout" in report.failed[0][1]
    assert report.done == len(plan.tiles) - 1


def test_the_deadline_does_not_cut_a_normal_request(server, tmp_path):
    server.delay_s = 0.3
    cfg = _cfg(server, timeout_s=1.0)
    report = fetch_tiles(cfg, _plan(cfg, tmp_path), tmp_path, None, **FAST)
    assert report.ok and report.retries == 0


# --------------------------------------------------------------------------- item 7: visible waits


def test_a_retry_after_beyond_max_wait_s_stops_the_fetch_at_once(server, tmp_path, caplog):
    """Round 1 paused every worker for a 600 s Retry-After, shown only at -v."""
    caplog.set_level(logging.WARNING)
    server.retry_after = "600"
    cfg = _cfg(server, with_token=False, max_wait_s=30.0, max_concurrency=1)
    plan = _plan(cfg, tmp_path, n=3)
    first = plan.tiles[0]
    server.faults[first] = ["429"]
    t0 = time.monotonic()
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert time.monotonic() - t0 < 2
    assert not report.ok and report.cancelled == len(plan.tiles) - 1
    assert [t for t, _ in report.failed] == [first]
    reason = report.failed[0][1]
    assert "600 s" in reason and "Retry-After" in reason and "max_wait_s = 30" in reason
    assert len(server.log) == 1  # it did not ask again early
    host = f"127.0.0.1:{server.port}"
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(host in w and "600 s" in w for w in warnings)
    assert not any("?" in w or "/19/" in w for w in warnings if "Retry-After" in w)  # host, not the request


def test_long_waits_are_shown_at_warning_with_the_host_only(tmp_path, caplog, monkeypatch):
    caplog.set_level(logging.WARNING)
    monkeypatch.setattr(fetch_module, "WAIT_NOTICE_S", 0.3)  # the real threshold is 5 s
    with TileServer(token=FAKE, max_requests=100, lifetime_s=60.0) as server:
        server.retry_after = "1"
        cfg = _cfg(server, with_token=True, max_concurrency=2, max_retries=2)
        plan = _plan(cfg, tmp_path, n=2)
        server.faults[plan.tiles[0]] = ["429"]
        server.faults[plan.tiles[1]] = ["429"]
        server.faults[plan.tiles[2]] = ["503"]
        waits: list[tuple[str, float]] = []
        report = fetch_tiles(cfg, plan, tmp_path, FAKE, backoff_base_s=0.8, backoff_max_s=1.0,
                             on_wait=lambda host, s: waits.append((host, s)))
    assert report.ok
    host = f"127.0.0.1:{server.port}"
    shown = [r for r in caplog.records if r.levelno == logging.WARNING and r.getMessage().startswith("waiting")]
    pauses = [r.getMessage() for r in shown if "Retry-After" in r.getMessage()]
    # One notice per pause, not per worker waiting in it: both 429s land in one pause when they arrive
    # together, in two when a busy machine sends the second request after the first pause ended.
    assert 1 <= len(pauses) <= 2 and all(p.startswith(f"waiting 1 s for {host}: HTTP 429") for p in pauses)
    backoffs = [r.getMessage() for r in shown if "retry 1 of 2" in r.getMessage()]
    assert len(backoffs) == 1 and "HTTP 503" in backoffs[0]
    assert all(r.priorkit_wait["host"] == host for r in shown)
    assert waits and all(h == host for h, _ in waits)
    text = " ".join(r.getMessage() for r in caplog.records)
    assert FAKE not in text and "access_token" not in " ".join(r.getMessage() for r in shown)


# ------------------------------------------------------------------------------------ the "Also"s


def test_part_files_of_a_killed_fetch_are_removed_by_the_next_fetch(server, tmp_path):
    cfg = _cfg(server)
    plan = _plan(cfg, tmp_path)
    cache = _cache(cfg, tmp_path)
    z, x, y = plan.tiles[0]
    folder = cache.path(z, x, y).parent
    folder.mkdir(parents=True)
    left = [folder / f".{y}.png.k1ll3d.part", folder / f".{y}.png.sha256.x9q2.part"]
    for p in left:
        p.write_bytes(b"half a tile")
    # while another fetch of this source runs (it holds the lock), nothing is removed
    with cache.fetch_lock([]):
        report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert report.ok and report.partial_removed == 0 and all(p.exists() for p in left)
    for t in plan.tiles[:2]:  # make the next fetch have something to do
        for suffix in ("", ".sha256"):
            Path(str(cache.path(*t)) + suffix).unlink()
    report = fetch_tiles(cfg, _plan(cfg, tmp_path), tmp_path, None, **FAST)
    assert report.ok and report.partial_removed == 2
    assert not list(tmp_path.rglob("*.part"))


def test_404_markers_carry_their_date_and_refresh_missing_asks_again(server, tmp_path):
    cfg = _cfg(server)
    plan = _plan(cfg, tmp_path)
    t = plan.tiles[0]
    server.no_coverage.add(t)
    before = time.time()
    assert fetch_tiles(cfg, plan, tmp_path, None, **FAST).not_found == 1
    cache = _cache(cfg, tmp_path)
    marker = json.loads(Path(str(cache.path(*t)) + ".404").read_text())
    assert marker["status"] == 404 and marker["date"].endswith("Z") and "REDACTED" not in marker["url"]
    assert before - 1 <= cache.not_found_since(*t) <= time.time() + 1
    server.no_coverage.clear()  # the provider now has imagery there
    n = len(server.log)
    fetch_tiles(cfg, _plan(cfg, tmp_path), tmp_path, None, **FAST)
    assert len(server.log) == n  # a recorded 404 is not asked again by default...
    month = _cfg(server, refresh_not_found_after_days=30.0)
    fetch_tiles(month, _plan(month, tmp_path), tmp_path, None, **FAST)
    assert len(server.log) == n  # ...nor when younger than the configured age...
    now = _cfg(server, refresh_not_found_after_days=0.0)  # what `fetch --refresh-missing` sets
    report = fetch_tiles(now, _plan(now, tmp_path), tmp_path, None, **FAST)
    assert report.ok and report.done == 1 and report.not_found_retried == 1
    assert cache.status(*t) == "cached" and not Path(str(cache.path(*t)) + ".404").exists()
    # a marker of round 1 (no date) counts as old
    t2 = plan.tiles[1]
    for suffix in ("", ".sha256"):
        Path(str(cache.path(*t2)) + suffix).unlink()
    Path(str(cache.path(*t2)) + ".404").write_text('{"status": 404, "url": "x"}\n')
    assert cache.not_found_since(*t2) is None
    assert fetch_tiles(month, _plan(month, tmp_path), tmp_path, None, **FAST).done == 1


def test_cli_refresh_missing_and_exit_1_on_a_rejected_tile(server, tmp_path):
    from typer.testing import CliRunner

    from priorkit.cli import app

    (tmp_path / "drive.csv").write_text("timestamp_s,lat,lon,heading_deg\n0.0,40.44353510,-79.99559790,71.47\n")
    (tmp_path / "run.toml").write_text(textwrap.dedent(f"""
        [frames]
        source = "gps"
        logs = ["drive.csv"]
        [satellite]
        tiles = "{server.template()}"
        tile_size_px = 256
        encoding = "png"
        requests_per_second = 1000.0
        [cache]
        dir = "cache"
        """))
    runner = CliRunner()
    handlers, level = logging.root.handlers[:], logging.root.level
    try:
        _cli_refresh_missing(runner, app, server, tmp_path)
    finally:  # the CLI configures the root logger on CliRunner's streams: put it back
        logging.root.handlers[:] = handlers
        logging.root.setLevel(level)


def _cli_refresh_missing(runner, app, server: TileServer, tmp_path: Path) -> None:
    first = runner.invoke(app, ["fetch", str(tmp_path / "run.toml"), "--json"])
    assert first.exit_code == 0, first.output
    (entry,) = [json.loads(line) for line in first.stdout.splitlines() if line.startswith("{")]
    n_tiles = entry["tiles"]["done"]
    assert n_tiles >= 1 and entry["tiles"]["rejected"] == 0
    # say the server had answered 404 for every tile in 2020, and has imagery now
    cached = list((tmp_path / "cache").rglob("*.png"))
    assert len(cached) == n_tiles
    for p in cached:
        p.unlink()
        Path(str(p) + ".sha256").unlink()
        Path(str(p) + ".404").write_text('{"status": 404, "url": "x", "date": "2020-01-01T00:00:00Z"}\n')
    n = len(server.log)
    plain = runner.invoke(app, ["fetch", str(tmp_path / "run.toml")])
    assert plain.exit_code == 0 and len(server.log) == n  # recorded 404s are not asked again by default
    z, x, y = (int(v) for v in server.log[0][0].strip("/").split(".")[0].split("/"))
    server.always[(z, x, y)] = "bomb"  # and one tile is now a decompression bomb
    again = runner.invoke(app, ["fetch", str(tmp_path / "run.toml"), "--refresh-missing"])
    assert again.exit_code == 1, again.output
    assert "(1 rejected)" in again.stdout and "30000x30000" in again.output, again.output
    assert len(server.log) == n + n_tiles  # every marker asked again, once
    assert len(list((tmp_path / "cache").rglob("*.png"))) == n_tiles - 1  # the rest is cached


def test_a_403_stops_at_once_and_the_message_counts_what_was_sent(server, tmp_path):
    cfg = _cfg(server, max_concurrency=1)
    plan = _plan(cfg, tmp_path, n=3)
    for t in plan.tiles[2:]:
        server.always[t] = "403"
    with pytest.raises(AuthError) as info:
        fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    rep, msg = info.value.report, str(info.value)
    assert "HTTP 403" in msg and len(server.log) == 3 == rep.requests_sent
    assert rep.done == 2 and rep.refused == 1 and rep.cancelled == len(plan.tiles) - 3
    assert f"after 3 request(s), 1 of them refused: 2 tile(s) fetched" in msg
    assert f"{len(plan.tiles) - 3} not fetched" in msg


def _png_with_bad_iccp() -> bytes:
    png = coord_tile_png(5, 1, 1, 256)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    # libpng: "iCCP: too short" / "known incorrect sRGB profile"-style warnings on stderr
    return png[:33] + chunk(b"iCCP", b"ICC Profile\x00\x00" + zlib.compress(b"\x00" * 200)) + png[33:]


def test_libpng_warnings_do_not_reach_the_terminal(capfd):
    capfd.readouterr()
    arr = decode_tile(_png_with_bad_iccp(), 256)
    out, err = capfd.readouterr()
    assert "libpng" not in err and err == "" and out == ""
    assert np.array_equal(arr, decode_tile(coord_tile_png(5, 1, 1, 256), 256))  # same pixels


def test_a_token_to_a_plain_http_host_is_warned_once_without_the_token(server, caplog):
    caplog.set_level(logging.WARNING)
    tiles_module._PLAIN_HTTP_WARNED.clear()
    spec = parse_tile_source(server.template(with_token=True), 256)
    HttpTileSource(spec, token=FAKE).close()
    HttpTileSource(spec, token=FAKE).close()
    plain = [r.getMessage() for r in caplog.records if "plain http://" in r.getMessage()]
    assert len(plain) == 1 and f"127.0.0.1:{server.port}" in plain[0] and FAKE not in plain[0]
    https = parse_tile_source("https://tiles.example/{z}/{x}/{y}.png?access_token={token}", 256)
    HttpTileSource(https, token=FAKE).close()  # nothing sent here: it only builds the source
    assert len([r for r in caplog.records if "plain http://" in r.getMessage()]) == 1


@pytest.mark.slow  # about 4 s: one fetch through every fault (each is also tested alone above)
def test_every_fault_at_once_ends_in_a_bounded_time_with_only_good_tiles_cached(tmp_path):
    """One fetch through 429 / 5xx / stall / drip / truncation / oversize / bomb / non-image / 404."""
    with TileServer(max_requests=300, lifetime_s=60.0) as server:
        server.stall_s, server.drip_s, server.slow_max_s, server.retry_after = 3.0, 0.6, 6.0, "1"
        server.oversize_bytes = 32 * 2**20
        cfg = _cfg(server, timeout_s=1.0, max_retries=2, max_concurrency=4, max_tile_bytes=2**20)
        plan = _plan(cfg, tmp_path, n=10)
        faults = ["429", "500", "502", "503", "504", "stall", "truncate", "drip", "oversize", "bomb", "notimage", "404"]
        assert len(plan.tiles) >= len(faults) + 1
        transient = {"429", "500", "502", "503", "504", "stall", "truncate"}
        for t, fault in zip(plan.tiles, faults):
            if fault in transient:
                server.faults[t] = [fault]  # once, then the good answer
            else:
                server.always[t] = fault
        t0 = time.monotonic()
        report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
        elapsed = time.monotonic() - t0
    assert elapsed < 10
    by_fault = dict(zip(faults, plan.tiles))
    failed = dict(report.failed)
    assert set(failed) == {by_fault[f] for f in ("drip", "oversize", "bomb", "notimage")}
    # each transient fault costs one retry; the drip (a timeout every time) is retried until given up
    assert report.rejected == 3 and report.not_found == 1 and report.retries == len(transient) + cfg.max_retries
    assert "timeout" in failed[by_fault["drip"]] and "max_tile_bytes" in failed[by_fault["oversize"]]
    cache = _cache(cfg, tmp_path)
    for t in plan.tiles:
        st = cache.status(*t)
        if t in failed:
            assert st == "missing"
        elif t == by_fault["404"]:
            assert st == "not_found"
        else:
            assert st == "cached" and cache.lookup(*t) == coord_tile_png(*t, 256)
    assert not list(tmp_path.rglob("*.part"))


def test_the_new_fetch_settings_are_fetch_only(tmp_path):
    from priorkit.config import load_config
    from priorkit.errors import ConfigError

    base = '[frames]\nsource = "av2"\n[satellite]\ntiles = "dir:tiles"\n'
    (tmp_path / "a.toml").write_text(base)
    (tmp_path / "b.toml").write_text(base + "max_tile_bytes = 65536\nmax_wait_s = 5.0\nrefresh_not_found_after_days = 7\n")
    a, b = load_config(tmp_path / "a.toml"), load_config(tmp_path / "b.toml")
    assert a.config_hash() == b.config_hash()
    assert (b.satellite.max_tile_bytes, b.satellite.max_wait_s, b.satellite.refresh_not_found_after_days) == (65536, 5.0, 7.0)
    assert a.satellite.max_tile_bytes == 4 * 2**20 and a.satellite.refresh_not_found_after_days is None
    for bad, message in (("max_tile_bytes = 10", "max_tile_bytes"), ("max_wait_s = -1", "max_wait_s"),
                         ("refresh_not_found_after_days = -2", "refresh_not_found_after_days")):
        (tmp_path / "c.toml").write_text(base + bad + "\n")
        with pytest.raises(ConfigError, match=message):
            load_config(tmp_path / "c.toml")


def test_https_requests_get_the_deadline_watchdog_too():
    """The loopback server speaks plain HTTP; this checks, without a request, that an https:// source's
    connections are the tracked ones the deadline watchdog can shut down."""
    src = HttpTileSource(parse_tile_source("https://tiles.example/{z}/{x}/{y}.png", 256), timeout_s=3.0)
    try:
        session = src._session()
        pools = session.get_adapter("https://tiles.example/").poolmanager.pool_classes_by_scheme
        assert pools["https"].ConnectionCls is tiles_module._TrackedHTTPSConnection
        assert pools["http"].ConnectionCls is tiles_module._TrackedHTTPConnection
    finally:
        src.close()
