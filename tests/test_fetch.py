"""The fetch stage against a loopback tile server: planning, caching, retries, faults, secrets.

Real HTTP through requests to 127.0.0.1; every wait is bounded by tiny timeouts/backoffs.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.append(str(Path(__file__).resolve().parent))  # tests/servers.py
from servers import TileServer, coord_tile_png  # noqa: E402

from priorkit.config import EgoWindow, SatelliteConfig  # noqa: E402
from priorkit.errors import AuthError, ConfigError  # noqa: E402
from priorkit.fetch import FetchReport, TilePlan, fetch_tiles, plan_tiles  # noqa: E402
from priorkit.geometry.projection import av2_city_crs  # noqa: E402
from priorkit.priors.satellite import SatelliteRenderer  # noqa: E402
from priorkit.priors.base import Absent, EncodedImage, Pose  # noqa: E402
from priorkit.sources.tiles import TileCache, parse_tile_source  # noqa: E402

WINDOW = EgoWindow()
CRS = av2_city_crs("PIT")
FAST = dict(backoff_base_s=0.01, backoff_max_s=0.05)


def _cfg(server: TileServer, with_token: bool = False, **kw) -> SatelliteConfig:
    base = dict(tiles=server.template(with_token), encoding="png", tile_size_px=256, requests_per_second=1000.0,
                max_concurrency=2, timeout_s=2.0, max_retries=3)
    base.update(kw)
    return SatelliteConfig(**base)


def _poses(n: int, spacing_m: float = 40.0):
    x = -300.0 + spacing_m * np.arange(n, dtype=float)
    y = np.full(n, 120.0)
    yaw = np.linspace(0.0, 2.0, n)
    return x, y, yaw


def _plan(cfg, cache, n=4) -> TilePlan:
    return plan_tiles(cfg, WINDOW, CRS, *_poses(n), cache)




def _tile_cache(cfg, cache_dir) -> TileCache:
    return TileCache(cache_dir, parse_tile_source(cfg.tiles, cfg.tile_size_px))


@pytest.fixture()
def server():
    with TileServer() as s:
        yield s


# --------------------------------------------------------------------------------------------- plan


def test_plan_lists_tiles_counts_and_redacted_requests(server, tmp_path):
    cfg = _cfg(server, with_token=True)
    plan = _plan(cfg, tmp_path, n=6)
    assert plan.frames == 6 and plan.zooms == (19,)
    assert list(plan.tiles) == sorted(set(plan.tiles))
    assert plan.cached == 0 and plan.missing == len(plan.tiles) == len(plan.requests)
    assert all("access_token=REDACTED" in u for u in plan.requests)
    per_frame = [set(plan.tiles_for_frame(f)) for f in range(6)]
    assert set().union(*per_frame) == set(plan.tiles)
    assert all(1 <= len(t) <= 9 for t in per_frame)
    assert server.log == []  # planning sends nothing
    j = plan.to_json()
    assert j["tiles_needed"] == len(plan.tiles) and j["tiles_missing"] == plan.missing


def test_fetch_then_rerun_fetches_nothing(server, tmp_path):
    cfg = _cfg(server)
    plan = _plan(cfg, tmp_path)
    seen = []
    report = fetch_tiles(cfg, plan, tmp_path, None, progress=lambda d, t, r: seen.append((d, t, r)), **FAST)
    assert isinstance(report, FetchReport) and report.ok
    assert report.done == len(plan.tiles) and report.cached_before == 0 and report.requests_sent == len(plan.tiles)
    assert [d for d, _, _ in seen] == list(range(1, len(plan.tiles) + 1))
    assert seen[-1][1] == len(plan.tiles) and seen[-1][2] > 0
    cache = _tile_cache(cfg, tmp_path)
    for t in plan.tiles:
        assert cache.lookup(*t) == coord_tile_png(t[0], t[1], t[2], 256)
    n_requests = len(server.log)
    again = _plan(cfg, tmp_path)
    assert again.cached == len(plan.tiles) and again.missing == 0 and again.requests == ()
    report2 = fetch_tiles(cfg, again, tmp_path, None, **FAST)
    assert report2.done == 0 and report2.requests_sent == 0 and report2.cached_before == len(plan.tiles)
    assert len(server.log) == n_requests


def test_scale_suffix_and_cache_layout(server, tmp_path):
    cfg = _cfg(server, tile_size_px=512)
    plan = _plan(cfg, tmp_path, n=1)
    fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    z, x, y = plan.tiles[0]
    assert all(p.endswith("@2x.png") for p, _, _ in server.log)
    entry = _tile_cache(cfg, tmp_path).path(z, x, y)
    assert entry.parts[-3:] == (str(z), str(x), f"{y}@2x.png")
    assert entry.with_name(entry.name + ".sha256").read_text().strip()
    assert not list(tmp_path.rglob("*.part"))


def test_rate_limit_and_bounded_concurrency(server, tmp_path):
    server.delay_s = 0.05
    cfg = _cfg(server, requests_per_second=40.0, max_concurrency=3)
    plan = _plan(cfg, tmp_path, n=8)
    n = len(plan.tiles)
    assert n >= 10
    t0 = time.monotonic()
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    elapsed = time.monotonic() - t0
    assert report.done == n
    assert elapsed >= (n - 1) / 40.0 * 0.95
    times = np.array(sorted(t for _, _, t in server.log))
    # evenly spaced, not bursts: no 0.25 s window holds more than 0.25 * 40 requests (+2 for jitter)
    in_window = np.searchsorted(times, times + 0.25) - np.arange(len(times))
    assert in_window.max() <= 12
    assert server.max_in_flight <= 3


# ----------------------------------------------------------------------------------- fault injection


def test_429_honours_retry_after(server, tmp_path):
    cfg = _cfg(server, max_concurrency=2)
    plan = _plan(cfg, tmp_path, n=2)
    first = plan.tiles[0]
    server.faults[first] = ["429"]
    server.retry_after = "1"
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert report.ok and report.done == len(plan.tiles) and report.retries == 1
    stamps = [t for p, _, t in server.log if p.startswith(f"/{first[0]}/{first[1]}/{first[2]}")]
    assert len(stamps) == 2 and stamps[1] - stamps[0] >= 0.95  # waited the server's Retry-After, not 10 ms
    # the pause is global: no other request went out during it either
    others = [t for p, _, t in server.log if stamps[0] + 0.2 < t < stamps[0] + 0.95]
    assert others == []
    assert len(server.log) == len(plan.tiles) + 1


def test_500s_are_retried_then_given_up_without_losing_finished_tiles(server, tmp_path):
    cfg = _cfg(server, max_retries=2)
    plan = _plan(cfg, tmp_path, n=3)
    good, bad = plan.tiles[0], plan.tiles[-1]
    server.faults[good] = ["500", "503"]
    server.always[bad] = "500"
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert report.done == len(plan.tiles) - 1 and not report.ok
    assert [t for t, _ in report.failed] == [bad]
    reason = report.failed[0][1]
    assert "3 attempt(s)" in reason and "HTTP 500" in reason and "127.0.0.1" in reason
    assert server.requests_for(f"/{bad[0]}/{bad[1]}/{bad[2]}") == 3  # 1 + max_retries, no more
    cache = _tile_cache(cfg, tmp_path)
    assert cache.status(*good) == "cached" and cache.status(*bad) == "missing"
    # the rerun asks only for what is missing
    del server.always[bad]
    before = len(server.log)
    report2 = fetch_tiles(cfg, _plan(cfg, tmp_path, n=3), tmp_path, None, **FAST)
    assert report2.ok and report2.done == 1 and report2.cached_before == len(plan.tiles) - 1
    assert len(server.log) - before == 1


def test_stalled_response_hits_the_timeout_and_is_retried(server, tmp_path):
    server.stall_s = 1.0
    cfg = _cfg(server, timeout_s=0.2, max_concurrency=1)
    plan = _plan(cfg, tmp_path, n=1)
    t = plan.tiles[0]
    server.faults[t] = ["stall"]
    t0 = time.monotonic()
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert report.ok and report.retries == 1
    assert server.requests_for(f"/{t[0]}/{t[1]}/{t[2]}") == 2
    assert time.monotonic() - t0 < 5
    # a tile that always stalls fails with a timeout reason
    server.always[plan.tiles[0]] = "stall"
    server.stall_s = 0.5
    cache = _tile_cache(cfg, tmp_path)
    for suffix in ("", ".sha256"):
        Path(str(cache.path(*t)) + suffix).unlink()
    cfg1 = _cfg(server, timeout_s=0.1, max_retries=1)
    report = fetch_tiles(cfg1, _plan(cfg1, tmp_path, n=1), tmp_path, None, **FAST)
    assert [x for x, _ in report.failed] == [t] and "timeout" in report.failed[0][1]


def test_truncated_body_is_retried_and_the_cache_holds_the_whole_tile(server, tmp_path):
    cfg = _cfg(server, max_concurrency=1)
    plan = _plan(cfg, tmp_path, n=1)
    t = plan.tiles[0]
    server.faults[t] = ["truncate", "truncate"]
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert report.ok and report.retries == 2
    assert _tile_cache(cfg, tmp_path).lookup(*t) == coord_tile_png(*t, 256)


def test_non_image_body_is_not_cached_and_not_retried(server, tmp_path):
    cfg = _cfg(server)
    plan = _plan(cfg, tmp_path, n=2)
    t = plan.tiles[1]
    server.always[t] = "notimage"
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert [x for x, _ in report.failed] == [t]
    assert "not an image" in report.failed[0][1] and "<html>" in report.failed[0][1]
    assert server.requests_for(f"/{t[0]}/{t[1]}/{t[2]}") == 1
    cache = _tile_cache(cfg, tmp_path)
    p = cache.path(*t)
    assert cache.status(*t) == "missing" and not list(p.parent.glob(p.name + "*"))
    assert report.done == len(plan.tiles) - 1


def test_404_is_recorded_as_no_coverage_and_not_asked_again(server, tmp_path):
    cfg = _cfg(server)
    plan = _plan(cfg, tmp_path, n=2)
    t = plan.tiles[0]
    server.no_coverage.add(t)
    report = fetch_tiles(cfg, plan, tmp_path, None, **FAST)
    assert report.ok and report.not_found == 1 and report.retries == 0
    again = _plan(cfg, tmp_path, n=2)
    assert again.not_found == 1 and again.missing == 0
    before = len(server.log)
    fetch_tiles(cfg, again, tmp_path, None, **FAST)
    assert len(server.log) == before


def test_401_stops_at_once_with_a_token_message(tmp_path):
    with TileServer(token="good-token-123") as server:
        cfg = _cfg(server, with_token=True, max_concurrency=1)
        plan = _plan(cfg, tmp_path, n=4)
        n = len(plan.tiles)
        # the server revokes the token after the 3rd tile
        for t in plan.tiles[3:]:
            server.always[t] = "401"
        with pytest.raises(AuthError) as info:
            fetch_tiles(cfg, plan, tmp_path, "good-token-123", **FAST)
        msg = str(info.value)
        assert "HTTP 401" in msg and "MAPBOX_ACCESS_TOKEN" in msg and "--token" in msg
        assert "good-token-123" not in msg
        assert len(server.log) == 4  # three tiles and one refusal: no retry, no storm
        rep = info.value.report
        # the message and the report count what was sent: 4 requests, 1 refused, the rest not fetched
        assert rep.done == 3 and rep.refused == 1 and rep.cancelled == n - 4 and rep.requests_sent == 4
        assert "after 4 request(s), 1 of them refused" in msg and f"{n - 4} not fetched" in msg
        assert _plan(cfg, tmp_path, n=4).cached == 3  # nothing finished is lost
        # with concurrency, at most the requests in flight see the 401
        server.always.clear()
        server.token = "other"
        cfg4 = _cfg(server, with_token=True, max_concurrency=4)
        with pytest.raises(AuthError):
            fetch_tiles(cfg4, _plan(cfg4, tmp_path, n=4), tmp_path, "good-token-123", **FAST)
        assert len(server.log) - 4 <= 4


def test_a_token_is_required_before_any_request(server, tmp_path):
    cfg = _cfg(server, with_token=True)
    with pytest.raises(AuthError, match="MAPBOX_ACCESS_TOKEN"):
        fetch_tiles(cfg, _plan(cfg, tmp_path), tmp_path, None, **FAST)
    assert server.log == []


def test_literal_token_in_a_template_is_refused():
    with pytest.raises(ConfigError, match=r"access_token=\{token\}") as info:
        parse_tile_source("https://example.com/{z}/{x}/{y}.png?access_token=pk.secret123")
    assert "pk.secret123" not in str(info.value)


# ------------------------------------------------------------------------------------------ secrets

FAKE = "pk.eyFAKE-TOKEN-7c3e91d0a5b2"


def _chain(exc: BaseException) -> list[str]:
    out = []
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        out += [str(exc), repr(exc), repr(getattr(exc, "args", ""))]
        exc = exc.__cause__ or exc.__context__
    return out


def test_the_token_never_leaks(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    texts: list[str] = []
    with TileServer(token=FAKE) as server:
        cfg = _cfg(server, with_token=True, max_retries=1)
        plan = _plan(cfg, tmp_path, n=3)
        texts += [repr(plan), str(plan.to_json()), "\n".join(plan.requests)]
        server.faults[plan.tiles[0]] = ["500"]
        server.faults[plan.tiles[1]] = ["truncate"]
        server.always[plan.tiles[2]] = "notimage"
        server.no_coverage.add(plan.tiles[3])
        report = fetch_tiles(cfg, plan, tmp_path, FAKE, **FAST)
        texts += [repr(report), str(report.to_json())]
        assert report.done >= 2 and report.failed
        # a refused token (a different fake one) and a dead server
        with pytest.raises(AuthError) as info:
            fetch_tiles(cfg, _plan(cfg, tmp_path, n=6), tmp_path, FAKE + "-wrong", **FAST)
        texts += _chain(info.value) + [repr(info.value.report)]
        port = server.port
    dead = SatelliteConfig(tiles=f"http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png?access_token={{token}}",
                           tile_size_px=256, timeout_s=0.2, max_retries=0)
    report = fetch_tiles(dead, plan_tiles(dead, WINDOW, CRS, *_poses(1), tmp_path), tmp_path, FAKE, **FAST)
    assert report.failed and "connection" in report.failed[0][1]
    texts += [repr(report), str(report.to_json())]
    prior = SatelliteRenderer(cfg, WINDOW, CRS, tmp_path)
    x, y, yaw = _poses(1)
    out = prior.extract(Pose(0, 0, float(x[0]), float(y[0]), float(yaw[0]), 0.0, 40.44))
    assert isinstance(out, (EncodedImage, Absent))
    texts += [str(prior.describe()), repr(prior.__getstate__())]
    for f in tmp_path.rglob("*"):
        texts.append(str(f))
        if f.is_file() and f.suffix in (".404", ".sha256", ".json"):
            texts.append(f.read_text())
    texts += [r.getMessage() for r in caplog.records] + [str(r.args) for r in caplog.records]
    assert any("127.0.0.1" in t for t in texts)  # the log did capture request lines
    leaks = [t for t in texts if "FAKE-TOKEN" in t or "7c3e91d0a5b2" in t]
    assert leaks == []
