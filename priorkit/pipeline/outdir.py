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
    LEGACY_MANIFEST_NAME,
    MANIFEST_NAME,
    Manifest,
    ShardEntry,
    incomplete_reasons,
    load_manifest,
    shard_stem,
)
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


def ensure_out_dir(out_dir: Path) -> None:
    """Create the output folder (and its parents).

    Raises:
        ConfigError: ``out_dir`` (or a folder above it) is a file, or it cannot be created.
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} is a file; pass a folder (it is created if missing)")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"--out {out_dir} lies under a file; pass a folder path (it is created if missing)") from None
    except OSError as exc:
        raise ConfigError(f"--out {out_dir} cannot be created ({exc.strerror}); pass a folder you can write") from None


def prepare_out_dir(out_dir: Path, config: RunConfig, overwrite: bool) -> Manifest:
    """The manifest this run continues (or a fresh one), the folder cleaned of temporary leftovers.

    Raises:
        ConfigError: the folder holds shards of another config, version or input files (without
            ``overwrite``).
    """
    ensure_out_dir(out_dir)
    fresh = Manifest(
        config_hash=config.config_hash(),
        priorkit_version=priorkit.__version__,
        schema_version=SCHEMA_VERSION,
        inputs=run_inputs(config),
    )
    for tmp in out_dir.glob(".*.tmp-*"):
        tmp.unlink()  # leftovers of a killed run (this run holds the lock: no other is writing)
    if not (out_dir / MANIFEST_NAME).exists() and not (out_dir / LEGACY_MANIFEST_NAME).exists():
        return fresh
    if overwrite:
        try:
            old_names = list(load_manifest(out_dir).shards)
        except ShardError:
            log.warning("%s: the old manifest is unreadable; its shards are replaced as they are rewritten", out_dir)
            old_names = []
        for name in old_names:
            (out_dir / name).unlink(missing_ok=True)
        fresh.save(out_dir)  # never a manifest listing shards that are gone
        return fresh
    old = load_manifest(out_dir)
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


def shard_status(manifest: Manifest, out_dir: Path, log_id: str, shard_index: int, formats: Sequence[str]) -> str:
    """Whether a shard must be (re)written: "done", "missing", "damaged" (a file's size or sha256 does
    not match its entry) or "incomplete" (frames lack a prior that a fetch can now supply).

    Hashing a 1,000-frame shard takes milliseconds (sha256 reads at about 1 GB/s); a damaged shard is
    never trusted.
    """
    stem = shard_stem(log_id, shard_index)
    for fmt in formats:
        entry = manifest.shards.get(f"{stem}.{fmt}")
        path = out_dir / f"{stem}.{fmt}"
        if entry is None or not path.exists():
            return "missing"
        if path.stat().st_size != entry.bytes or sha256_of_file(path) != entry.sha256:
            return "damaged"
        if incomplete_reasons(entry, FETCH_REASONS):
            return "incomplete"
    return "done"


def twin_source(
    manifest: Manifest, out_dir: Path, log_id: str, shard_index: int, formats: Sequence[str]
) -> tuple[ShardEntry, list[str]] | None:
    """The finished file of a shard from which its missing formats can be written, and those formats.

    A shard listed in one format (say Parquet) whose file is whole (size and sha256 as in the manifest)
    and complete (no prior absent for want of a fetch), but whose other configured formats are missing,
    needs no extraction: its twin is converted from that file (:func:`write_twin`). Parquet is preferred
    as the source. None where no format is finished, or none is missing.
    """
    stem = shard_stem(log_id, shard_index)
    finished, missing = [], []
    for fmt in sorted(set(formats) | {e.format for e in manifest.shards.values() if e.name.startswith(stem + ".")},
                      key=lambda f: f != "parquet"):
        entry = manifest.shards.get(f"{stem}.{fmt}")
        path = out_dir / f"{stem}.{fmt}"
        if entry is None or not path.exists():
            if fmt in formats:
                missing.append(fmt)
        elif path.stat().st_size == entry.bytes and sha256_of_file(path) == entry.sha256 and not incomplete_reasons(entry, FETCH_REASONS):
            finished.append(entry)
    return (finished[0], missing) if finished and missing else None


def write_twin(out_dir: Path, source: ShardEntry, fmt: str) -> ShardEntry:
    """Write a finished shard again in another format, from its verified file (no extraction).

    The MCAP twin of a Parquet shard (or the Parquet twin of an MCAP one) holds the same rows and the
    same priorkit metadata, so it is the file an extract writing both formats would have written.

    Raises:
        ShardError: the source file cannot be read.
    """
    from priorkit.shards.mcap import read_mcap_shard, write_mcap_shard
    from priorkit.shards.parquet import read_parquet_shard, write_parquet_shard

    src = out_dir / source.name
    table, metadata = read_parquet_shard(src) if source.format == "parquet" else read_mcap_shard(src)
    path = out_dir / f"{shard_stem(source.log_id, source.shard_index)}.{fmt}"
    if fmt == "parquet":
        write_parquet_shard(table, path)
    elif fmt == "mcap":
        write_mcap_shard(table, metadata, path)
    else:  # pragma: no cover - OutputConfig allows only these two
        raise ShardError(f"unknown shard format {fmt!r}")
    return ShardEntry(
        name=path.name,
        format=fmt,
        log_id=source.log_id,
        shard_index=source.shard_index,
        frames=source.frames,
        sha256=sha256_of_file(path),
        bytes=path.stat().st_size,
        first_frame_index=source.first_frame_index,
        last_frame_index=source.last_frame_index,
        presence=source.presence,
    )


def adopt_shards(manifest: Manifest, out_dir: Path, config_hash: str, log_id: str, shard_indices: Sequence[int], formats: Sequence[str]) -> list[str]:
    """List finished shards of a log that are on disk but not in the manifest, where they belong.

    A driver killed between a worker's rename and the manifest's save leaves such files. One is adopted
    when its embedded metadata names this config hash, this log and the shard index of its name, and it
    decodes whole; the rest are left for the run to rewrite. Returns the adopted file names.
    """
    adopted = []
    for shard_index in shard_indices:
        stem = shard_stem(log_id, shard_index)
        for fmt in formats:
            name = f"{stem}.{fmt}"
            path = out_dir / name
            if name in manifest.shards or not path.is_file():
                continue
            entry = _entry_from_file(path, fmt, config_hash, log_id, shard_index)
            if entry is not None:
                manifest.add(entry)
                adopted.append(name)
    return adopted


def _entry_from_file(path: Path, fmt: str, config_hash: str, log_id: str, shard_index: int) -> ShardEntry | None:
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
        name=path.name,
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
