"""Whole-run ergonomics: one progress bar for an extract, and per-city summaries of extract and plan.

:class:`RunProgress` is what the CLI hands to :func:`priorkit.pipeline.extract` as ``progress``: the run
tells it the pending shards once (:meth:`RunProgress.planned`) and every finished shard
(:meth:`RunProgress.shard_done`); it draws one bar (logs and frames done, frames/s, ETA) on a terminal
only, and keeps per-city counts for the closing summary. Anything else callable as
``progress(frames_done_now, frames_total)`` still works.

A log's *city* is what its CRS says (:func:`city_of_crs`): the Argoverse 2 city (``PIT``), the nuScenes
location, or for a plain GPS log the 0.5 degree cell of its first fix (``40.5N 80.0W``).
"""

from __future__ import annotations

import re
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Iterable

if TYPE_CHECKING:
    from rich.console import Console

    from priorkit.pipeline.writer import ShardResult
    from priorkit.sources.logs import LogFrames

__all__ = ["RunProgress", "CityStats", "city_of_crs", "plan_summary", "city_summary_lines", "plan_summary_lines"]

_LAT0 = re.compile(r"\+lat_0=([-+0-9.e]+)")
_LON0 = re.compile(r"\+lon_0=([-+0-9.e]+)")
#: Side of the cell that names a GPS log's region, degrees (about 55 km of latitude).
REGION_CELL_DEG = 0.5


def city_of_crs(crs: dict[str, Any]) -> str:
    """The city (or region) a log's CRS JSON names: ``PIT``, ``boston-seaport``, ``40.5N 80.0W``, or its name."""
    name = str(crs.get("name", ""))
    for prefix in ("av2:", "nuscenes:"):
        if name.startswith(prefix):
            return name[len(prefix):]
    text = str(crs.get("crs", ""))
    lat, lon = _LAT0.search(text), _LON0.search(text)
    if lat and lon:
        la = round(float(lat.group(1)) / REGION_CELL_DEG) * REGION_CELL_DEG
        lo = round(float(lon.group(1)) / REGION_CELL_DEG) * REGION_CELL_DEG
        return f"{abs(la):.1f}{'N' if la >= 0 else 'S'} {abs(lo):.1f}{'E' if lo >= 0 else 'W'}"
    return name or "unknown"


@dataclass
class CityStats:
    """One city's share of an extract: logs and frames written now, presence per prior, failures."""

    logs: set[str] = field(default_factory=set)
    frames: int = 0
    shards: int = 0
    failures: int = 0
    presence: dict[str, dict[str, int]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"logs": len(self.logs), "frames": self.frames, "shards": self.shards, "failures": self.failures,
                "presence": self.presence}


