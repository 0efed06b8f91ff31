"""The output folder's manifest: every finished shard with its frame count and sha256, and the config hash.

The manifest is rewritten atomically after each shard, so a run killed half way leaves every completed
shard listed; the rerun skips them. Which shard a frame goes to is a pure function of
(log, frame_index): :func:`shard_name`.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from priorkit.errors import ShardError
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from priorkit.storage import Location

__all__ = [
    "META_DIR",
    "MANIFEST_NAME",
    "PREVIOUS_MANIFEST_NAMES",
    "LEGACY_MANIFEST_NAME",
    "MANIFEST_NAMES",
    "manifest_folder",
    "output_folder",
    "ShardEntry",
    "Manifest",
    "shard_index_of",
    "shard_stem",
    "load_manifest",
    "manifest_path",
    "incomplete_reasons",
    "MCAP_DIR",
    "shard_file_name",
]

#: The folder of priorkit's own files in an output folder (the manifest, the dataset card). Every reader
#: that opens the folder as one Parquet dataset skips it: pyarrow (and pandas, Spark) skip names starting
#: with ``_`` or ``.``; Hugging Face ``datasets`` skips only hidden names and folders starting with ``__``;
#: DuckDB's folder form reads ``*.parquet`` files only. A visible name, so ``ls`` shows it.
META_DIR = "__priorkit__"
#: The manifest, relative to the output folder.
MANIFEST_NAME = f"{META_DIR}/manifest.json"
#: Where older versions kept the manifest (at the top of the folder), newest first: ``_manifest.json``
#: (this release before ``__priorkit__/``), ``manifest.json`` (0.1). Still read where the new one is absent; the next
#: save writes :data:`MANIFEST_NAME` and removes them.
PREVIOUS_MANIFEST_NAMES = ("_manifest.json", "manifest.json")
#: The 0.1 name (one of :data:`PREVIOUS_MANIFEST_NAMES`).
LEGACY_MANIFEST_NAME = "manifest.json"
#: Every name a manifest is read under, in the order they are looked for.
MANIFEST_NAMES = (MANIFEST_NAME, *PREVIOUS_MANIFEST_NAMES)
MANIFEST_VERSION = 1
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def shard_index_of(frame_index: Any, frames_per_shard: int) -> Any:
    """The shard a frame belongs to within its log: ``frame_index // frames_per_shard`` (int or array)."""
    return frame_index // frames_per_shard


def shard_stem(log_id: str, shard_index: int) -> str:
    """File stem of a log's shard: ``<log_id>-<shard_index:05d>`` (unsafe characters replaced by ``_``)."""
    return f"{_UNSAFE.sub('_', log_id)}-{shard_index:05d}"


#: Where MCAP shards go when a run also writes Parquet: a folder every Parquet dataset reader skips
#: (``__``: pyarrow, pandas and Hugging Face ``datasets`` alike; see :data:`META_DIR`).
MCAP_DIR = "__mcap__"


def manifest_folder(path: "str | Path") -> "str | Path | None":
    """The output folder whose manifest ``path`` names, or None where ``path`` names no manifest file.

    ``DIR/__priorkit__/manifest.json``, ``DIR/_manifest.json`` and ``DIR/manifest.json`` all give ``DIR``.
    ``path`` is a local path (a :class:`~pathlib.Path` comes back) or a URI / ``/``-separated string (a
    string comes back, without a trailing ``/``). Only the name is looked at: whether the file exists is
    the caller's question.
    """
    if isinstance(path, Path):
        if path.name == "manifest.json" and path.parent.name == META_DIR:
            return path.parent.parent
        return path.parent if path.name in PREVIOUS_MANIFEST_NAMES else None
    text = str(path).rstrip("/")
    if text.endswith("/" + MANIFEST_NAME) or text == MANIFEST_NAME:
        return text[: -len(MANIFEST_NAME)].rstrip("/")
    head, _, name = text.rpartition("/")
    return head if name in PREVIOUS_MANIFEST_NAMES else None


