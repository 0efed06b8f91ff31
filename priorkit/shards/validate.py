"""``priorkit validate DIR``: every shard of an output folder against its manifest and the schema.

For each shard the manifest lists: the file exists, has the recorded size and sha256, opens as its
format, carries priorkit metadata of a readable schema version for the manifest's log, has every column
of schema v1 with its type, decodes completely (every Parquet page, every MCAP chunk with its CRC), and
holds the recorded frame count and frame range. Files in the folder that the manifest does not list are
foreign (or leftovers of a killed run). Extraction failures recorded in the manifest are problems too.

Each :class:`Problem` names the file and says what to do; :attr:`ValidationReport.ok` is true only when
there is none.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from priorkit.errors import PriorkitError, SchemaError
from priorkit.shards.card import CARD_NAME
from priorkit.shards.files import sha256_of_file
from priorkit.storage import LOCK_NAME, is_uri
from priorkit.shards.manifest import (
    MANIFEST_NAMES,
    MCAP_DIR,
    META_DIR,
    Manifest,
    ShardEntry,
    load_manifest,
    manifest_path,
    output_folder,
)
from priorkit.shards.schema import SCHEMA_VERSION, arrow_schema, check_version, read_metadata

__all__ = ["Problem", "ValidationReport", "validate_dir", "PROBLEM_KINDS"]

#: The kinds of problem, in the order they are reported.
PROBLEM_KINDS = ("manifest", "failure", "missing", "corrupt", "schema", "mismatch", "foreign", "leftover")
_TEMPORARY = re.compile(r"^\..+\.tmp-\d+$")
_FORMATS = ("parquet", "mcap")


@dataclass(frozen=True)
class Problem:
    """One thing wrong in an output folder: the file (or manifest item) it concerns, and what to do."""

    path: str
    kind: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: [{self.kind}] {self.message}"


@dataclass
class ValidationReport:
    """The outcome of :func:`validate_dir`."""

    out_dir: Path
    problems: list[Problem] = field(default_factory=list)
    #: Shard files checked (a shard written as Parquet and MCAP is two files).
    shards_checked: int = 0
    #: Frames decoded and checked, over every file (a frame in both formats counts twice).
    frames_checked: int = 0
    deep: bool = True
    #: Shard (stem) -> the frames the manifest lists for it, for every shard with a file on disk.
    shard_frames: dict[str, int] = field(default_factory=dict)
    #: Shards (stems) one of whose files has a problem.
    bad_shards: set[str] = field(default_factory=set)

    @property
    def ok(self) -> bool:
        """True when the folder has no problem."""
        return not self.problems

    def add(self, path: Path | str, kind: str, message: str) -> None:
        """Record a problem."""
        self.problems.append(Problem(str(path), kind, message))

    def lines(self) -> list[str]:
        """One line per problem, then a summary line."""
        return [str(p) for p in self.problems] + [self.summary()]

    def summary(self) -> str:
        """``DIR: N shard(s) in M file(s) checked, F frames: ok``, or how many frames lie in shards without a
        problem and how many problems there are. Frames count once per shard, whatever its formats."""
        how = "" if self.deep else " (size and sha256 only)"
        head = f"{self.out_dir}: {len(self.shard_frames)} shard(s) in {self.shards_checked} file(s) checked{how}"
        frames = sum(self.shard_frames.values())
        if self.ok:
            return f"{head}, {frames} frames: ok"
        good = sum(n for stem, n in self.shard_frames.items() if stem not in self.bad_shards)
        return f"{head}; {good} of {frames} frames in shards without a problem; {len(self.problems)} problem(s)"

    def to_json(self) -> dict[str, Any]:
        """The report as JSON (``priorkit validate --json``)."""
        return {
            "dir": str(self.out_dir),
            "ok": self.ok,
            "deep": self.deep,
            "shards": len(self.shard_frames),
            "files": self.shards_checked,
            "frames": sum(self.shard_frames.values()),
            "frames_in_good_shards": sum(n for s, n in self.shard_frames.items() if s not in self.bad_shards),
            "problems": [{"path": p.path, "kind": p.kind, "message": p.message} for p in self.problems],
            "summary": self.summary(),
        }


def _rewrite_hint(out_dir: Path) -> str:
    return f"delete it and rerun `priorkit extract CONFIG --out {out_dir}` to rewrite it"


def _ego_problems(table: pa.Table) -> list[str]:
    """v1.1's ego columns: null together, one validity flag per waypoint, a known command, a reason when null."""
    from priorkit.geometry.ego_state import COMMANDS
    from priorkit.shards.schema import EGO_COLUMNS

    nulls = {c: table.column(c).is_null().to_numpy(zero_copy_only=False) for c in EGO_COLUMNS}
    first = nulls["ego_future"]
    out = [f"column {c!r} is null in other rows than ego_future" for c, n in nulls.items() if not (n == first).all()]
    fut = table.column("ego_future").combine_chunks().value_lengths().fill_null(0)
    val = table.column("ego_future_valid").combine_chunks().value_lengths().fill_null(0)
    if not fut.equals(val):
        out.append("ego_future and ego_future_valid differ in length")
    commands = set(table.column("command").drop_null().to_pylist())
    if commands - set(COMMANDS):
        out.append(f"command has values {sorted(commands - set(COMMANDS))} outside {list(COMMANDS)}")
    reasons = table.column("ego_absent_reason").is_null().to_numpy(zero_copy_only=False)
    if (first & reasons).any():
        out.append("a row has no ego state and no ego_absent_reason")
    return out


