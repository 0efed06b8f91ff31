"""The output folder's bookkeeping: its manifest prepared for a run, input fingerprints, finished shards.

A rerun with the same config and inputs skips the shards its manifest lists, once each one's sha256 is
checked against the manifest (a damaged shard is extracted again, and the run says so); shards whose
frames lack a prior only because it was not fetched yet are extracted again too. Finished shards on disk
that a killed driver never listed are adopted when their own metadata says they belong to this config.
Another config, another priorkit version or changed input files are refused (``--overwrite`` redoes
everything). The caller holds the folder's lock (:class:`priorkit.storage.OutputLock`) throughout.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import priorkit
from priorkit.config import RunConfig
from priorkit.errors import ConfigError, ShardError
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import (
    MANIFEST_NAMES,
    MCAP_DIR,
    META_DIR,
    Manifest,
    ShardEntry,
    incomplete_reasons,
    load_manifest,
    shard_file_name,
)
from priorkit.storage import Location, location
from priorkit.shards.schema import SCHEMA_VERSION
from priorkit.sources.logs import LogFrames
from priorkit.sources.osm_log import OSM_NOT_FETCHED
from priorkit.sources.tiles import MISSING as TILE_NOT_CACHED

__all__ = [
    "FETCH_REASONS",
    "ensure_out_dir",
    "prepare_out_dir",
    "run_inputs",
    "log_inputs",
    "shard_status",
    "twin_source",
    "write_twin",
    "adopt_shards",
    "presence_of",
    "fingerprint",
]

#: Absent reasons that a ``priorkit fetch`` can cure: a shard holding one is incomplete, redone by a rerun.
FETCH_REASONS = frozenset({TILE_NOT_CACHED, OSM_NOT_FETCHED})

log = logging.getLogger(__name__)


#: Input files larger than this are fingerprinted by size and mtime rather than read through.
_HASH_LIMIT_BYTES = 4 << 30


def fingerprint(path: Path) -> str:
    """sha256 of a file (``size:mtime`` for files over 4 GiB, where reading them through costs minutes)."""
    st = path.stat()
    if st.st_size > _HASH_LIMIT_BYTES:
        return f"size:{st.st_size}:mtime_ns:{st.st_mtime_ns}"
    return sha256_of_file(path)


def run_inputs(config: RunConfig) -> dict[str, str]:
    """Fingerprints of the run-level input files (a local OSM extract)."""
    if config.sd is not None and config.sd.osm is not None:
        return {f"osm:{p.name}" if i == 0 else f"osm{i}:{p.name}": fingerprint(p) for i, p in enumerate(config.sd.osm)}
    return {}


def log_inputs(frames: LogFrames) -> dict[str, str]:
    """Fingerprints of a log's own files: its pose file (or GPS log) and its HD map file."""
    from priorkit.sources.av2 import POSE_FILE

    files = []
    src = frames.source_path
    if src.is_file():
        files.append(src)
    elif (src / POSE_FILE).is_file():
        files.append(src / POSE_FILE)
    if frames.map_path is not None and Path(frames.map_path).is_file() and Path(frames.map_path) not in files:
        files.append(Path(frames.map_path))
    return {f.name: fingerprint(f) for f in files}


def ensure_out_dir(out_dir: "Path | str | Location") -> None:
    """Create the output folder (and its parents); on an object store check that the bucket exists.

    Raises:
        ConfigError: ``out_dir`` (or a folder above it) is a file, it cannot be created, or its bucket
            does not exist.
    """
    location(out_dir).ensure()


