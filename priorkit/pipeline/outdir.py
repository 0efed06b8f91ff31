"""The output folder's bookkeeping: its manifest prepared for a run, input fingerprints, finished shards.

A rerun with the same config and inputs skips the shards its manifest lists; another config, another
priorkit version or changed input files are refused (``--overwrite`` redoes everything).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import priorkit
from priorkit.config import RunConfig
from priorkit.errors import ConfigError, ShardError
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import MANIFEST_NAME, Manifest, load_manifest, shard_stem
from priorkit.shards.schema import SCHEMA_VERSION
from priorkit.sources.logs import LogFrames

__all__ = ["prepare_out_dir", "run_inputs", "log_inputs", "shard_done", "fingerprint"]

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
        return {f"osm:{config.sd.osm.name}": fingerprint(config.sd.osm)}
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


def prepare_out_dir(out_dir: Path, config: RunConfig, overwrite: bool) -> Manifest:
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} is a file; pass a folder (it is created if missing)")
    out_dir.mkdir(parents=True, exist_ok=True)
    fresh = Manifest(
        config_hash=config.config_hash(),
        priorkit_version=priorkit.__version__,
        schema_version=SCHEMA_VERSION,
        inputs=run_inputs(config),
    )
    for tmp in out_dir.glob(".*.tmp-*"):
        tmp.unlink()  # leftovers of a killed run: never complete, never listed
    if not (out_dir / MANIFEST_NAME).exists():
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


def shard_done(manifest: Manifest, out_dir: Path, log_id: str, shard_index: int, formats: Sequence[str]) -> bool:
    stem = shard_stem(log_id, shard_index)
    for fmt in formats:
        entry = manifest.shards.get(f"{stem}.{fmt}")
        path = out_dir / f"{stem}.{fmt}"
        if entry is None or not path.exists() or path.stat().st_size != entry.bytes:
            return False
    return True