def output_folder(path: "str | Path") -> "str | Path":
    """The output folder a user means by ``path``: the folder itself, or its manifest file in any layout
    (:func:`manifest_folder`; a local folder that happens to carry a manifest's name is taken as a folder).
    A local path comes back as a :class:`~pathlib.Path`, a URI as a string."""
    from priorkit.storage import is_uri

    if is_uri(str(path)):
        return manifest_folder(str(path)) or str(path).rstrip("/")
    p = Path(path)
    folder = None if p.is_dir() else manifest_folder(p)
    return p if folder is None else folder


def shard_file_name(log_id: str, shard_index: int, fmt: str, formats: "tuple[str, ...] | list[str]") -> str:
    """The file name (relative to the output folder) of a shard in format ``fmt`` for a run writing ``formats``.

    Parquet shards lie at the top of the folder; MCAP shards too when the run writes MCAP only, else under
    ``__mcap__/``, so that a reader opening the folder as one Parquet dataset finds Parquet shards only.
    """
    name = f"{shard_stem(log_id, shard_index)}.{fmt}"
    if fmt != "parquet" and "parquet" in formats:
        return f"{MCAP_DIR}/{name}"
    return name


@dataclass(frozen=True)
class ShardEntry:
    """One finished shard file."""

    name: str
    format: str
    log_id: str
    shard_index: int
    frames: int
    sha256: str
    bytes: int
    first_frame_index: int
    last_frame_index: int
    #: ``{prior: {"present" or an absent reason: frames}}`` over the shard's frames (None: not recorded).
    presence: dict[str, dict[str, int]] | None = None


@dataclass
class Manifest:
    """The manifest of an output folder (mutable while a run adds shards; saved atomically).

    ``inputs``: sha256 of the run-level input files (the OSM extract) by name; each ``logs`` entry holds
    its own log's ``inputs``. A rerun whose inputs changed refuses to mix old and new shards.
    """

    config_hash: str
    priorkit_version: str
    schema_version: str
    shards: dict[str, ShardEntry] = field(default_factory=dict)
    logs: dict[str, dict[str, Any]] = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)
    failures: list[dict[str, str]] = field(default_factory=list)
    created_utc: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))

    def add(self, entry: ShardEntry) -> None:
        """Record a finished shard (replacing an older entry of the same name)."""
        self.shards[entry.name] = entry

    def to_json(self) -> dict[str, Any]:
        """The manifest as JSON (shards sorted by name)."""
        return {
            "manifest_version": MANIFEST_VERSION,
            "priorkit_version": self.priorkit_version,
            "schema_version": self.schema_version,
            "config_hash": self.config_hash,
            "inputs": self.inputs,
            "created_utc": self.created_utc,
            "updated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "frames": sum(e.frames for e in self.shards.values() if e.format == "parquet")
            or sum(e.frames for e in self.shards.values()),
            "shards": [asdict(self.shards[k]) for k in sorted(self.shards)],
            "logs": self.logs,
            "failures": self.failures,
        }

    def save(self, out_dir: "Path | str | Location") -> None:
        """Write ``__priorkit__/manifest.json`` whole (a local file through a rename, an object in one
        upload), then drop a manifest of an older layout it replaces (``_manifest.json``, 0.1's
        ``manifest.json``)."""
        from priorkit.storage import location

        where = location(out_dir)
        where.write_bytes(MANIFEST_NAME, (json.dumps(self.to_json(), indent=1) + "\n").encode())
        for old in PREVIOUS_MANIFEST_NAMES:
            if where.is_local:
                (where.local_path / old).unlink(missing_ok=True)
            elif where.exists(old):
                where.delete(old)

    def find(self, log_id: str, shard_index: int, fmt: str) -> ShardEntry | None:
        """The entry of one shard's file in one format, wherever it lies (``stem.mcap`` or ``__mcap__/stem.mcap``)."""
        for name in (shard_file_name(log_id, shard_index, fmt, ("parquet", fmt)),
                     shard_file_name(log_id, shard_index, fmt, (fmt,))):
            entry = self.shards.get(name)
            if entry is not None:
                return entry
        return None

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "Manifest":
        """Inverse of :meth:`to_json`."""
        shards = {s["name"]: ShardEntry(**s) for s in data.get("shards", [])}
        return cls(
            config_hash=data["config_hash"],
            priorkit_version=data["priorkit_version"],
            schema_version=data["schema_version"],
            shards=shards,
            logs=dict(data.get("logs", {})),
            inputs=dict(data.get("inputs", {})),
            failures=list(data.get("failures", [])),
            created_utc=data.get("created_utc", ""),
        )


