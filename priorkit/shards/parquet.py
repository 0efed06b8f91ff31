"""Parquet shards: one row per frame, schema v1, priorkit metadata in the Arrow key-value metadata."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from priorkit.errors import ShardError
from priorkit.shards.files import commit_temporary, temporary_path
from priorkit.shards.schema import read_metadata

__all__ = ["write_parquet_shard", "read_parquet_shard", "ROW_GROUP_FRAMES"]

#: Frames per Parquet row group: the unit of random access for the Dataset.
ROW_GROUP_FRAMES = 64


def write_parquet_shard(table: pa.Table, path: Path, row_group_frames: int = ROW_GROUP_FRAMES) -> None:
    """Write a shard atomically (temporary name, then rename), zstd-compressed.

    Only the small string columns are dictionary-encoded (images are already compressed); every page
    carries a CRC, so a reader that decodes a damaged shard says so.
    """
    tmp = temporary_path(path)
    try:
        pq.write_table(
            table,
            tmp,
            row_group_size=row_group_frames,
            compression="zstd",
            use_dictionary=["log_id", "frame_source", "split"],
            write_statistics=["log_id", "frame_index", "timestamp_ns"],
            write_page_checksum=True,
        )
        commit_temporary(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_parquet_shard(
    path: Any, columns: list[str] | None = None, where: str | None = None, missing_ok: bool = False
) -> tuple[pa.Table, dict[str, Any]]:
    """Read a shard and its version-checked priorkit metadata, checking every page's CRC as it decodes.

    ``path``: a local path or an open seekable file (a remote object); ``where``: its name in messages;
    ``missing_ok``: leave out requested ``columns`` the shard lacks (an older schema version's shard).

    Raises:
        ShardError: the file is missing, truncated, not Parquet, or a page fails its checksum.
        SchemaError: it is not a priorkit shard or has another major schema version.
    """
    where = where or str(path)
    try:
        pf = pq.ParquetFile(path, page_checksum_verification=True)
        md = read_metadata(pf.schema_arrow, where)
        if columns is not None and missing_ok:
            names = set(pf.schema_arrow.names)
            columns = [c for c in columns if c in names]
        table = pf.read(columns=columns)
    except (pa.ArrowInvalid, OSError) as exc:
        raise ShardError(f"shard {where} cannot be read ({exc}); run `priorkit validate` on its folder") from None
    return table, md