def prepare_out_dir(out_dir: "Path | str | Location", config: RunConfig, overwrite: bool) -> Manifest:
    """The manifest this run continues (or a fresh one), the folder cleaned of temporary leftovers.

    Raises:
        ConfigError: the folder holds shards of another config, version or input files (without
            ``overwrite``).
    """
    out = location(out_dir)
    out.ensure()
    fresh = Manifest(
        config_hash=config.config_hash(),
        priorkit_version=priorkit.__version__,
        schema_version=SCHEMA_VERSION,
        inputs=run_inputs(config),
    )
    if out.is_local:
        root = out.local_path
        for tmp in [*root.glob(".*.tmp-*"), *root.glob(f"{META_DIR}/.*.tmp-*"), *root.glob(f"{MCAP_DIR}/.*.tmp-*")]:
            tmp.unlink()  # leftovers of a killed run (this run holds the lock: no other is writing)
    # (an object store has no temporary objects: a shard is uploaded once under its final key)
    out_dir = out.display()
    if not any(out.exists(name) for name in MANIFEST_NAMES):
        return fresh
    if overwrite:
        try:
            old_names = list(_load(out).shards)
        except ShardError:
            log.warning("%s: the old manifest is unreadable; its shards are replaced as they are rewritten", out_dir)
            old_names = []
        for name in old_names:
            out.delete(name)
        fresh.save(out)  # never a manifest listing shards that are gone
        return fresh
    old = _load(out)
    if old.schema_version.split(".")[0] != SCHEMA_VERSION.split(".")[0] or old.priorkit_version != fresh.priorkit_version:
        raise ConfigError(
            f"{out_dir} was written by priorkit {old.priorkit_version} (schema v{old.schema_version}); this is "
            f"priorkit {fresh.priorkit_version} (schema v{SCHEMA_VERSION}): pass --overwrite to redo its shards"
        )
    if old.config_hash != fresh.config_hash:
        raise ConfigError(
            f"{out_dir} holds shards of another config (hash {old.config_hash[:12]}, this one "
            f"{fresh.config_hash[:12]}); pass --overwrite to replace them or choose another --out"
        )
    changed = sorted(k for k in set(old.inputs) | set(fresh.inputs) if old.inputs.get(k) != fresh.inputs.get(k))
    if changed:
        raise ConfigError(
            f"{out_dir} holds shards made from other input files ({', '.join(changed)} changed since); "
            "pass --overwrite to redo them or choose another --out"
        )
    old.failures = []
    return old


def _load(out: Location) -> Manifest:
    return load_manifest(out.local_path if out.is_local else out)


def _matches(out: Location, entry: ShardEntry) -> bool:
    """The file of ``entry`` is there with the size and sha256 the manifest records."""
    return out.size(entry.name) == entry.bytes and out.sha256(entry.name) == entry.sha256


def shard_status(manifest: Manifest, out_dir: "Path | str | Location", log_id: str, shard_index: int, formats: Sequence[str]) -> str:
    """Whether a shard must be (re)written: "done", "missing", "damaged" (a file's size or sha256 does
    not match its entry) or "incomplete" (frames lack a prior that a fetch can now supply).

    Hashing a 1,000-frame shard takes milliseconds (sha256 reads at about 1 GB/s); a damaged shard is
    never trusted.
    """
    out = location(out_dir)
    for fmt in formats:
        entry = manifest.find(log_id, shard_index, fmt)
        if entry is None or out.size(entry.name) is None:
            return "missing"
        if not _matches(out, entry):
            return "damaged"
        if incomplete_reasons(entry, FETCH_REASONS):
            return "incomplete"
    return "done"


def twin_source(
    manifest: Manifest, out_dir: "Path | str | Location", log_id: str, shard_index: int, formats: Sequence[str]
) -> tuple[ShardEntry, list[str]] | None:
    """The finished file of a shard from which its missing formats can be written, and those formats.

    A shard listed in one format (say Parquet) whose file is whole (size and sha256 as in the manifest)
    and complete (no prior absent for want of a fetch), but whose other configured formats are missing,
    needs no extraction: its twin is converted from that file (:func:`write_twin`). Parquet is preferred
    as the source. None where no format is finished, or none is missing.
    """
    out = location(out_dir)
    finished, missing = [], []
    for fmt in sorted(set(formats) | {"parquet", "mcap"}, key=lambda f: f != "parquet"):
        entry = manifest.find(log_id, shard_index, fmt)
        if entry is None or out.size(entry.name) is None:
            if fmt in formats:
                missing.append(fmt)
        elif _matches(out, entry) and not incomplete_reasons(entry, FETCH_REASONS):
            finished.append(entry)
    return (finished[0], missing) if finished and missing else None