def incomplete_reasons(entry: ShardEntry, reasons: frozenset[str] | set[str]) -> dict[str, int]:
    """``{"prior: reason": frames}`` of the entry's frames absent for one of ``reasons`` (fetch-related)."""
    out: dict[str, int] = {}
    for prior, counts in (entry.presence or {}).items():
        for reason, n in counts.items():
            if reason in reasons and n:
                out[f"{prior}: {reason}"] = n
    return out


def manifest_path(out_dir: Path) -> Path:  # local folders only
    """The manifest file of an output folder: ``__priorkit__/manifest.json``, else the first of the older
    names (:data:`PREVIOUS_MANIFEST_NAMES`) that exists, else the new name (which does not exist)."""
    out_dir = Path(out_dir)
    for name in MANIFEST_NAMES:
        if (out_dir / name).is_file():
            return out_dir / name
    return out_dir / MANIFEST_NAME


def load_manifest(path: Path) -> Manifest:
    """Read a manifest (``path`` is the file or its folder: ``__priorkit__/manifest.json``, or an older
    layout's ``_manifest.json`` / 0.1's ``manifest.json`` at the top).

    Raises:
        ShardError: missing or unreadable manifest.
    """
    from priorkit.storage import Location, is_uri

    if isinstance(path, Location) or is_uri(path):
        return _load_remote_manifest(path)
    path = Path(path)
    if path.is_dir():
        path = manifest_path(path)
    elif path.exists() and manifest_folder(path) is None:
        raise ShardError(f"{path} is a file, not an output folder; pass the --out folder of `priorkit extract`")
    elif not path.exists() and manifest_folder(path) is None:
        raise ShardError(f"{path} does not exist; pass the --out folder of `priorkit extract`")
    if not path.exists():
        raise ShardError(
            f"{path} does not exist; is {manifest_folder(path)} a priorkit output folder (the --out of `priorkit extract`)?"
        )
    try:
        return Manifest.from_json(json.loads(path.read_text(encoding="utf-8")))
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ShardError(f"manifest {path} is corrupt ({exc}); rerun `priorkit extract` with --overwrite") from None


def _load_remote_manifest(where: "Location | str") -> Manifest:
    """The manifest of a folder on an object store (or given as a URI)."""
    from priorkit.storage import Location, location

    loc = location(where)
    names = MANIFEST_NAMES
    folder = manifest_folder(loc.uri)
    if folder is not None:  # the manifest object itself was given: read that one
        names = (loc.uri.rstrip("/")[len(folder):].lstrip("/"),)
        loc = Location(folder)
    name = names[0]
    # A run rewrites the manifest object after each shard. An object store replaces it atomically, but
    # pyarrow reads an object as a size request then ranged reads: a rewrite in between gives a mix of two
    # versions. Such a read does not parse; read again (a manifest that stays unparsable is corrupt).
    for attempt in range(6):
        data = None
        for candidate in names:
            try:
                data = loc.read_bytes(candidate)
            except FileNotFoundError:
                continue
            name = candidate
            break
        if data is None:
            raise ShardError(
                f"{loc.display(names[0])} does not exist; is {loc.display()} a priorkit output folder "
                "(the --out of `priorkit extract`)?"
            )
        try:
            return Manifest.from_json(json.loads(data.decode("utf-8")))
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
            if attempt == 5:
                raise ShardError(f"manifest {loc.display(name)} is corrupt ({exc}); rerun `priorkit extract` with "
                                 "--overwrite") from None
            time.sleep(0.05 * (attempt + 1))
    raise AssertionError("unreachable")  # pragma: no cover
