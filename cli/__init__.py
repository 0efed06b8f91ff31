"""The ``priorkit`` command line: thin, it only calls the public API.

Exit codes, the same in every command:

- 0: success;
- 1: a data, config or path problem (a missing or unparsable config, an unreadable log, ``--out`` under a
  file, a damaged shard): one line on stderr that names the file, frame or URL and says what to do;
- 2: a usage error (an unknown flag, a bad option value), from the command-line parser;
- 3: an internal error (a bug): one line, the traceback with ``-vv``;
- 130: interrupted (Ctrl-C); finished shards are kept.

Every command that reports something takes ``--json``: then stdout holds JSON only (one object, or JSON
lines: one object per log), and logs, progress and errors go to stderr, as they always do.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text
from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption

import priorkit
from priorkit.errors import PriorkitError

EXIT_OK, EXIT_DATA, EXIT_USAGE, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
#: How many failures a command lists one per line before it only counts the rest.
MAX_LISTED_FAILURES = 20

#: click's exception base (typer vendors click in recent versions, so it is found through typer's own).
_CLICK_EXCEPTION = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def _tidy_params(params: Iterable[Any]) -> None:
    """Help shown as written, never as rich markup (``[output]`` stays ``[output]``); no type metavar on
    flags (``--json``, ``-v``), whose values are not typed on the command line."""
    for p in params:
        if getattr(p, "help", None):
            p.help = escape(p.help)
        if isinstance(p, TyperOption) and (p.is_flag or p.count):
            p.metavar = ""


class _TidyHelp:
    """Escaped help (rich markup shown as written) and no metavar on ``--help``, for commands and groups."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.help:
            self.help = escape(self.help)
        if getattr(self, "short_help", None):
            self.short_help = escape(self.short_help)
        _tidy_params(self.params)

    def get_help_option(self, ctx: Any) -> Any:
        option = super().get_help_option(ctx)
        if option is not None:
            option.metavar = ""
        return option


class _Command(_TidyHelp, TyperCommand):
    """A priorkit command: escaped help, honest metavars, ``CONFIG`` rather than ``{config}`` in usage."""

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for p in self.get_params(ctx):
            if isinstance(p, TyperArgument):
                name = p.metavar or p.name.upper()
                pieces.append(name if p.required else f"[{name}]")
        return pieces


class _Group(_TidyHelp, TyperGroup):
    """The ``priorkit`` group: escaped help, no metavar on ``--help`` / ``--version``."""