class RunProgress:
    """One bar for the run and per-city counts (see the module docstring).

    ``console``: where the bar goes (stderr); ``enabled``: False in ``--quiet`` / ``--json`` modes; the
    bar is drawn only when the console is a terminal, never in CI logs or pipes.
    """

    def __init__(self, console: "Console | None" = None, enabled: bool = True) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.console = console or Console(stderr=True)
        self.show = bool(enabled and self.console.is_terminal)
        self._bar = Progress(
            TextColumn("[bold]extract"), BarColumn(), TextColumn("{task.fields[logs]}"),
            TextColumn("{task.fields[frames]}"), TextColumn("{task.fields[rate]}"), TextColumn("ETA"), TimeRemainingColumn(), TimeElapsedColumn(),
            console=self.console, disable=not self.show, transient=False,
        )
        self._task = self._bar.add_task("frames", total=None, logs="", frames="", rate="")
        self._start = time.perf_counter()
        self.logs_total = 0
        self.frames_total = 0
        self.frames_done = 0
        self._shards_left: dict[str, int] = {}
        self._city_of_log: dict[str, str] = {}
        self.cities: "OrderedDict[str, CityStats]" = OrderedDict()

    # ------------------------------------------------------------------ hooks called by extract()

    def planned(self, tasks: Iterable[tuple[str, int, Any]], frames_by_log: dict[str, "LogFrames"]) -> None:
        """The run's pending shards ``(log_id, shard_index, positions)`` and the logs' frames (for their city)."""
        self._shards_left.clear()
        total = 0
        for log_id, _, positions in tasks:
            self._shards_left[log_id] = self._shards_left.get(log_id, 0) + 1
            total += len(positions)
        for log_id, frames in frames_by_log.items():
            self._city_of_log[log_id] = city_of_crs(frames.crs.to_json())
        self.logs_total = len(self._shards_left)
        self.frames_total = total
        self._refresh()

    def shard_done(self, result: "ShardResult") -> None:
        """One shard finished (written or failed)."""
        stats = self.cities.setdefault(self._city_of_log.get(result.log_id, "unknown"), CityStats())
        stats.logs.add(result.log_id)
        if result.error is not None:
            stats.failures += 1
        else:
            stats.frames += result.frames
            stats.shards += 1
            entry = next((e for e in result.entries if e.presence is not None), None)  # one format's counts
            if entry is not None:
                for prior, counts in entry.presence.items():
                    target = stats.presence.setdefault(prior, {})
                    for reason, n in counts.items():
                        target[reason] = target.get(reason, 0) + n
        self.frames_done += result.frames
        if result.log_id in self._shards_left:
            self._shards_left[result.log_id] -= 1
        self._refresh()

    def __call__(self, frames_done_now: int, frames_total: int) -> None:  # the plain callback, for other callers
        self.frames_done += frames_done_now
        self.frames_total = max(self.frames_total, frames_total)
        self._refresh()

    # ------------------------------------------------------------------ reading it

    @property
    def logs_done(self) -> int:
        return sum(1 for n in self._shards_left.values() if n <= 0)

    def rate_fps(self) -> float:
        return self.frames_done / max(time.perf_counter() - self._start, 1e-9)

    def eta_s(self) -> float | None:
        """Seconds left at the rate so far (None before the first frame)."""
        rate = self.rate_fps()
        if self.frames_done == 0 or rate <= 0:
            return None
        return max(self.frames_total - self.frames_done, 0) / rate

    def city_summary(self) -> dict[str, dict[str, Any]]:
        """``{city: {logs, frames, shards, failures, presence}}`` of the shards this run finished."""
        return {city: s.to_json() for city, s in sorted(self.cities.items())}

    def _refresh(self) -> None:
        if not self.show:
            return
        self._bar.update(self._task, total=self.frames_total or None, completed=self.frames_done,
                         logs=f"{self.logs_done:,}/{self.logs_total:,} logs",
                         frames=f"{self.frames_done:,}/{self.frames_total:,} frames", rate=f"{self.rate_fps():,.0f} frames/s")

    def __enter__(self) -> "RunProgress":
        self._start = time.perf_counter()
        self._bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._bar.__exit__(*exc)


# ---------------------------------------------------------------------------------- summaries as text


def _pct(part: int, whole: int) -> str:
    return "-" if whole == 0 else f"{100.0 * part / whole:.0f}%"


def city_summary_lines(cities: dict[str, dict[str, Any]], priors: tuple[str, ...] = ("sd", "sd_raster", "hd", "satellite", "gt")) -> list[str]:
    """One aligned line per city of an extract: logs, frames, and the share of frames each prior is present in."""
    if not cities:
        return []
    shown = [p for p in priors
             if any(set(c["presence"].get(p, {})) - {"not configured"} for c in cities.values())]
    width = max(len(c) for c in cities)
    lines = [f"  {'city':<{width}}  {'logs':>6}  {'frames':>9}  " + "  ".join(f"{p:>9}" for p in shown) + "  failed"]
    for city, c in cities.items():
        cells = []
        for p in shown:
            counts = c["presence"].get(p, {})
            cells.append(f"{_pct(counts.get('present', 0), sum(counts.values())):>9}")
        lines.append(f"  {city:<{width}}  {c['logs']:>6,}  {c['frames']:>9,}  " + "  ".join(cells) + f"  {c['failures']:>6,}")
    return lines


