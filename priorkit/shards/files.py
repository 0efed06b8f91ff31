"""Atomic file writes and checksums: a shard or manifest is either whole under its name or not there."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["atomic_write_bytes", "temporary_path", "commit_temporary", "sha256_of_file"]


def temporary_path(path: Path) -> Path:
    """A hidden sibling name to write ``path`` under before it is complete."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def commit_temporary(tmp: Path, path: Path) -> None:
    """fsync a completed temporary file and rename it into place (atomic on POSIX)."""
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and an atomic rename."""
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        commit_temporary(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def sha256_of_file(path: Path, chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(chunk_bytes):
            h.update(chunk)
    return h.hexdigest()
