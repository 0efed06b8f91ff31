"""The ``priorkit`` command line: thin, it only calls the public API.

Every command takes ``-v`` / ``-q``; exit code 0 on success, non-zero with one clear line on failure.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from priorkit.errors import PriorkitError

app = typer.Typer(
    name="priorkit",
    help="Turn driving logs into ego-centric map priors (SD/HD vector maps, satellite imagery, SD rasters) "
    "written as Parquet / MCAP training shards.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

err = Console(stderr=True)
out = Console()

VERBOSE = typer.Option(0, "--verbose", "-v", count=True, help="More log output (-vv for debug).")
QUIET = typer.Option(False, "--quiet", "-q", help="Only errors.")
CONFIG = typer.Argument(..., exists=False, help="The run's TOML config (paths inside are relative to it).")


def _logging(verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True)
    os.environ["PRIORKIT_VERBOSE"] = str(verbose)


def _fail(message: str, code: int = 1) -> None:
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _progress(quiet: bool, what: str) -> Progress:
    return Progress(
        TextColumn(f"[bold]{what}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        console=err,
        disable=quiet or not err.is_terminal,
        transient=False,
    )


def _handles_errors(fn: Callable[..., None]) -> Callable[..., None]:
    """Turn a PriorkitError raised by a command into one red line and exit code 1."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except PriorkitError as exc:
            _fail(str(exc))

    return wrapper


def _load(config_path: Path) -> Any:
    from priorkit.config import load_config

    return load_config(config_path)