def plan_summary(entries: list[dict[str, Any]]) -> dict[str, Any]:
    """Per city over ``plan`` entries: logs, frames, shards, coverage and what is missing (JSON-able).

    Per city: ``logs``, ``frames``, ``shards``; ``sd_frames_in_coverage`` / ``hd_frames_in_map`` (frames
    whose window the SD extract or HD map covers, where configured); ``satellite_tiles`` (needed, cached,
    missing); ``missing``: ``{what: count}`` of what keeps frames from their priors (logs without SD or HD
    and why, Overpass areas not fetched, satellite tiles missing, frames outside coverage, errors).
    Unreadable logs count under ``"unreadable"``.
    """
    cities: dict[str, dict[str, Any]] = {}
    for e in entries:
        if "log_id" not in e:
            c = cities.setdefault("unreadable", _empty_city())
            c["logs"] += 1
            _bump(c["missing"], "logs that cannot be read")
            continue
        c = cities.setdefault(city_of_crs(e.get("crs", {})), _empty_city())
        n = int(e.get("frames", 0))
        c["logs"] += 1
        c["frames"] += n
        c["shards"] += int(e.get("shards", 0))
        if n == 0:
            _bump(c["missing"], "logs with no frames")
        if "error" in e:
            _bump(c["missing"], "logs with errors")
        sd = e.get("sd")
        if isinstance(sd, dict) and sd.get("reason") != "not configured":
            c.setdefault("sd_frames_in_coverage", 0)
            if "frames_in_coverage" in sd:
                c["sd_frames_in_coverage"] += int(sd["frames_in_coverage"])
                if n - int(sd["frames_in_coverage"]) > 0:
                    _bump(c["missing"], "frames outside the SD extract", n - int(sd["frames_in_coverage"]))
            elif "reason" in sd:
                _bump(c["missing"], f"logs without SD: {sd['reason']}")
            if "overpass" in sd and not sd.get("cached"):
                _bump(c["missing"], "Overpass areas not fetched")
        hd = e.get("hd")
        if isinstance(hd, dict) and hd.get("reason") != "not configured":
            c.setdefault("hd_frames_in_map", 0)
            if "frames_in_map" in hd:
                c["hd_frames_in_map"] += int(hd["frames_in_map"])
            elif "reason" in hd:
                _bump(c["missing"], f"logs without HD: {hd['reason']}")
        sat = e.get("satellite")
        if isinstance(sat, dict) and "tiles_needed" in sat:
            t = c.setdefault("satellite_tiles", {"needed": 0, "cached": 0, "missing": 0})
            t["needed"] += int(sat["tiles_needed"])
            t["cached"] += int(sat["tiles_cached"])
            t["missing"] += int(sat["tiles_missing"])
            if sat["tiles_missing"]:
                _bump(c["missing"], "satellite tiles not fetched", int(sat["tiles_missing"]))
    totals = {"logs": sum(c["logs"] for c in cities.values()), "frames": sum(c["frames"] for c in cities.values()),
              "shards": sum(c["shards"] for c in cities.values())}
    return {"cities": dict(sorted(cities.items())), **totals}


def _empty_city() -> dict[str, Any]:
    return {"logs": 0, "frames": 0, "shards": 0, "missing": {}}


def _bump(d: dict[str, int], key: str, n: int = 1) -> None:
    d[key] = d.get(key, 0) + n


def plan_summary_lines(summary: dict[str, Any]) -> list[str]:
    """The per-city plan as aligned text: one line per city, then what is missing per city."""
    cities = summary["cities"]
    if not cities:
        return ["no logs"]
    width = max(max(len(c) for c in cities), 4)
    lines = [f"{summary['logs']:,} log(s), {summary['frames']:,} frames, {summary['shards']:,} shard(s) in "
             f"{len(cities)} cit{'y' if len(cities) == 1 else 'ies'}",
             f"  {'city':<{width}}  {'logs':>6}  {'frames':>9}  {'SD cover':>8}  {'HD map':>8}  {'sat tiles':>15}"]
    for city, c in cities.items():
        sd = _pct(c["sd_frames_in_coverage"], c["frames"]) if "sd_frames_in_coverage" in c else "-"
        hd = _pct(c["hd_frames_in_map"], c["frames"]) if "hd_frames_in_map" in c else "-"
        t = c.get("satellite_tiles")
        sat = f"{t['cached']:,}/{t['needed']:,}" if t else "-"
        lines.append(f"  {city:<{width}}  {c['logs']:>6,}  {c['frames']:>9,}  {sd:>8}  {hd:>8}  {sat:>15}")
    missing = [(city, c["missing"]) for city, c in cities.items() if c["missing"]]
    if missing:
        lines.append("missing:")
        for city, m in missing:
            lines.append(f"  {city}: " + ", ".join(f"{n:,} {k}" for k, n in sorted(m.items(), key=lambda kv: -kv[1])))
    else:
        lines.append("missing: nothing")
    return lines
