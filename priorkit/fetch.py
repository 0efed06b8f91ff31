"""The fetch stage: the only code that talks to a network.

- :func:`plan_tiles` says which tiles each frame needs, how many are cached and what requests a fetch
  would send (URLs with the token redacted). No network.
- :func:`fetch_tiles` downloads what is missing into the on-disk cache: bounded concurrency, a rate limit,
  retries with exponential backoff and jitter on 429 / 5xx / timeouts / truncated bodies (honouring
  ``Retry-After`` up to ``[satellite] max_wait_s``; long waits are logged at WARNING with the host), a
  401 / 403 stops everything at once (:class:`AuthError`, no retry storm), a 404 is recorded as no coverage
  (with its date; ``refresh_not_found_after_days`` asks again), a body that is not a tile (not an image,
  a header declaring another size, over ``max_tile_bytes``) is rejected and never cached. Each request has
  a total deadline (``timeout_s``). Every tile is written atomically as it arrives, so an interrupted
  fetch loses nothing finished and a rerun fetches only the rest (and removes its ``.part`` files).
- :func:`overpass_osm_path` / :func:`fetch_overpass`: OpenStreetMap highways for a bbox from an Overpass
  endpoint, one request at a time, cached (see :mod:`priorkit.sources.overpass`).

The access token is an argument, never read from a config; it never appears in a cache path, log record,
exception or plan.
"""

from __future__ import annotations

import dataclasses
import logging
import random
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from priorkit.config import EgoWindow, SatelliteConfig
from priorkit.errors import AuthError, FetchError
from priorkit.geometry.projection import LogCRS
from priorkit.geometry.tiles import MAX_LAT_DEG, choose_zooms, lonlat_to_global_px
from priorkit.priors.satellite import frame_corners_lonlat
from priorkit.sources import overpass as _overpass
from priorkit.sources.tiles import (
    HttpTileSource,
    RejectedTileError,
    TileCache,
    TileSpec,
    TransientTileError,
    decode_tile,
    open_tile_reader,
    parse_tile_source,
    redact,
    secret_registered,
)

__all__ = [
    "TilePlan",
    "FetchReport",
    "plan_tiles",
    "fetch_tiles",
    "overpass_osm_path",
    "fetch_overpass",
    "RateLimiter",
    "backoff_delay",
    "WAIT_NOTICE_S",
]

log = logging.getLogger(__name__)

Tile = tuple[int, int, int]


# ------------------------------------------------------------------------------------------- planning


@dataclass(frozen=True, repr=False)
class TilePlan:
    """What the satellite prior of one log needs, and what a fetch would do.

    ``tiles``: sorted unique (z, x, y) over all frames. ``frame_tile_offsets`` [F + 1] and
    ``frame_tile_index`` [K]: frame f needs ``tiles[i]`` for i in
    ``frame_tile_index[frame_tile_offsets[f]:frame_tile_offsets[f+1]]`` (:meth:`tiles_for_frame`).
    ``cached`` / ``not_found`` / ``missing``: tiles in the cache, recorded as no coverage (404), absent.
    ``requests``: the URLs a fetch would send, one per missing tile, token shown as REDACTED (empty for
    local sources). ``frames_outside``: frames beyond Web Mercator's latitude range (no tiles).
    """

    spec: TileSpec
    zooms: tuple[int, ...]
    tiles: tuple[Tile, ...]
    cached: int
    not_found: int
    missing: int
    missing_tiles: tuple[Tile, ...]
    requests: tuple[str, ...]
    frame_tile_offsets: tuple[int, ...]
    frame_tile_index: tuple[int, ...]
    frames_outside: int = 0

    def __repr__(self) -> str:  # a plan may list 100k tiles: keep its repr to the counts
        return (
            f"TilePlan(source={self.spec.name!r}, frames={self.frames}, zooms={self.zooms}, "
            f"tiles={len(self.tiles)}, cached={self.cached}, not_found={self.not_found}, missing={self.missing})"
        )

    @property
    def frames(self) -> int:
        """Number of frames planned."""
        return len(self.frame_tile_offsets) - 1

    def tiles_for_frame(self, f: int) -> list[Tile]:
        """The tiles frame ``f`` (position in the planned arrays) needs."""
        a, b = self.frame_tile_offsets[f], self.frame_tile_offsets[f + 1]
        return [self.tiles[i] for i in self.frame_tile_index[a:b]]

    def to_json(self, max_requests: int = 10) -> dict[str, Any]:
        """JSON-able summary (for ``priorkit plan``): counts, zooms, the first ``max_requests`` URLs."""
        return {
            "source": self.spec.name,
            "provider": self.spec.provider,
            "tileset": self.spec.tileset,
            "tile_size_px": self.spec.tile_size_px,
            "frames": self.frames,
            "frames_outside": self.frames_outside,
            "zooms": list(self.zooms),
            "tiles_needed": len(self.tiles),
            "tiles_cached": self.cached,
            "tiles_no_coverage": self.not_found,
            "tiles_missing": self.missing,
            "requests": len(self.requests),
            "request_examples": list(self.requests[:max_requests]),
        }