app = typer.Typer(
    name="priorkit",
    cls=_Group,
    help="Turn driving logs into ego-centric map priors (SD/HD vector maps, satellite imagery, SD rasters) "
    "written as Parquet / MCAP training shards. Exit codes: 0 ok, 1 a data, config or path problem, 2 a usage "
    "error, 3 an internal error.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _console(stderr: bool) -> Console:
    """A console that never wraps a line at the terminal's width (piped: no width at all)."""
    probe = Console(stderr=stderr)
    return Console(stderr=stderr, soft_wrap=True, highlight=False, width=None if probe.is_terminal else 100_000)


err = _console(stderr=True)
out = _console(stderr=False)

VERBOSE = typer.Option(0, "--verbose", "-v", count=True, help="More log output on stderr (-vv for debug).")
QUIET = typer.Option(False, "--quiet", "-q", help="Only errors: no logs, progress or closing summary (a command's report, like inspect's or --json's, still prints).")
CONFIG = typer.Argument(..., metavar="CONFIG", help="The run's TOML config (paths inside are relative to it).")
class uri(str):
    """A local path or a URI (``s3://bucket/prefix``), kept a string (a Path would fold ``//``)."""


def path_or_uri(value: str) -> str:
    return str(value)


OUT_DIR = typer.Argument(..., metavar="DIR", parser=path_or_uri, help="An output folder of `priorkit extract` (a path or a URI such as s3://bucket/prefix).")


def _in_folder(folder: str, name: str) -> str:
    """``folder/name`` for a path or a URI (redacted: no credential is ever printed)."""
    from priorkit.storage import is_uri, redact_uri

    return f"{redact_uri(folder).rstrip('/')}/{name}" if is_uri(folder) else str(Path(folder) / name)


def redact_uri(text: str) -> str:
    from priorkit.storage import redact_uri as _redact

    return _redact(text)


def _json_option(what: str) -> Any:
    return typer.Option(False, "--json", help=f"JSON only on stdout: {what}. Logs and errors stay on stderr.")


def _logging(verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True, stream=sys.stderr)
    os.environ["PRIORKIT_VERBOSE"] = str(verbose)


def _error_line(message: str, label: str = "error") -> None:
    """One line on stderr: ``error: message`` (never wrapped, markup in the message shown as is)."""
    err.print(Text.assemble((f"{label}: ", "bold red"), message))


def _fail(message: str, code: int = EXIT_DATA) -> None:
    _error_line(message)
    raise typer.Exit(code)


def _failure_lines(failures: list[dict[str, str]], where: str = "") -> None:
    """One ``error:`` line per failure, first first; past :data:`MAX_LISTED_FAILURES` only a count.

    A log that cannot be read says so in its own words (they name the path), the same in every command.
    """
    for f in failures[:MAX_LISTED_FAILURES]:
        what = f.get("what", "")
        _error_line(f["error"] if what in ("", "log") else f"{what}: {f['error']}")
    if len(failures) > MAX_LISTED_FAILURES:
        _error_line(f"... and {len(failures) - MAX_LISTED_FAILURES} more failure(s){where}")


def _echo_json(value: Any) -> None:
    typer.echo(json.dumps(value, default=str))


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
    """The exit codes of every command: a PriorkitError is one line and 1, anything unexpected one line and
    3 (the traceback with -vv), Ctrl-C 130; the parser's usage errors keep their 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, _CLICK_EXCEPTION):
            raise
        except PriorkitError as exc:
            _fail(str(exc))
        except KeyboardInterrupt:
            _error_line("interrupted; finished shards are kept, rerun to finish the rest")
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except BrokenPipeError:
            # The reader of stdout left (`priorkit plan --json | head -1`): it has what it wanted.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            raise typer.Exit(EXIT_OK) from None
        except Exception as exc:
            _internal_error(exc)
            raise typer.Exit(EXIT_INTERNAL) from None

    return wrapper


def _internal_error(exc: BaseException) -> None:
    if os.environ.get("PRIORKIT_VERBOSE", "0") not in ("", "0", "1"):
        traceback.print_exception(exc)
    _error_line(f"{type(exc).__name__}: {exc} (a bug in priorkit; rerun with -vv for the traceback and report it)",
                label="internal error")


def _load(config_path: Path) -> Any:
    from priorkit.config import load_config

    return load_config(config_path)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"priorkit {priorkit.__version__}")
        raise typer.Exit(EXIT_OK)


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print priorkit's version and exit."),
) -> None:
    pass


def _formats(values: Optional[list[str]]) -> Optional[list[str]]:
    if not values:
        return values
    formats = [f.strip().lower() for item in values for f in item.split(",") if f.strip()]
    bad = sorted(set(formats) - {"parquet", "mcap"})
    if bad or not formats:
        raise typer.BadParameter(f"{', '.join(bad) or 'nothing'}: give parquet, mcap or parquet,mcap")
    return list(dict.fromkeys(formats))


def _executor(value: str) -> str:
    if value not in ("local", "ray"):
        raise typer.BadParameter(f"{value!r}: give local or ray")
    return value


@app.command(cls=_Command)
@_handles_errors
def extract(
    config: Path = CONFIG,
    out_dir: Optional[uri] = typer.Option(None, "--out", "-o", metavar="DIR", parser=path_or_uri, help="Output folder (created if missing), or a URI: s3://bucket/prefix (default: [output] dir)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo every shard (default: skip finished ones)."),
    format: Optional[list[str]] = typer.Option(
        None, "--format", "-f", metavar="FORMATS", callback=_formats,
        help="parquet, mcap or parquet,mcap (overrides [output] format; a finished shard gets the missing "
        "format's file converted from the one it has, without extracting it again).",
    ),
    workers: int = typer.Option(1, "--workers", "-j", min=0, metavar="N", help="Worker processes (0 = one per core)."),
    executor: str = typer.Option("local", "--executor", metavar="local|ray", callback=_executor,
                                 help="local (this machine) or ray (a Ray cluster; extra `ray`)."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", metavar="ADDRESS", help="Ray cluster to join (default: local or $RAY_ADDRESS)."),
    allow_missing: bool = typer.Option(False, "--allow-missing", help="Extract even where the cache lacks tiles or Overpass data (those shards are marked incomplete; a rerun after `priorkit fetch` redoes them)."),
    as_json: bool = _json_option("the run's report as one object"),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Extract every configured log's priors into shards and a manifest (a rerun skips finished shards).

    Extract never uses the network: tiles and Overpass data come from the cache that `priorkit fetch` fills.
    """
    import time

    from priorkit.config import OutputConfig
    from priorkit.executors import default_workers
    from priorkit.pipeline import extract as run_extract
    from priorkit.shards.manifest import MANIFEST_NAME

    _logging(verbose, quiet)
    cfg = _load(config)
    if format:
        cfg = cfg.replace(output=OutputConfig(format=tuple(format), frames_per_shard=cfg.output.frames_per_shard, dir=cfg.output.dir))
    if out_dir is None:
        if cfg.output.dir is None:
            raise typer.BadParameter("give the folder or URI to write the shards to (or [output] dir in the config)",
                                     param_hint="'--out' / '-o'")
        out_dir = cfg.output.dir
    n_workers = default_workers() if workers == 0 else workers
    from priorkit.pipeline.progress import RunProgress, city_summary_lines

    start = time.perf_counter()
    with RunProgress(err, enabled=not (quiet or as_json)) as run_progress:  # one bar: logs, frames, frames/s, ETA
        report = run_extract(
            cfg, out_dir, overwrite=overwrite, workers=n_workers, executor=executor, ray_address=ray_address,
            progress=run_progress, allow_missing=allow_missing,
        )
    cities = run_progress.city_summary()
    elapsed = time.perf_counter() - start
    written = sorted({(e.log_id, e.shard_index) for e in report.written})
    converted = sorted({(e.log_id, e.shard_index) for e in report.converted})
    adopted = sorted({name.rsplit("/", 1)[-1].rsplit(".", 1)[0] for name in report.adopted})
    if as_json:
        _echo_json({
            "out_dir": redact_uri(out_dir),
            "manifest": _in_folder(out_dir, MANIFEST_NAME),
            "ok": report.ok,
            "elapsed_s": round(elapsed, 3),
            "frames_written": report.frames_written,
            "shards_written": len(written),
            "files_written": [e.name for e in report.written],
            "shards_skipped": report.skipped,
            "shards_repaired": report.repaired,
            "shards_redone_incomplete": report.redone_incomplete,
            "shards_adopted": adopted,
            "files_converted": [e.name for e in report.converted],
            "presence": report.presence,
            "incomplete_frames": report.incomplete_frames,
            "missing_fetch": report.missing_fetch,
            "failures": report.failures,
            "cities": cities,
        })
    elif not quiet and (report.written or report.skipped or report.converted or not report.failures):
        extra = "".join(
            f"; {label} {n}" for label, n in (
                ("re-extracted damaged", len(report.repaired)),
                ("re-extracted incomplete", len(report.redone_incomplete)),
                ("adopted unlisted", len(adopted)),
            ) if n
        )
        if converted:
            added = "/".join(sorted({e.format for e in report.converted}))
            extra += f"; added {added} to {len(converted)} finished shard(s) ({len(report.converted)} file(s))"
        out.print(
            f"wrote {len(written)} shard(s) ({len(report.written)} file(s)), {report.frames_written} frames in "
            f"{elapsed:.2f} s; skipped {len(report.skipped)} finished shard(s){extra}; manifest: {_in_folder(out_dir, MANIFEST_NAME)}"
        )
        for prior, counts in report.presence.items():
            total = sum(counts.values())
            absent = ", ".join(f"{n} {reason}" for reason, n in sorted(counts.items(), key=lambda kv: -kv[1]) if reason != "present")
            out.print(f"  {prior}: present in {counts.get('present', 0)} of {total} frames" + (f" (absent: {absent})" if absent else ""))
        if cities:
            out.print("per city (shards written now; frames with each prior present):")
            for line in city_summary_lines(cities):
                out.print(Text(line))
    if report.incomplete_frames and not quiet:
        err.print("warning: incomplete until fetched: " + ", ".join(f"{n} frames {k}" for k, n in report.incomplete_frames.items())
                  + "; run `priorkit fetch`, then extract again")
    if report.failures:
        _failure_lines(report.failures, f" (all in {_in_folder(out_dir, MANIFEST_NAME)})")
        raise typer.Exit(EXIT_DATA)


def _n(value: Any) -> str:
    return f"{value:,}" if isinstance(value, int) and not isinstance(value, bool) else str(value)


def _counts(d: dict[str, Any]) -> str:
    """``{"train": 1542, "val": 560}`` as ``train 1,542, val 560``."""
    return ", ".join(f"{k} {_n(v)}" for k, v in d.items()) if d else "none"


def _words(value: Any) -> str:
    """Any JSON-able value as words: dicts as ``key value`` pairs (nested ones in parentheses), lists joined."""
    if isinstance(value, dict):
        return ", ".join(f"{k.replace('_', ' ')} " + (f"({_words(v)})" if isinstance(v, dict) else _words(v)) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return ", ".join(_words(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return _n(value)


def _crs_words(crs: dict[str, Any]) -> str:
    rot = crs.get("rotation_rad") or 0.0
    return (f"{crs.get('name')} ({crs.get('crs')}, origin {crs.get('origin_x_m', 0.0):.3f}, {crs.get('origin_y_m', 0.0):.3f} m"
            + (f", rotated {rot:.6f} rad" if rot else "") + ")")


def _plan_rows(e: dict[str, Any]) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    rate = e.get("rate_hz")
    kind = {"log": "of the log", "lanes": "along the map's lanes"}.get(e["frame_source"], f"({e['frame_source']})")
    rows.append(("frames", f"{_n(e['frames'])} frames {kind}" + (f" at {rate:g} Hz" if rate else (", one per row" if e["frame_source"] == "log" else ""))
                 + f" ({e['source']}), in {_n(e['shards'])} shard(s)"))
    rows.append(("CRS", _crs_words(e["crs"])))
    if e.get("bbox_lonlat"):
        w, s, east, n = e["bbox_lonlat"]
        rows.append(("area", f"lon {w:.5f} to {east:.5f}, lat {s:.5f} to {n:.5f} (windows included)"))
    if "splits" in e:
        rows.append(("splits", _counts(e["splits"])))
    if "area_split" in e:
        a = e["area_split"]
        rows.append(("area split", f"train {_n(a['train'])}, val {_n(a['val'])}, test {_n(a['test'])} of {_n(a['total'])} "
                     f"poses clear of the map's crop cuts ({_n(a['dropped'])} dropped in the buffer between the areas; "
                     f"{_n(a.get('at_crop_cut', 0))} poses at a crop cut not sampled)"))
        rows.append(("split rule", f"{a['tile_m']:g} m tiles, val fraction {a['val_fraction']:g}, seed {a['seed']}, "
                     f"buffer {a['buffer_m']:.1f} m, one split over {a.get('split_over_maps', 1)} map(s)"))
    sd = e.get("sd")
    if sd is not None:
        parts = []
        if "overpass" in sd:
            parts.append(f"Overpass {sd['overpass']}, " + ("cached" if sd.get("cached") else "not fetched yet (run `priorkit fetch`)"))
        if "osm" in sd:
            parts.append(f"{sd['osm']}: {_n(sd['ways'])} road ways; {_n(sd['frames_in_coverage'])} of {_n(e['frames'])} frames in coverage")
        if "reason" in sd:
            parts.append(f"absent: {sd['reason']}")
        rows.append(("SD", "; ".join(parts)))
    hd = e.get("hd")
    if hd is not None:
        if "reason" in hd:
            rows.append(("HD", f"absent: {hd['reason']}"))
        else:
            known = {"dataset", "map", "file", "crs", "elements", "attribution", "frames_in_map"}
            rest = {k: v for k, v in hd.items() if k not in known}
            rows.append(("HD", f"{hd.get('file') or hd.get('map')} ({hd.get('dataset')}, {hd.get('crs')}): "
                         f"{_n(hd.get('frames_in_map', 0))} of {_n(e['frames'])} frames in the map"))
            if hd.get("elements"):
                rows.append(("HD elements", _counts(hd["elements"])))
            if rest:
                rows.append(("HD map", _words(rest)))
    sat = e.get("satellite")
    if sat is not None:
        if "reason" in sat:
            rows.append(("satellite", f"absent: {sat['reason']}"))
        else:
            zooms = ", ".join(str(z) for z in sat.get("zooms", []))
            rows.append(("satellite", f"{sat['source']} ({sat['provider']}, {sat['tile_size_px']} px tiles, zoom {zooms}): "
                         f"{_n(sat['tiles_needed'])} tiles needed, {_n(sat['tiles_cached'])} cached, "
                         f"{_n(sat['tiles_missing'])} missing, {_n(sat['tiles_no_coverage'])} without coverage; "
                         f"{_n(sat['frames_outside'])} frames outside the source"))
            if sat.get("requests"):
                rows.append(("fetch would send", f"{_n(sat['requests'])} request(s), e.g. {sat['request_examples'][0]}"))
    return rows


#: ``plan`` lists every log in full up to this many logs, then summarises per city (``--per-log`` / ``--summary``).
PLAN_PER_LOG_MAX = 10


def _print_key_values(title: str, rows: list[tuple[str, str]]) -> None:
    """A title, then one ``key  value`` line per row, keys aligned (no trailing blanks, never wrapped)."""
    out.print(Text(title, style="bold"))
    width = max((len(k) for k, _ in rows), default=0)
    for key, value in rows:
        out.print(Text(f"  {key:<{width}}  {value}"))


@app.command(cls=_Command)
@_handles_errors
def plan(config: Path = CONFIG, as_json: bool = _json_option("one object per log (JSON lines); with --summary one object"),
         summary: Optional[bool] = typer.Option(
             None, "--summary/--per-log",
             help=f"Per city (logs, frames, coverage, what is missing) or every log in full (default: per log up to "
                  f"{PLAN_PER_LOG_MAX} logs, then the summary; --json: per log)."),
         verbose: int = VERBOSE, quiet: bool = QUIET) -> None:
    """Show what extract would do: frames, CRS, area, coverage, tiles needed and cached, requests fetch would send."""
    from priorkit.pipeline import plan as run_plan
    from priorkit.pipeline.progress import plan_summary, plan_summary_lines

    _logging(verbose, quiet)
    entries = run_plan(_load(config))
    n_logs = sum(1 for e in entries if "log_id" in e)
    by_city = summary if summary is not None else (False if as_json else n_logs > PLAN_PER_LOG_MAX)
    if by_city:
        digest = plan_summary(entries)
        if as_json:
            _echo_json(digest)
        else:
            for line in plan_summary_lines(digest):
                out.print(Text(line))
    for e in entries if not by_city else ():
        if as_json:
            _echo_json(e)
        elif "log_id" in e:
            _print_key_values(f"log {e['log_id']}", _plan_rows(e))
    failures = [{"what": f"log {e['log_id']}" if "log_id" in e else "log", "error": e["error"]} for e in entries if "error" in e]
    if failures:
        _failure_lines(failures)
        raise typer.Exit(EXIT_DATA)


@app.command(cls=_Command)
@_handles_errors
def inspect(out_dir: uri = OUT_DIR, as_json: bool = _json_option("the summary as one object"),
            card: bool = typer.Option(False, "--card", help="Print the folder's dataset card (__priorkit__/dataset_card.md; "
                                      "rendered from the shards where the folder has none)."),
            verbose: int = VERBOSE, quiet: bool = QUIET) -> None:
    """Summarise shards: frames, logs, presence per prior with absence reasons, polylines per class, window, CRS."""
    from priorkit.shards.summary import summarize

    _logging(verbose, quiet)
    if card:
        from priorkit.shards.card import CARD_NAME, render_card

        from priorkit.shards.summary import _folder

        folder = _folder(out_dir)  # a path or a URI, also where its manifest file was given
        text = folder.read_bytes(CARD_NAME).decode("utf-8") if folder.is_file(CARD_NAME) else render_card(folder)
        typer.echo(text, nl=False)
        return
    s = summarize(out_dir)
    if as_json:
        typer.echo(json.dumps(s, indent=1))
        return
    n_logs = len(s["logs"])
    out.print(Text.assemble(
        (s["dir"], "bold"),
        f": {_n(s['frames'])} frames of {n_logs} log(s) in {s['shards']} shard(s) ({', '.join(s['formats'])}); "
        f"schema v{s['schema_version']}, priorkit {s['priorkit_version']}, config {s['config_hash'][:12]}",
    ))
    if n_logs > 1:
        out.print("logs: " + _counts(dict(list(s["logs"].items())[:10])) + (f" and {n_logs - 10} more" if n_logs > 10 else ""))
    t = Table(title="presence per prior (frames)", title_justify="left", title_style="bold")
    t.add_column("prior")
    t.add_column("present", justify="right")
    t.add_column("absent", justify="right")
    t.add_column("why absent")
    for prior, counts in s["presence"].items():
        present = counts.get("present", 0)
        absent = {k.removeprefix("absent: "): v for k, v in counts.items() if k != "present"}
        t.add_row(prior, _n(present), _n(sum(absent.values())),
                  Text(", ".join(f"{reason} ({_n(n)})" for reason, n in sorted(absent.items(), key=lambda kv: -kv[1]))))
    out.print(t)
    for key, title in (("sd_polylines_per_class", "SD polylines per class"), ("hd_polylines_per_class", "HD polylines per class"),
                       ("gt_elements_per_class", "ground-truth elements per class")):
        if s[key]:
            out.print(f"{title}: {_counts(s[key])}")
    out.print(f"SD present with no road in the window: {_n(s['sd_frames_with_no_road'])} frame(s)")
    if s.get("ego_state"):  # schema 1.1: ego future, velocity, acceleration, yaw rate, command
        out.print(f"ego state: {_counts(s['ego_state'])}")
    splits = {("no split" if k == "none" else k): v for k, v in s["splits"].items()}
    out.print(f"splits: {_counts(splits)}; frame sources: {_counts(s['frame_sources'])}")
    if s["window"]:
        w = s["window"]
        out.print(f"window: {w['length_m']:g} m x {w['width_m']:g} m at {w['resolution_m']:g} m/px "
                  f"({w['height_px']} x {w['width_px']} px), {w['points_per_polyline']} points per polyline")
    for log_id, crs in s["crs"].items():
        out.print(f"CRS of {log_id}: {_crs_words(crs)}")
    for a in s["attribution"]:
        out.print(f"attribution: {a}")
    for f in s["failures"]:
        err.print(Text.assemble(("failure recorded: ", "yellow"), f"{f.get('what', '?')}: {f.get('error', '?')}"))


def _png_path(value: Path) -> Path:
    if value.suffix.lower() != ".png":
        raise typer.BadParameter(f"{value}: give a .png file name")
    return value


@app.command(cls=_Command)
@_handles_errors
def render(out_dir: uri = OUT_DIR,
           frame: int = typer.Option(..., "--frame", "-n", metavar="N", help="frame_index of the frame within its log."),
           image: Path = typer.Option(..., "--out", "-o", metavar="FILE.png", callback=_png_path, help="PNG file to write (its folder is created)."),
           log_id: Optional[str] = typer.Option(None, "--log", metavar="LOG_ID", help="The log, where the folder holds several."),
           scale: int = typer.Option(3, "--scale", min=1, max=16, metavar="N", help="Screen pixels per canvas pixel, 1 to 16."),
           as_json: bool = _json_option("what was written as one object"),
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
    picture = render_frame(record, window, scale=scale)
    if image.is_dir():
        _fail(f"--out {image} is a folder; pass a .png file name")
    try:
        image.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        _fail(f"--out {image}: {image.parent} lies under a file, not a folder; pass a .png path in a folder")
    except OSError as exc:
        _fail(f"--out {image}: cannot create {image.parent} ({exc.strerror}); pass a .png path in a folder you can write")
    if not cv2.imwrite(str(image), picture[..., ::-1]):
        _fail(f"cannot write {image}; pass a .png path in a folder you can write")
    if as_json:
        _echo_json({"image": str(image), "width_px": picture.shape[1], "height_px": picture.shape[0],
                    "log_id": record.log_id, "frame_index": record.frame_index, "scale": scale})
    elif not quiet:
        out.print(f"wrote {image} ({picture.shape[1]} x {picture.shape[0]} px)")


def _fetch_words(entry: dict[str, Any]) -> str:
    parts = []
    osm = entry.get("osm")
    if osm is not None:
        parts.append(f"OSM from {osm['endpoint']} -> {osm['file']}" if "endpoint" in osm else f"OSM {osm['file']} (local file, nothing to fetch)")
    t = entry.get("tiles")
    if t is not None:
        parts.append(f"tiles: {_n(t['done'])} fetched, {_n(t['cached_before'])} already cached, {_n(t['not_found'])} without "
                     f"coverage, {_n(len(t['failed']))} failed" + (f" ({t['rejected']} rejected)" if t.get("rejected") else ""))
    elif "satellite" in entry:
        parts.append(f"satellite {entry['satellite']['reason']}")
    return f"log {entry['log_id']}: " + ("; ".join(parts) if parts else "nothing to fetch")


@app.command(cls=_Command)
@_handles_errors
def fetch(
    config: Path = CONFIG,
    token: Optional[str] = typer.Option(
        None, "--token", metavar="TOKEN", help="Tile provider access token (default: $MAPBOX_ACCESS_TOKEN, preferred: a command-line "
        "argument is visible to other users in the process list). Never stored or logged."
    ),
    refresh_missing: bool = typer.Option(
        False, "--refresh-missing", help="Ask again for tiles the server answered 404 for (the dated .404 markers)."
    ),
    as_json: bool = _json_option("one object per log (JSON lines), then one per failure"),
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
    with _progress(quiet or as_json, "fetch") as bar:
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
            _echo_json(entry)
        elif not quiet:
            out.print(_fetch_words(entry))
    if as_json:
        for f in summary.failures:
            _echo_json(f)
    failures = list(summary.failures)
    unfinished = [e for e in summary.logs if e.get("tiles") and (e["tiles"]["failed"] or e["tiles"]["cancelled"])]
    if not failures and unfinished:  # whatever the orchestration reports: a rejected or failed tile is never exit 0
        t = unfinished[0]["tiles"]
        failures.append({"what": f"tiles of log {unfinished[0]['log_id']}",
                         "error": f"{len(t['failed'])} failed, {t['cancelled']} not fetched; rerun `priorkit fetch` to retry them"})
    if failures:
        _failure_lines(failures)
        raise typer.Exit(EXIT_DATA)


@app.command(cls=_Command)
@_handles_errors
def validate(
    out_dir: uri = OUT_DIR,
    quick: bool = typer.Option(False, "--quick", help="Check presence, size and sha256 only (no decoding)."),
    as_json: bool = _json_option("the report as one object"),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Check every shard against the manifest (sha256, frame counts) and the schema; exit 1 on any problem."""
    from priorkit.shards.validate import validate_dir

    _logging(verbose, quiet)
    report = validate_dir(out_dir, deep=not quick)
    if not report.shards_checked and len(report.problems) == 1 and not as_json:  # no folder, no manifest: one line
        problem = report.problems[0]
        _fail(problem.message if problem.path in problem.message else f"{problem.path}: {problem.message}")
    if as_json:
        _echo_json(report.to_json())
    else:
        for problem in report.problems:
            err.print(str(problem), markup=False)
    if not report.ok:
        _fail(report.summary())
    if not quiet and not as_json:
        out.print(report.summary())


@app.command(cls=_Command)
@_handles_errors
def align(
    config: Path = CONFIG,
    as_json: bool = _json_option("one object per log (JSON lines)"),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Estimate the rigid offset between the OSM roads and the HD map of every log, with uncertainty and residual."""
    from priorkit.pipeline import align as run_align

    _logging(verbose, quiet)
    results = run_align(_load(config))
    for r in results:
        if as_json:
            _echo_json(r)
        elif "error" not in r:
            out.print(
                f"log {r['log_id']}: OSM = HD moved by {_pm(r, 'dx_m', 'm')}, {_pm(r, 'dy_m', 'm')}, "
                f"{_pm(r, 'dtheta_deg', 'deg', 3)}; residual RMS {r['residual_before_rms_m']:.2f} m -> "
                f"{r['residual_rms_m']:.2f} m over {r['matched']} of {r['samples']} samples",
                markup=False,
            )
            if "corrections_entry" in r:
                ((loc, corr),) = r["corrections_entry"].items()
                out.print(f"  [hd] corrections entry: {loc} = [{corr[0]:.3f}, {corr[1]:.3f}, {corr[2]:.6f}]", markup=False)
    failures = [{"what": f"log {r['log_id']}" if "log_id" in r else "log", "error": r["error"]} for r in results if "error" in r]
    if failures:
        _failure_lines(failures)
        raise typer.Exit(EXIT_DATA)


@app.command("eval", cls=_Command)
@_handles_errors
def eval_(
    predictions: Path = typer.Argument(..., metavar="PREDICTIONS", help="Predictions Parquet: log_id, timestamp_ns, pred_points, pred_class, pred_score [, subset]."),
    shard_dir: Path = typer.Argument(..., metavar="DIR", help="The output folder of `priorkit extract` holding the ground truth."),
    by_subset: bool = typer.Option(False, "--by-subset", help="Also score each presence subset (the paper's powerset table)."),
    planning: bool = typer.Option(False, "--planning", help="Also planning L2 at 1/2/3 s of the file's pred_ego_future against the shards' ego_future."),
    split: Optional[str] = typer.Option(None, "--split", metavar="SPLIT", help="Score only the frames of this split (train, val, ...)."),
    as_json: bool = _json_option("the result as one object"),
    verbose: int = VERBOSE,
    quiet: bool = QUIET,
) -> None:
    """Score predicted map elements with MapTR's Chamfer-distance AP (0.5 / 1.0 / 1.5 m) per class, and mAP."""
    from priorkit.eval import evaluate_files, format_planning, format_result, format_subset_table

    _logging(verbose, quiet)
    result = evaluate_files(predictions, shard_dir, by_subset=by_subset, split=split, planning=planning)
    if as_json:
        typer.echo(json.dumps(result))
        return
    if "AP" not in result:  # a planning-only predictions file
        typer.echo(format_planning(result["planning"]))
        return
    typer.echo(format_result(result))
    if planning:
        typer.echo("\n" + format_planning(result["planning"]))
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
    """Console-script entry point; the exit codes are those of the module docstring.

    Each command turns its own errors into one line and its exit code; this catches what escapes them
    (an error while the command line itself is set up).
    """
    try:
        app()
    except PriorkitError as exc:
        _error_line(str(exc))
        sys.exit(EXIT_DATA)
    except KeyboardInterrupt:
        _error_line("interrupted; finished shards are kept, rerun to finish the rest")
        sys.exit(EXIT_INTERRUPTED)
    except Exception as exc:  # pragma: no cover - a bug: say so in one line, details with -vv
        _internal_error(exc)
        sys.exit(EXIT_INTERNAL)


if __name__ == "__main__":  # pragma: no cover
    main()
