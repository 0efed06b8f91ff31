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
    "MANIFEST_NAME",
    "LEGACY_MANIFEST_NAME",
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

#: The manifest's name: a leading underscore, so Parquet readers (pyarrow, pandas, DuckDB, Spark) that
#: open the folder as a dataset skip it.
MANIFEST_NAME = "_manifest.json"
#: Its name in priorkit 0.1 (still read; replaced by :data:`MANIFEST_NAME` on the next save).
LEGACY_MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def shard_index_of(frame_index: Any, frames_per_shard: int) -> Any:
    """The shard a frame belongs to within its log: ``frame_index // frames_per_shard`` (int or array)."""
    return frame_index // frames_per_shard


def shard_stem(log_id: str, shard_index: int) -> str:
    """File stem of a log's shard: ``<log_id>-<shard_index:05d>`` (unsafe characters replaced by ``_``)."""
    return f"{_UNSAFE.sub('_', log_id)}-{shard_index:05d}"


#: Where MCAP shards go when a run also writes Parquet: a folder Parquet dataset readers skip (``_``).
MCAP_DIR = "_mcap"


def shard_file_name(log_id: str, shard_index: int, fmt: str, formats: "tuple[str, ...] | list[str]") -> str:
    """The file name (relative to the output folder) of a shard in format ``fmt`` for a run writing ``formats``.

    Parquet shards lie at the top of the folder; MCAP shards too when the run writes MCAP only, else under
    ``_mcap/`` so that every file at the top that is not a Parquet shard starts with ``_`` or ``.`` (Parquet
    readers opening the folder as a dataset skip those).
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
        """Write ``_manifest.json`` whole (a local file through a rename, an object in one upload), and drop
        a 0.1 ``manifest.json`` it replaces."""
        from priorkit.storage import location

        where = location(out_dir)
        where.write_bytes(MANIFEST_NAME, (json.dumps(self.to_json(), indent=1) + "\n").encode())
        if where.is_local:
            (where.local_path / LEGACY_MANIFEST_NAME).unlink(missing_ok=True)
        elif where.exists(LEGACY_MANIFEST_NAME):
            where.delete(LEGACY_MANIFEST_NAME)

    def find(self, log_id: str, shard_index: int, fmt: str) -> ShardEntry | None:
        """The entry of one shard's file in one format, wherever it lies (``stem.mcap`` or ``_mcap/stem.mcap``)."""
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
    """The manifest file of an output folder: ``_manifest.json``, or a 0.1 ``manifest.json`` if only it exists."""
    out_dir = Path(out_dir)
    new = out_dir / MANIFEST_NAME
    old = out_dir / LEGACY_MANIFEST_NAME
    return old if not new.exists() and old.exists() else new


def load_manifest(path: Path) -> Manifest:
    """Read a manifest (``path`` is the file or its folder; ``_manifest.json``, or 0.1's ``manifest.json``).

    Raises:
        ShardError: missing or unreadable manifest.
    """
    from priorkit.storage import Location, is_uri

    if isinstance(path, Location) or is_uri(path):
        return _load_remote_manifest(path)
    path = Path(path)
    if path.is_dir():
        path = manifest_path(path)
    elif path.exists() and path.name not in (MANIFEST_NAME, LEGACY_MANIFEST_NAME):
        raise ShardError(f"{path} is a file, not an output folder; pass the --out folder of `priorkit extract`")
    elif not path.exists() and path.name not in (MANIFEST_NAME, LEGACY_MANIFEST_NAME):
        raise ShardError(f"{path} does not exist; pass the --out folder of `priorkit extract`")
    if not path.exists():
        raise ShardError(
            f"{path} does not exist; is {path.parent} a priorkit output folder (the --out of `priorkit extract`)?"
        )
    try:
        return Manifest.from_json(json.loads(path.read_text(encoding="utf-8")))
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ShardError(f"manifest {path} is corrupt ({exc}); rerun `priorkit extract` with --overwrite") from None


def _load_remote_manifest(where: "Location | str") -> Manifest:
    """The manifest of a folder on an object store (or given as a URI)."""
    from priorkit.storage import Location, location

    loc = location(where)
    name = MANIFEST_NAME
    if loc.key().endswith("/" + MANIFEST_NAME) or loc.key().endswith("/" + LEGACY_MANIFEST_NAME):
        name = loc.key().rsplit("/", 1)[1]
        loc = Location(loc.uri.rstrip("/").rsplit("/", 1)[0])
    # A run rewrites the manifest object after each shard. An object store replaces it atomically, but
    # pyarrow reads an object as a size request then ranged reads: a rewrite in between gives a mix of two
    # versions. Such a read does not parse; read again (a manifest that stays unparsable is corrupt).
    for attempt in range(6):
        try:
            data = loc.read_bytes(name)
        except FileNotFoundError:
            try:
                data = loc.read_bytes(LEGACY_MANIFEST_NAME)
                name = LEGACY_MANIFEST_NAME
            except FileNotFoundError:
                raise ShardError(
                    f"{loc.display(MANIFEST_NAME)} does not exist; is {loc.display()} a priorkit output folder "
                    "(the --out of `priorkit extract`)?"
                ) from None
        try:
            return Manifest.from_json(json.loads(data.decode("utf-8")))
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
            if attempt == 5:
                raise ShardError(f"manifest {loc.display(name)} is corrupt ({exc}); rerun `priorkit extract` with "
                                 "--overwrite") from None
            time.sleep(0.05 * (attempt + 1))
    raise AssertionError("unreachable")  # pragma: no cover