def _check_table(report: ValidationReport, path: Path, entry: ShardEntry, table: pa.Table, md: dict[str, Any]) -> None:
    """Schema columns, log, frame count and frame range of a decoded shard."""
    out_dir = path.parent
    try:
        p = int(md["window"]["points_per_polyline"])
    except (KeyError, TypeError, ValueError):
        report.add(path, "schema", f"its priorkit metadata has no window.points_per_polyline; {_rewrite_hint(out_dir)}")
        return
    version = str(md.get("schema", {}).get("version", SCHEMA_VERSION))
    expected = arrow_schema(p, version=version)  # the columns of the version the shard declares (v1.0, v1.1, ...)
    bad = []
    for f in expected:
        if f.name not in table.schema.names:
            bad.append(f"column {f.name!r} is missing")
        elif not table.schema.field(f.name).type.equals(f.type):
            bad.append(f"column {f.name!r} is {table.schema.field(f.name).type}, not {f.type}")
    if not bad and "ego_future" in table.schema.names:
        bad += _ego_problems(table)
    if bad:
        report.add(path, "schema", f"not schema v{version} ({'; '.join(bad)}); {_rewrite_hint(out_dir)}")
        return
    if md.get("log_id") != entry.log_id:
        report.add(
            path, "mismatch", f"its metadata says log {md.get('log_id')!r}, the manifest {entry.log_id!r}; "
            f"{_rewrite_hint(out_dir)}"
        )
    if table.num_rows != entry.frames:
        report.add(
            path, "mismatch", f"holds {table.num_rows} frames, the manifest says {entry.frames}; {_rewrite_hint(out_dir)}"
        )
    if table.num_rows:
        fi = table.column("frame_index")
        lo, hi = pc.min(fi).as_py(), pc.max(fi).as_py()
        if (lo, hi) != (entry.first_frame_index, entry.last_frame_index):
            report.add(
                path, "mismatch", f"holds frames {lo}..{hi}, the manifest says "
                f"{entry.first_frame_index}..{entry.last_frame_index}; {_rewrite_hint(out_dir)}"
            )
        logs = set(pc.unique(table.column("log_id")).to_pylist())
        if logs != {entry.log_id}:
            report.add(path, "mismatch", f"holds frames of logs {sorted(logs)}, not only {entry.log_id!r}; "
                       f"{_rewrite_hint(out_dir)}")
    report.frames_checked += table.num_rows


def _decode(path: Path, fmt: str) -> tuple[pa.Table, dict[str, Any]]:
    """Read a shard completely (every page / chunk), version-checked."""
    if fmt == "parquet":
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(path, page_checksum_verification=True)  # where the writer wrote page CRCs
        md = read_metadata(pf.schema_arrow, str(path))
        return pf.read(), md
    from priorkit.shards.mcap import read_mcap_shard

    return read_mcap_shard(path)