def write_twin(out_dir: "Path | str | Location", source: ShardEntry, fmt: str, formats: Sequence[str] = ("parquet", "mcap")) -> ShardEntry:
    """Write a finished shard again in another format, from its verified file (no extraction).

    The MCAP twin of a Parquet shard (or the Parquet twin of an MCAP one) holds the same rows and the
    same priorkit metadata, so it is the file an extract writing both formats would have written.

    Raises:
        ShardError: the source file cannot be read.
    """
    from priorkit.shards.mcap import read_mcap_shard, write_mcap_shard
    from priorkit.shards.parquet import read_parquet_shard, write_parquet_shard

    out = location(out_dir)
    with out.reading(source.name) as src:
        table, metadata = read_parquet_shard(src) if source.format == "parquet" else read_mcap_shard(src)
    name = shard_file_name(source.log_id, source.shard_index, fmt, tuple(formats))
    with out.writing(name) as path:
        if fmt == "parquet":
            write_parquet_shard(table, path)
        elif fmt == "mcap":
            write_mcap_shard(table, metadata, path)
        else:  # pragma: no cover - OutputConfig allows only these two
            raise ShardError(f"unknown shard format {fmt!r}")
        digest, size = sha256_of_file(path), path.stat().st_size
    return ShardEntry(
        name=name,
        format=fmt,
        log_id=source.log_id,
        shard_index=source.shard_index,
        frames=source.frames,
        sha256=digest,
        bytes=size,
        first_frame_index=source.first_frame_index,
        last_frame_index=source.last_frame_index,
        presence=source.presence,
    )


def adopt_shards(
    manifest: Manifest,
    out_dir: "Path | str | Location",
    config_hash: str,
    log_id: str,
    shard_indices: Sequence[int],
    formats: Sequence[str],
    present: "set[str] | None" = None,
) -> list[str]:
    """List finished shards of a log that are in the folder but not in the manifest, where they belong.

    A driver killed between a worker's commit (a rename on disk, an upload on an object store) and the
    manifest's save leaves such files. One is adopted when its embedded metadata names this config hash,
    this log and the shard index of its name, and it decodes whole; the rest are left for the run to
    rewrite. ``present``: the names in the folder, where the caller listed it once (else each is looked
    up). Returns the adopted file names.
    """
    out = location(out_dir)
    adopted = []
    for shard_index in shard_indices:
        for fmt in formats:
            name = shard_file_name(log_id, shard_index, fmt, tuple(formats))
            if name in manifest.shards or manifest.find(log_id, shard_index, fmt) is not None:
                continue
            if (name not in present) if present is not None else not out.is_file(name):
                continue
            with out.reading(name) as path:
                entry = _entry_from_file(path, fmt, config_hash, log_id, shard_index, name)
            if entry is not None:
                manifest.add(entry)
                adopted.append(name)
    return adopted


def _entry_from_file(path: Path, fmt: str, config_hash: str, log_id: str, shard_index: int, name: str) -> ShardEntry | None:
    """The manifest entry of a finished shard file, or None where it is not this run's or not whole."""
    import pyarrow.compute as pc

    from priorkit.shards.schema import PRESENCE_FIELDS

    from priorkit.shards.mcap import read_mcap_shard
    from priorkit.shards.parquet import read_parquet_shard

    try:
        if fmt == "parquet":
            table, md = read_parquet_shard(path, columns=["log_id", "frame_index", "present", "absent_reason"])
        else:
            table, md = read_mcap_shard(path)
    except Exception:  # not whole, not ours: the run rewrites it
        return None
    if md.get("config_hash") != config_hash or md.get("log_id") != log_id or table.num_rows == 0:
        return None
    if set(table.column("log_id").to_pylist()) != {log_id}:
        return None
    frame_index = table.column("frame_index")
    presence = presence_of(table.column("present").to_pylist(), table.column("absent_reason").to_pylist(), PRESENCE_FIELDS)
    return ShardEntry(
        name=name,
        format=fmt,
        log_id=log_id,
        shard_index=shard_index,
        frames=table.num_rows,
        sha256=sha256_of_file(path),
        bytes=path.stat().st_size,
        first_frame_index=int(pc.min(frame_index).as_py()),
        last_frame_index=int(pc.max(frame_index).as_py()),
        presence=presence,
    )


def presence_of(present: Sequence[dict], reasons: Sequence[dict], fields: Sequence[str]) -> dict[str, dict[str, int]]:
    """``{prior: {"present" or reason: frames}}`` from a shard's ``present`` / ``absent_reason`` rows."""
    out: dict[str, dict[str, int]] = {}
    for p, r in zip(present, reasons):
        for name in fields:
            key = "present" if p[name] else (r[name] or "unknown")
            counts = out.setdefault(name, {})
            counts[key] = counts.get(key, 0) + 1
    return out