@app.command()
@_handles_errors
def extract(
    config: Path = CONFIG,
    out_dir: Path = typer.Option(..., "--out", "-o", help="Output folder for shards and manifest.json."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo every shard (default: skip finished ones)."),
    format: Optional[list[str]] = typer.Option(None, "--format", "-f", help="parquet, mcap or parquet,mcap (overrides [output] format)."),
    workers: int = typer.Option(1, "--workers", "-j", help="Worker processes (0 = one per core)."),
    executor: str = typer.Option("local", "--executor", help="local (this machine) or ray (a Ray cluster; extra `ray`)."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster to join (default: local or $RAY_ADDRESS)."),
    offline: bool = typer.Option(True, "--offline/--online", help="Read fetched data from the cache only (always true: extract never uses the network; run `priorkit fetch` first)."),
    allow_missing: bool = typer.Option(False, "--allow-missing", help="Extract even where the cache lacks tiles or Overpass data (those shards are marked incomplete; a rerun after `priorkit fetch` redoes them)."),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Extract every configured log's priors into shards and a manifest (a rerun skips finished shards)."""
    import time

    from priorkit.config import OutputConfig
    from priorkit.executors import default_workers
    from priorkit.pipeline import extract as run_extract

    _logging(verbose, quiet)
    if not offline:
        _fail("extract never uses the network; run `priorkit fetch CONFIG` to fill the cache, then extract")
    cfg = _load(config)
    if format:
        formats = tuple(f.strip() for item in format for f in item.split(",") if f.strip())
        cfg = cfg.replace(output=OutputConfig(format=formats, frames_per_shard=cfg.output.frames_per_shard))
    if workers < 0:
        _fail(f"--workers must be 0 (one per core) or a positive number, got {workers}")
    n_workers = default_workers() if workers == 0 else workers
    start = time.perf_counter()
    with _progress(quiet, "extract") as bar:
        task = bar.add_task("frames", total=None, rate="")

        def on_progress(done: int, total: int) -> None:
            elapsed = max(time.perf_counter() - start, 1e-9)
            bar.update(task, advance=done, total=total)
            completed = bar.tasks[0].completed
            bar.update(task, rate=f"{completed / elapsed:,.0f} frames/s")

        report = run_extract(
            cfg, out_dir, overwrite=overwrite, workers=n_workers, executor=executor, ray_address=ray_address,
            progress=on_progress, allow_missing=allow_missing,
        )
    elapsed = time.perf_counter() - start
    if not quiet and (report.written or report.skipped or not report.failures):
        from priorkit.shards.manifest import MANIFEST_NAME

        shards_written = len({(e.log_id, e.shard_index) for e in report.written})
        extra = "".join(
            f"; {label} {len(items)}" for label, items in (
                ("re-extracted damaged", report.repaired), ("re-extracted incomplete", report.redone_incomplete),
                ("adopted files", report.adopted),
            ) if items
        )
        out.print(
            f"wrote {shards_written} shard(s) ({len(report.written)} file(s)), {report.frames_written} frames in "
            f"{elapsed:.2f} s; skipped {len(report.skipped)} finished shard(s){extra}; manifest: {out_dir / MANIFEST_NAME}",
            highlight=False,
            soft_wrap=True,
        )
        for prior, counts in report.presence.items():
            total = sum(counts.values())
            absent = ", ".join(f"{n} {reason}" for reason, n in sorted(counts.items(), key=lambda kv: -kv[1]) if reason != "present")
            out.print(escape(f"  {prior}: present in {counts.get('present', 0)} of {total} frames" + (f" (absent: {absent})" if absent else "")),
                      highlight=False, soft_wrap=True)
        if report.incomplete_frames:
            err.print(escape("warning: incomplete until fetched: " + ", ".join(f"{n} frames {k}" for k, n in report.incomplete_frames.items())
                             + "; run `priorkit fetch`, then extract again"), highlight=False, soft_wrap=True)
    if report.failures:
        for f in report.failures[1:]:
            err.print(escape(f"  also failed: {f['what']}: {f['error']}"), highlight=False, soft_wrap=True)
        first = report.failures[0]
        _fail(f"{len(report.failures)} failure(s); first: {first['what']}: {first['error']}")


@app.command()
@_handles_errors
def plan(config: Path = CONFIG, verbose: int = VERBOSE, quiet: bool = QUIET,
         as_json: bool = typer.Option(False, "--json", help="One JSON object per log (JSON lines).")) -> None:
    """Show what extract would do: frames, CRS, bbox, coverage, tiles needed and cached, requests fetch would send."""
    from priorkit.pipeline import plan as run_plan

    _logging(verbose, quiet)
    cfg = _load(config)
    entries = run_plan(cfg)
    if as_json:
        for e in entries:
            typer.echo(json.dumps(e))
        return
    for e in entries:
        if "error" in e:
            err.print(f"[red]log error:[/] {escape(e['error'])}", highlight=False, soft_wrap=True)
            continue
        table = Table(title=f"log {e['log_id']}", show_header=False)
        for key, value in e.items():
            if key == "log_id":
                continue
            table.add_row(key, escape(json.dumps(value) if isinstance(value, (dict, list)) else str(value)))
        out.print(table)
    if any("error" in e for e in entries):
        _fail("some logs cannot be read (see above)")


@app.command()
@_handles_errors
def inspect(out_dir: Path = typer.Argument(..., help="An output folder of `priorkit extract`."),
            as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
            verbose: int = VERBOSE, quiet: bool = QUIET) -> None:
    """Summarise shards: frames, logs, presence per prior with absence reasons, polylines per class, window, CRS."""
    from priorkit.shards.summary import summarize

    _logging(verbose, quiet)
    s = summarize(out_dir)
    if as_json:
        typer.echo(json.dumps(s, indent=1))
        return
    out.print(f"[bold]{s['dir']}[/]: {s['frames']} frames in {s['shards']} shard(s) ({', '.join(s['formats'])}), "
              f"{len(s['logs'])} log(s); schema v{s['schema_version']}, priorkit {s['priorkit_version']}, "
              f"config {s['config_hash'][:12]}", highlight=False)
    t = Table(title="presence per prior")
    t.add_column("prior")
    t.add_column("frames")
    for prior, counts in s["presence"].items():
        t.add_row(prior, ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())))
    out.print(t)
    for key, title in (("sd_polylines_per_class", "SD polylines per class"), ("hd_polylines_per_class", "HD polylines per class"),
                       ("gt_elements_per_class", "ground-truth elements per class")):
        if s[key]:
            out.print(f"{title}: " + ", ".join(f"{k} {v}" for k, v in s[key].items()), highlight=False)
    out.print(f"SD present with no road in the window: {s['sd_frames_with_no_road']} frame(s)", highlight=False)
    out.print(f"splits: {s['splits']}; frame sources: {s['frame_sources']}", highlight=False)
    if s["window"]:
        w = s["window"]
        out.print(f"window: {w['length_m']} m x {w['width_m']} m at {w['resolution_m']} m/px "
                  f"({w['height_px']} x {w['width_px']} px), {w['points_per_polyline']} points per polyline", highlight=False)
    for log_id, crs in s["crs"].items():
        out.print(f"CRS of {log_id}: {crs['name']} ({crs['crs']}, origin {crs['origin_x_m']:.3f}, {crs['origin_y_m']:.3f})",
                  highlight=False)
    for a in s["attribution"]:
        out.print(f"attribution: {a}", highlight=False)
    for f in s["failures"]:
        err.print(f"[yellow]failure recorded:[/] {escape(f['what'] + ': ' + f['error'])}", highlight=False)


@app.command()
@_handles_errors
def render(out_dir: Path = typer.Argument(..., help="An output folder of `priorkit extract`."),
           frame: int = typer.Option(..., "--frame", "-n", help="frame_index of the frame within its log."),
           image: Path = typer.Option(..., "--out", "-o", help="PNG file to write."),
           log_id: Optional[str] = typer.Option(None, "--log", help="The log, where the folder holds several."),
           scale: int = typer.Option(3, "--scale", help="Screen pixels per canvas pixel."),
           verbose: int = VERBOSE, quiet: bool = QUIET) -> None:
    """Draw one frame: SD raster with SD polylines, HD prior and ground truth, satellite; ego at the centre, forward up."""
    import cv2

    from priorkit.config import EgoWindow
    from priorkit.render import render_frame
    from priorkit.shards.summary import find_frame

    _logging(verbose, quiet)
    record, md = find_frame(out_dir, frame, log_id)
    w = md["window"]
    window = EgoWindow(w["length_m"], w["width_m"], w["resolution_m"], w["points_per_polyline"])
    picture = render_frame(record, window, scale=max(1, scale))
    image.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(image), picture[..., ::-1]):
        _fail(f"cannot write {image}; use a .png path in a writable folder")
    if not quiet:
        out.print(f"wrote {image} ({picture.shape[1]} x {picture.shape[0]} px)", highlight=False)