def _check_shard(report: ValidationReport, out_dir: Path, entry: ShardEntry, deep: bool) -> None:
    path = out_dir / entry.name
    plain = entry.name[len(MCAP_DIR) + 1:] if entry.format == "mcap" and entry.name.startswith(MCAP_DIR + "/") else entry.name
    if "/" in plain or "\\" in plain or plain.startswith("."):
        report.add(entry.name, "manifest", f"manifest entry names a file outside {out_dir}; rerun `priorkit extract --overwrite`")
        return
    if entry.format not in _FORMATS or not entry.name.endswith(f".{entry.format}"):
        report.add(path, "manifest", f"manifest entry has format {entry.format!r}; rerun `priorkit extract --overwrite`")
        return
    if not path.is_file():
        report.add(path, "missing", f"listed in the manifest but not on disk; rerun `priorkit extract CONFIG --out {out_dir}` "
                   "with the same config to rewrite it")
        return
    report.shards_checked += 1
    stem = plain.rsplit(".", 1)[0]
    report.shard_frames[stem] = max(report.shard_frames.get(stem, 0), entry.frames)
    before = len(report.problems)
    try:
        _check_file(report, path, entry, deep)
    finally:
        if len(report.problems) > before:
            report.bad_shards.add(stem)


def _check_file(report: ValidationReport, path: Path, entry: ShardEntry, deep: bool) -> None:
    """One problem at most per way a file can be wrong: a file whose bytes are not the ones written is
    corrupt, and decoding it adds nothing the user can act on."""
    out_dir = path.parent
    size = path.stat().st_size
    if size != entry.bytes:
        what = "truncated" if size < entry.bytes else "longer than written"
        report.add(path, "corrupt", f"{what}: {size} bytes, the manifest says {entry.bytes}; {_rewrite_hint(out_dir)}")
        return
    if sha256_of_file(path) != entry.sha256:
        report.add(path, "corrupt", f"its sha256 does not match the manifest (damaged or modified); {_rewrite_hint(out_dir)}")
        return
    if not deep:
        return
    try:
        table, md = _decode(path, entry.format)
    except SchemaError as exc:
        report.add(path, "schema", f"{exc}")
        return
    except Exception as exc:  # a damaged file can make the Parquet / MCAP readers raise anything
        report.add(path, "corrupt", f"cannot be decoded ({type(exc).__name__}: {_without_hints(str(exc))}); {_rewrite_hint(out_dir)}")
        return
    _check_table(report, path, entry, table, md)


_HINT = re.compile(r"[;:,]?\s*(?:it is truncated or corrupt:?\s*)?(?:run `priorkit validate|re-extract it).*$")


def _without_hints(message: str) -> str:
    """A reader's error without its advice to run ``priorkit validate`` (this is it) or to re-extract (the
    problem line says how)."""
    return _HINT.sub("", message).strip()


#: priorkit's own files in an output folder besides its shards (an older layout's manifest too: the next
#: extract removes it).
_OWN_FILES = frozenset({*MANIFEST_NAMES, LOCK_NAME, CARD_NAME})


def _check_foreign(report: ValidationReport, out_dir: Path, manifest: Manifest) -> None:
    listed = set(manifest.shards)
    children = sorted(out_dir.iterdir())
    for sub in (META_DIR, MCAP_DIR):  # priorkit's files; the MCAP twins of a run writing Parquet too
        if (out_dir / sub).is_dir():
            children = [c for c in children if c.name != sub] + sorted((out_dir / sub).iterdir())
    for child in children:
        name = child.relative_to(out_dir).as_posix()
        if name in _OWN_FILES or name in listed:
            continue
        if _TEMPORARY.match(child.name):
            report.add(child, "leftover", "an unfinished temporary file of a killed run; delete it "
                       "(the next `priorkit extract` into this folder also removes it)")
        elif child.is_dir():
            report.add(child, "foreign", "a folder priorkit did not write; move it out of the output folder")
        else:
            report.add(child, "foreign", "not listed in the manifest (not written by this run, or its entry was "
                       "lost); move it out of the folder, or rerun `priorkit extract --overwrite`")