def _tile_key(z: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(z, x, y) packed into one int64 that sorts as the tuple does (x, y < 2^26)."""
    return (np.int64(z) << 52) | (np.asarray(x, np.int64) << 26) | np.asarray(y, np.int64)


def _tile_of_key(key: int) -> Tile:
    return (key >> 52, (key >> 26) & ((1 << 26) - 1), key & ((1 << 26) - 1))


def plan_tiles(
    cfg: SatelliteConfig,
    window: EgoWindow,
    crs: LogCRS,
    x_m: np.ndarray,
    y_m: np.ndarray,
    yaw_rad: np.ndarray,
    cache_dir: Path,
) -> TilePlan:
    """Which tiles each frame needs (zoom per frame at its latitude, corner range + 1 px margin).

    ``x_m``, ``y_m``, ``yaw_rad``: [F] ego poses in the log CRS. Reads only the cache's (or the local
    source's) index; never the network. Uses exactly the rule :class:`SatellitePrior` uses per frame.

    Raises:
        ConfigError: ``cfg.tiles`` is not a valid source.
    """
    spec = parse_tile_source(cfg.tiles, cfg.tile_size_px)
    ts = spec.tile_size_px
    x = np.atleast_1d(np.asarray(x_m, dtype=np.float64))
    n_frames = int(x.shape[0])
    frame = np.zeros(0, np.int64)
    keys = np.zeros(0, np.int64)
    outside = 0
    if n_frames:
        lon, lat = frame_corners_lonlat(window, crs, x, y_m, yaw_rad)
        lat_mean = lat.mean(axis=1)
        valid = np.abs(lat_mean) < MAX_LAT_DEG - 0.01
        outside = int(n_frames - valid.sum())
        zoom = np.full(n_frames, -1, dtype=np.int64)
        zoom[valid] = choose_zooms(lat_mean[valid], window.resolution_m, ts)
        parts_frame, parts_rank, parts_key = [], [], []
        for z in np.unique(zoom[valid]).tolist():
            sel = np.flatnonzero(zoom == z)
            gx, gy = lonlat_to_global_px(lon[sel], lat[sel], z, ts)
            # tile_range with a 1 px margin, for every frame of this zoom at once.
            x0 = np.floor((gx.min(axis=1) - 1.0) / ts).astype(np.int64)
            x1 = np.floor((gx.max(axis=1) + 1.0) / ts).astype(np.int64)
            y0 = np.maximum(0, np.floor((gy.min(axis=1) - 1.0) / ts).astype(np.int64))
            y1 = np.minimum((1 << z) - 1, np.floor((gy.max(axis=1) + 1.0) / ts).astype(np.int64))
            nx, ny = x1 - x0 + 1, y1 - y0 + 1
            width = int(nx.max())
            # tiles_in_range's order: rows, then columns.
            for dy in range(int(ny.max())):
                for dx in range(width):
                    ok = (dy < ny) & (dx < nx)
                    parts_frame.append(sel[ok])
                    parts_rank.append(np.full(int(ok.sum()), dy * width + dx, np.int64))
                    parts_key.append(_tile_key(z, (x0[ok] + dx) % (1 << z), y0[ok] + dy))
        if parts_frame:
            frame, rank, keys = (np.concatenate(a) for a in (parts_frame, parts_rank, parts_key))
            order = np.lexsort((rank, frame))
            frame, keys = frame[order], keys[order]
    unique_keys, flat = np.unique(keys, return_inverse=True)
    ordered = tuple(_tile_of_key(int(k)) for k in unique_keys.tolist())
    offsets = np.searchsorted(frame, np.arange(n_frames + 1)).tolist()
    reader = open_tile_reader(spec, Path(cache_dir))
    cached = not_found = 0
    missing: list[Tile] = []
    for t in ordered:
        st = reader.status(*t)
        if st == "cached":
            cached += 1
        elif st == "not_found":
            not_found += 1
        else:
            missing.append(t)
    requests = tuple(spec.url(*t, None) for t in missing) if spec.kind == "http" else ()
    return TilePlan(
        spec=spec,
        zooms=tuple(sorted({t[0] for t in ordered})),
        tiles=ordered,
        cached=cached,
        not_found=not_found,
        missing=len(missing),
        missing_tiles=tuple(missing),
        requests=requests,
        frame_tile_offsets=tuple(offsets),
        frame_tile_index=tuple(np.asarray(flat).reshape(-1).tolist()),
        frames_outside=outside,
    )


# -------------------------------------------------------------------------------------------- fetching

#: A wait between attempts longer than this (seconds) is shown at WARNING (the default level), naming
#: the host; shorter ones at INFO.
WAIT_NOTICE_S = 5.0


@dataclass(frozen=True)
class FetchReport:
    """What :func:`fetch_tiles` did.

    ``done``: tiles downloaded and cached by this call; ``cached_before``: tiles already cached (or
    recorded 404) before it; ``not_found``: new 404s recorded (no coverage); ``failed``: (tile, reason)
    for tiles given up on (retries exhausted, rejected, unexpected status, a wait over ``max_wait_s``);
    ``rejected``: how many of ``failed`` were bodies refused as tiles (not an image, not the expected
    size, over ``max_tile_bytes``: never cached, never retried); ``refused``: tiles whose request the
    server refused (401 / 403); ``cancelled``: tiles left unfinished because the fetch stopped (a 401 /
    403, or a server asking for a wait over ``max_wait_s``); ``requests_sent``; ``retries``;
    ``elapsed_s``; ``not_found_retried``: recorded 404s asked again (``refresh_not_found_after_days``);
    ``partial_removed``: ``.part`` files of a killed fetch removed; ``longest_wait_s``: the longest wait
    between attempts.
    """

    done: int
    cached_before: int
    not_found: int
    failed: tuple[tuple[Tile, str], ...]
    cancelled: int
    requests_sent: int
    retries: int
    elapsed_s: float
    tiles_per_s: float = 0.0
    messages: tuple[str, ...] = field(default=())
    rejected: int = 0
    refused: int = 0
    not_found_retried: int = 0
    partial_removed: int = 0
    longest_wait_s: float = 0.0

    @property
    def ok(self) -> bool:
        """True when every tile needed is now cached or recorded as no coverage."""
        return not self.failed and self.cancelled == 0 and self.refused == 0

    def to_json(self) -> dict[str, Any]:
        """JSON-able summary (for ``priorkit fetch``)."""
        return {
            "done": self.done,
            "cached_before": self.cached_before,
            "not_found": self.not_found,
            "failed": [{"tile": list(t), "reason": r} for t, r in self.failed],
            "rejected": self.rejected,
            "refused": self.refused,
            "cancelled": self.cancelled,
            "requests_sent": self.requests_sent,
            "retries": self.retries,
            "not_found_retried": self.not_found_retried,
            "partial_removed": self.partial_removed,
            "longest_wait_s": round(self.longest_wait_s, 3),
            "elapsed_s": round(self.elapsed_s, 3),
            "tiles_per_s": round(self.tiles_per_s, 2),
        }


class RateLimiter:
    """At most ``rate`` acquisitions per second across threads (evenly spaced), with a global pause.

    ``pause_until(t)`` (a ``Retry-After``) holds every caller until monotonic time ``t``.
    """

    def __init__(self, rate_per_s: float, stop: threading.Event | None = None):
        self.interval = 1.0 / rate_per_s if rate_per_s and rate_per_s > 0 else 0.0
        self._next = time.monotonic()
        self._lock = threading.Lock()
        self._stop = stop or threading.Event()

    def pause_until(self, t: float) -> bool:
        """No acquisition before monotonic time ``t``. True if this extends the pause by more than 1 s
        (so a pause that several workers report at once is announced once)."""
        with self._lock:
            extends = t > self._next + 1.0
            self._next = max(self._next, t)
        return extends

    def acquire(self) -> bool:
        """Wait for a slot; False if the stop event was set meanwhile."""
        with self._lock:
            now = time.monotonic()
            slot = max(now, self._next)
            self._next = slot + self.interval
        delay = slot - time.monotonic()
        if delay > 0 and self._stop.wait(delay):
            return False
        return not self._stop.is_set()


def backoff_delay(attempt: int, base_s: float, max_s: float, rng: random.Random) -> float:
    """Exponential backoff with jitter: uniform in [d/2, d], d = min(max_s, base_s · 2^attempt)."""
    d = min(max_s, base_s * (2.0**attempt))
    return d / 2.0 + rng.uniform(0.0, d / 2.0)


class _Counter:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.requests = 0
        self.retries = 0
        self.longest_wait_s = 0.0


def fetch_tiles(
    cfg: SatelliteConfig,
    plan: TilePlan,
    cache_dir: Path,
    token: str | None,
    progress: Callable[[int, int, float], None] | None = None,
    *,
    backoff_base_s: float = 1.0,
    backoff_max_s: float = 60.0,
    retry_after_max_s: float | None = None,
    seed: int | None = None,
    on_wait: Callable[[str, float], None] | None = None,
) -> FetchReport:
    """Download the plan's missing tiles into the cache.

    ``progress(finished, total, tiles_per_s)`` is called from the calling thread after each tile is
    settled (cached, 404, failed). Concurrency ``cfg.max_concurrency``, ``cfg.requests_per_second``,
    ``cfg.timeout_s`` total per request, bodies capped at ``cfg.max_tile_bytes``, ``cfg.max_retries``
    retries per tile. A tile's size is read from its header before it is decoded: a tile that is not
    ``cfg.tile_size_px`` square (a decompression bomb), not an image or too large is rejected (never
    cached, never retried, reported in ``failed`` and counted in ``rejected``).

    Waits: exponential backoff from ``backoff_base_s`` up to ``min(backoff_max_s, cfg.max_wait_s)``, or the
    server's ``Retry-After`` (a pause of every worker). A server asking for more than ``retry_after_max_s``
    (default ``cfg.max_wait_s``) stops the fetch: the tiles left are reported cancelled, to be fetched by a
    later run. Every wait over :data:`WAIT_NOTICE_S` is logged at WARNING with the host (never the query or
    token) and passed to ``on_wait(host, seconds)`` (called from a worker thread), e.g. for a progress bar.
    Tests make the waits tiny.

    Recorded 404s older than ``cfg.refresh_not_found_after_days`` are asked again. ``.part`` files of a
    killed fetch are removed first (when no other fetch of this source runs). Local sources and a fully
    cached plan send nothing and need no token.

    Raises:
        AuthError: the server answered 401 / 403 (or a token is needed and none was given). Tiles fetched
            before it stay cached; ``exc.report`` holds the :class:`FetchReport`.
    """
    start = time.monotonic()
    spec = plan.spec
    if spec.kind != "http":
        return FetchReport(0, len(plan.tiles), 0, (), 0, 0, 0, 0.0)
    cache = TileCache(Path(cache_dir), spec)
    refresh_s = None if cfg.refresh_not_found_after_days is None else cfg.refresh_not_found_after_days * 86400.0
    now = time.time()
    todo: list[Tile] = []
    retried = 0
    for t in plan.tiles:
        st = cache.status(*t)
        if st == "missing":
            todo.append(t)
        elif st == "not_found" and refresh_s is not None:
            since = cache.not_found_since(*t)
            if since is None or now - since >= refresh_s:
                todo.append(t)
                retried += 1
    cached_before = len(plan.tiles) - len(todo)
    if not todo:
        return FetchReport(0, cached_before, 0, (), 0, 0, 0, time.monotonic() - start)
    wait_cap = float(cfg.max_wait_s if retry_after_max_s is None else retry_after_max_s)
    with secret_registered(token), cache.fetch_lock(list(plan.tiles)) as removed:
        if removed:
            log.info("removed %d .part file(s) left by an interrupted fetch in %s", removed, cache.root)
        source = HttpTileSource(spec, token=token, timeout_s=cfg.timeout_s, max_tile_bytes=cfg.max_tile_bytes)
        try:
            report = _run_fetch(
                cfg, todo, cache, source, cached_before, progress, start,
                backoff_base_s, min(backoff_max_s, float(cfg.max_wait_s)), wait_cap, random.Random(seed), token,
                on_wait,
            )
        except AuthError as exc:
            rep = getattr(exc, "report", None)
            if rep is not None:
                exc.report = dataclasses.replace(rep, not_found_retried=retried, partial_removed=removed or 0)  # type: ignore[attr-defined]
            raise
        finally:
            source.close()
    return dataclasses.replace(report, not_found_retried=retried, partial_removed=removed or 0)


def _detail(message: str, shown: str) -> str:
    """An error message without its leading URL (for lines that name the host only)."""
    return message[len(shown) + 2:] if message.startswith(shown + ": ") else "request failed"


def _run_fetch(
    cfg: SatelliteConfig,
    todo: list[Tile],
    cache: TileCache,
    source: HttpTileSource,
    cached_before: int,
    progress: Callable[[int, int, float], None] | None,
    start: float,
    backoff_base_s: float,
    backoff_max_s: float,
    retry_after_max_s: float,
    rng: random.Random,
    token: str | None,
    on_wait: Callable[[str, float], None] | None,
) -> FetchReport:
    stop = threading.Event()
    limiter = RateLimiter(cfg.requests_per_second, stop)
    counter = _Counter()
    rng_lock = threading.Lock()
    auth_message: list[str] = []
    stop_message: list[str] = []
    ts = source.spec.tile_size_px
    host = source.host

    def announce(delay: float, what: str) -> None:
        with counter.lock:
            counter.longest_wait_s = max(counter.longest_wait_s, delay)
        if delay > WAIT_NOTICE_S:
            log.warning("waiting %.0f s for %s: %s", delay, host, what,
                        extra={"priorkit_wait": {"host": host, "seconds": delay}})
            if on_wait is not None:
                on_wait(host, delay)
        else:
            log.info("waiting %.2f s for %s: %s", delay, host, what)

    def one(tile: Tile) -> tuple[str, str]:
        z, x, y = tile
        shown = source.redacted_url(z, x, y)
        last = "not attempted"
        for attempt in range(cfg.max_retries + 1):
            if not limiter.acquire():
                return "cancelled", "stopped"
            with counter.lock:
                counter.requests += 1
                if attempt:
                    counter.retries += 1
            try:
                body = source.read(z, x, y)
            except AuthError as exc:
                stop.set()
                msg = redact(str(exc), token)
                with counter.lock:
                    if not auth_message:
                        auth_message.append(msg)
                return "auth", msg
            except TransientTileError as exc:
                last = redact(str(exc), token)
                if attempt == cfg.max_retries:
                    break
                detail = _detail(last, shown)
                if exc.retry_after_s is not None:
                    delay = exc.retry_after_s
                    if delay > retry_after_max_s:
                        msg = (
                            f"{host} asked to wait {delay:.0f} s before the next request ({detail}, Retry-After), "
                            f"more than [satellite] max_wait_s = {retry_after_max_s:g} s: fetch stopped without "
                            "asking again early; rerun priorkit fetch later (or raise max_wait_s)"
                        )
                        with counter.lock:
                            first = not stop_message
                            if first:
                                stop_message.append(msg)
                        if first:
                            log.warning("%s", msg)
                        stop.set()
                        return "failed", msg
                    if limiter.pause_until(time.monotonic() + delay):
                        announce(delay, f"{detail} with Retry-After; every request pauses, then the fetch resumes")
                else:
                    with rng_lock:
                        delay = backoff_delay(attempt, backoff_base_s, backoff_max_s, rng)
                    announce(delay, f"tile {z}/{x}/{y}: {detail}; retry {attempt + 1} of {cfg.max_retries}")
                if stop.wait(delay):
                    return "cancelled", "stopped"
                continue
            except RejectedTileError as exc:
                return "rejected", redact(str(exc), token)
            except FetchError as exc:
                return "failed", redact(str(exc), token)
            if body is None:
                cache.put_not_found(z, x, y, shown)
                return "not_found", ""
            try:
                decode_tile(body, ts, shown)  # header first: a bomb is rejected before any decoding
            except RejectedTileError as exc:
                return "rejected", redact(str(exc), token)
            cache.put(z, x, y, body)
            return "done", ""
        return "failed", f"gave up after {cfg.max_retries + 1} attempt(s): {last}"

    total = len(todo)
    done = not_found = cancelled = finished = refused = rejected = 0
    failed: list[tuple[Tile, str]] = []
    workers = max(1, int(cfg.max_concurrency))
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="priorkit-fetch")
    pending: dict[Future, Tile] = {}
    it = iter(todo)
    try:
        # Keep at most 2 x workers tiles in flight, so a stop leaves nothing queued.
        for tile in it:
            pending[pool.submit(one, tile)] = tile
            if len(pending) >= 2 * workers:
                break
        while pending:
            ready, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in ready:
                tile = pending.pop(fut)
                outcome, reason = fut.result()
                finished += 1
                if outcome == "done":
                    done += 1
                elif outcome == "not_found":
                    not_found += 1
                elif outcome in ("failed", "rejected"):
                    if outcome == "rejected":
                        rejected += 1
                        reason = f"rejected: {reason}"
                    failed.append((tile, reason))
                    log.warning("tile %s failed: %s", tile, reason)
                elif outcome == "auth":
                    refused += 1
                else:
                    cancelled += 1
                if progress is not None:
                    elapsed = max(time.monotonic() - start, 1e-9)
                    progress(finished, total, (done + not_found) / elapsed)
            if not stop.is_set():
                for tile in it:
                    pending[pool.submit(one, tile)] = tile
                    if len(pending) >= 2 * workers:
                        break
    except BaseException:
        stop.set()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if stop.is_set():
        cancelled += sum(1 for _ in it)
    elapsed = time.monotonic() - start
    report = FetchReport(
        done=done,
        cached_before=cached_before,
        not_found=not_found,
        failed=tuple(sorted(failed)),
        cancelled=cancelled,
        requests_sent=counter.requests,
        retries=counter.retries,
        elapsed_s=elapsed,
        tiles_per_s=(done + not_found) / elapsed if elapsed > 0 else 0.0,
        messages=tuple(auth_message + stop_message),
        rejected=rejected,
        refused=refused,
        longest_wait_s=counter.longest_wait_s,
    )
    if auth_message:
        err = AuthError(
            f"{auth_message[0]}. Fetch stopped after {counter.requests} request(s), {refused} of them refused: "
            f"{done} tile(s) fetched before the refusal are cached, {cancelled} not fetched; rerun priorkit "
            "fetch with a valid token to get the rest"
        )
        err.report = report  # type: ignore[attr-defined]
        raise err
    return report


# -------------------------------------------------------------------------------------------- overpass


def overpass_osm_path(
    endpoint: str, bbox_lonlat: tuple[float, float, float, float], cache_dir: Path, tile_deg: float
) -> Path:
    """Where the merged ``.osm`` for this Overpass request lives in the cache (it may not exist yet).

    Keyed by endpoint, bbox (min_lon, min_lat, max_lon, max_lat; already buffered), tiling and query.
    """
    return _overpass.merged_path(endpoint, bbox_lonlat, Path(cache_dir), tile_deg)


def fetch_overpass(
    endpoint: str,
    bbox_lonlat: tuple[float, float, float, float],
    cache_dir: Path,
    tile_deg: float,
    progress: Callable[[int, int, float], None] | None = None,
    **options: Any,
) -> Path:
    """Fetch (or reuse) the highways of a bbox from an Overpass endpoint; return the merged ``.osm`` path.

    The bbox is split into tiles of ``tile_deg`` degrees queried one at a time (each part cached as it
    arrives, so an interrupted fetch resumes), then merged. A rerun with the same request sends nothing.
    ``progress(parts_done, parts_total, parts_per_s)``. ``options``: ``timeout_s``, ``max_retries``,
    ``backoff_base_s``, ``backoff_max_s``, ``retry_after_max_s`` (see
    :func:`priorkit.sources.overpass.fetch`).

    Raises:
        FetchError: the endpoint failed after its retries, or answered with an error.
    """
    return _overpass.fetch(endpoint, bbox_lonlat, Path(cache_dir), tile_deg, progress=progress, **options)