@app.command()
@_handles_errors
def fetch(
    config: Path = CONFIG,
    token: Optional[str] = typer.Option(
        None, "--token", help="Tile provider access token (default: $MAPBOX_ACCESS_TOKEN, preferred: a command-line "
        "argument is visible to other users in the process list). Never stored or logged."
    ),
    refresh_missing: bool = typer.Option(
        False, "--refresh-missing", help="Ask again for tiles the server answered 404 for (the dated .404 markers)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print what was fetched as JSON lines."),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Fill the cache: OSM from the Overpass API and satellite tiles. The only command that uses the network.

    Exit 1 when any tile failed, was rejected (not an image, not the tile size, too large) or was not
    fetched; everything else fetched stays cached.
    """
    import dataclasses

    from priorkit.pipeline import fetch as run_fetch

    _logging(verbose, quiet)
    cfg = _load(config)
    if refresh_missing and cfg.satellite is not None:
        cfg = cfg.replace(satellite=dataclasses.replace(cfg.satellite, refresh_not_found_after_days=0.0))
    token = token or os.environ.get("MAPBOX_ACCESS_TOKEN") or None
    with _progress(quiet, "fetch") as bar:
        tasks: dict[str, Any] = {}

        def on_progress(what: str, done: int, total: int, per_s: float) -> None:
            if what not in tasks:
                tasks[what] = bar.add_task(what, total=total, rate="")
            bar.update(tasks[what], completed=done, total=total, rate=f"{per_s:,.1f} {what}/s")

        class _Waiting(logging.Handler):
            """Shows the fetch engine's long waits (WARNING records with ``priorkit_wait``) on the bar."""

            def emit(self, record: logging.LogRecord) -> None:
                wait = getattr(record, "priorkit_wait", None)
                if wait:
                    if "tiles" not in tasks:
                        tasks["tiles"] = bar.add_task("tiles", total=None, rate="")
                    bar.update(tasks["tiles"], rate=f"waiting for the server ({wait['host']}, {wait['seconds']:.0f} s)")

        waiting = _Waiting()
        logging.getLogger("priorkit.fetch").addHandler(waiting)
        try:
            summary = run_fetch(cfg, token=token, progress=on_progress)
        finally:
            logging.getLogger("priorkit.fetch").removeHandler(waiting)
    for entry in summary.logs:
        if as_json:
            typer.echo(json.dumps(entry))
        elif not quiet:
            parts = [f"log {entry['log_id']}:"]
            if "osm" in entry:
                parts.append(f"OSM {entry['osm']['file']}")
            if "tiles" in entry:
                t = entry["tiles"]
                parts.append(f"tiles: {t['done']} fetched, {t['cached_before']} already cached, "
                             f"{t['not_found']} without coverage, {len(t['failed'])} failed"
                             + (f" ({t['rejected']} rejected)" if t.get("rejected") else ""))
            out.print(" ".join(parts) if len(parts) > 1 else parts[0] + " nothing to fetch", highlight=False, soft_wrap=True)
    if summary.failures:
        first = summary.failures[0]
        _fail(f"{len(summary.failures)} failure(s); first: {first['what']}: {first['error']}")
    unfinished = [e for e in summary.logs if e.get("tiles") and (e["tiles"]["failed"] or e["tiles"]["cancelled"])]
    if unfinished:  # whatever the orchestration reports: a rejected or failed tile is never exit 0
        t = unfinished[0]["tiles"]
        _fail(f"tiles of log {unfinished[0]['log_id']}: {len(t['failed'])} failed, {t['cancelled']} not fetched; "
              "rerun `priorkit fetch` to retry them")


@app.command()
@_handles_errors
def validate(
    out_dir: Path = typer.Argument(..., help="An output folder of `priorkit extract`."),
    quick: bool = typer.Option(False, "--quick", help="Check presence, size and sha256 only (no decoding)."),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Check every shard against the manifest (sha256, frame counts) and the schema; non-zero on any problem."""
    from priorkit.shards.validate import validate_dir

    _logging(verbose, quiet)
    report = validate_dir(out_dir, deep=not quick)
    for problem in report.problems:
        err.print(str(problem), highlight=False, soft_wrap=True, markup=False)
    if not report.ok:
        _fail(report.summary())
    if not quiet:
        out.print(report.summary(), highlight=False)


@app.command()
@_handles_errors
def align(
    config: Path = CONFIG,
    as_json: bool = typer.Option(False, "--json", help="One JSON object per log."),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Estimate the rigid offset between the OSM roads and the HD map of every log, with uncertainty and residual."""
    from priorkit.pipeline import align as run_align

    _logging(verbose, quiet)
    results = run_align(_load(config))
    for r in results:
        if as_json:
            typer.echo(json.dumps(r))
        elif "error" in r:
            err.print(f"log {r.get('log_id', '?')}: {r['error']}", highlight=False, markup=False)
        else:
            out.print(
                f"log {r['log_id']}: OSM = HD moved by {_pm(r, 'dx_m', 'm')}, {_pm(r, 'dy_m', 'm')}, "
                f"{_pm(r, 'dtheta_deg', 'deg', 3)}; residual RMS {r['residual_before_rms_m']:.2f} m -> "
                f"{r['residual_rms_m']:.2f} m over {r['matched']} of {r['samples']} samples",
                highlight=False,
                markup=False,
            )
            if "corrections_entry" in r:
                ((loc, corr),) = r["corrections_entry"].items()
                out.print(
                    f"  [hd] corrections entry: {loc} = [{corr[0]:.3f}, {corr[1]:.3f}, {corr[2]:.6f}]",
                    highlight=False,
                    markup=False,
                )
    if any("error" in r for r in results):
        _fail("the offset could not be estimated for some logs (see above)")


@app.command("eval")
@_handles_errors
def eval_(
    predictions: Path = typer.Argument(..., help="Predictions Parquet: log_id, timestamp_ns, pred_points, pred_class, pred_score [, subset]."),
    shard_dir: Path = typer.Argument(..., help="The output folder of `priorkit extract` holding the ground truth."),
    by_subset: bool = typer.Option(False, "--by-subset", help="Also score each presence subset (the paper's powerset table)."),
    planning: bool = typer.Option(False, "--planning", help="Planning L2 at 1/2/3 s against the shards' ego_future."),
    split: Optional[str] = typer.Option(None, "--split", help="Score only the frames of this split (train, val, ...)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as one JSON object."),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Score predicted map elements with MapTR's Chamfer-distance AP (0.5 / 1.0 / 1.5 m) per class, and mAP."""
    from priorkit.eval import evaluate_files, format_result, format_subset_table

    _logging(verbose, quiet)
    result = evaluate_files(predictions, shard_dir, by_subset=by_subset, split=split, planning=planning)
    if as_json:
        typer.echo(json.dumps(result))
        return
    typer.echo(format_result(result))
    if by_subset:
        typer.echo("\nAP per presence subset (%, mean over 0.5 / 1.0 / 1.5 m):")
        typer.echo(format_subset_table(result))


def _pm(r: dict[str, Any], key: str, unit: str, digits: int = 2) -> str:
    """``key value ± sigma unit``, or ``key unconstrained`` where the roads do not fix that axis."""
    value, sigma = r.get(key), r.get(f"sigma_{key}")
    if value is None:
        return f"{key} unconstrained"
    spread = f" ± {sigma:.{digits}f}" if sigma is not None else ""
    return f"{key} {value:+.{digits}f}{spread} {unit}"


def main() -> None:
    """Console-script entry point: one line on stderr and exit 1 for any PriorkitError."""
    try:
        app()
    except PriorkitError as exc:
        err.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except KeyboardInterrupt:
        err.print("interrupted; finished shards are kept, rerun to finish the rest", highlight=False)
        sys.exit(130)
    except Exception as exc:  # pragma: no cover - a bug: say so in one line, details with -vv
        if os.environ.get("PRIORKIT_VERBOSE", "0") not in ("", "0", "1"):
            traceback.print_exc()
        err.print(f"[bold red]internal error:[/] {escape(f'{type(exc).__name__}: {exc}')} (rerun with -vv for the traceback)",
                  highlight=False, soft_wrap=True)
        sys.exit(2)


if __name__ == "__main__":  # pragma: no cover
    main()