def validate_dir(out_dir: str | Path, *, deep: bool = True) -> ValidationReport:
    """Check every shard of ``out_dir`` against the manifest and the schema; list every problem.

    ``deep``: decode every shard completely (every Parquet page, every MCAP chunk and its CRC) and check
    its columns, frame count and frame range; without it only presence, size and sha256 are checked.
    Never raises for a problem in the folder: it is reported.
    """
    if is_uri(str(out_dir)):
        return _validate_remote(str(out_dir), deep)
    out_dir = Path(output_folder(Path(out_dir)))  # the folder's manifest given for the folder
    report = ValidationReport(out_dir, deep=deep)
    if out_dir.is_file():
        report.add(out_dir, "missing", "a file, not an output folder; pass the --out folder of `priorkit extract`")
        return report
    if not out_dir.is_dir():
        report.add(out_dir, "missing", "no such folder; pass the --out folder of `priorkit extract`")
        return report
    try:
        manifest = load_manifest(out_dir)
    except PriorkitError as exc:
        report.add(manifest_path(out_dir), "manifest", str(exc))
        return report
    try:
        check_version(manifest.schema_version, str(manifest_path(out_dir)))
    except SchemaError as exc:
        report.add(manifest_path(out_dir), "schema", str(exc))
    for failure in manifest.failures:
        report.add(
            failure.get("what", "?"), "failure", f"extraction failed: {failure.get('error', '?')}; fix the cause "
            f"and rerun `priorkit extract CONFIG --out {out_dir}` (finished shards are kept)"
        )
    by_stem: dict[str, list[ShardEntry]] = {}
    for name in sorted(manifest.shards):
        entry = manifest.shards[name]
        if entry.name != name:
            report.add(name, "manifest", f"manifest key {name!r} lists file {entry.name!r}; rerun `priorkit extract --overwrite`")
            continue
        _check_shard(report, out_dir, entry, deep)
        by_stem.setdefault(name.rsplit("/", 1)[-1].rsplit(".", 1)[0], []).append(entry)
    for stem, entries in by_stem.items():
        if len({e.frames for e in entries}) > 1:
            counts = ", ".join(f"{e.name}: {e.frames}" for e in entries)
            report.add(stem, "mismatch", f"its formats hold different frame counts ({counts}); {_rewrite_hint(out_dir)}")
    _check_foreign(report, out_dir, manifest)
    order = {k: i for i, k in enumerate(PROBLEM_KINDS)}
    report.problems.sort(key=lambda p: order.get(p.kind, len(order)))
    return report


def _validate_remote(uri: str, deep: bool) -> ValidationReport:
    """:func:`validate_dir` of a folder on an object store: the manifest and every listed shard are
    downloaded into a temporary folder and checked there (sha256 and decoding read every byte anyway);
    unlisted objects are only named (empty placeholders), never downloaded. Paths in the report are the
    (redacted) URIs."""
    import shutil
    import tempfile

    from priorkit.storage import Location

    where = Location(str(output_folder(uri)))
    shown = where.display()
    tmp = Path(tempfile.mkdtemp(prefix="priorkit-validate-"))
    try:
        try:
            files = where.list_files()
        except PriorkitError as exc:
            report = ValidationReport(Path(shown), deep=deep)
            report.add(shown, "missing", str(exc))
            return report
        if not files:
            report = ValidationReport(Path(shown), deep=deep)
            report.add(shown, "missing", "no such folder (no object under this prefix); pass the --out of `priorkit extract`")
            return report
        listed: set[str] = set()
        for manifest_name in MANIFEST_NAMES:
            if manifest_name in files:
                where.download(manifest_name, tmp / manifest_name)
                try:
                    listed = set(load_manifest(tmp / manifest_name).shards)
                except PriorkitError:
                    pass
                break
        for name in files:
            if name in MANIFEST_NAMES:
                continue
            target = tmp / name
            if name in listed:
                where.download(name, target)
            else:
                target.parent.mkdir(parents=True, exist_ok=True)
                target.touch()
        report = validate_dir(tmp, deep=deep)
        local = str(tmp)
        report.out_dir = Path(shown) if "://" not in shown else shown  # type: ignore[assignment]
        report.problems = [Problem(p.path.replace(local, shown), p.kind, p.message.replace(local, shown)) for p in report.problems]
        return report
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
