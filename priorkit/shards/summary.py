"""Summaries of an output folder (``priorkit inspect``) and lookup of one frame (``priorkit render``).

Both read the Parquet file of each shard, or its MCAP twin where a run wrote MCAP only.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from priorkit.errors import ShardError
from priorkit.shards.manifest import load_manifest, output_folder
from priorkit.shards.parquet import read_parquet_shard
from priorkit.storage import Location, is_uri
from priorkit.shards.schema import PRESENCE_FIELDS, FrameRecord, table_to_records

__all__ = ["summarize", "find_frame"]

_SUMMARY_COLUMNS = ["log_id", "frame_source", "split", "sd_class", "hd_class", "gt_class", "present", "absent_reason"]


def _folder(out_dir: "str | Path | Location") -> "Location":
    """The output folder (a path or a URI), also where its manifest file was given
    (``inspect out/demo/__priorkit__/manifest.json``, or an older layout's ``out/demo/_manifest.json``)."""
    if isinstance(out_dir, Location):
        return out_dir
    return Location(str(output_folder(out_dir if is_uri(str(out_dir)) else Path(out_dir))))


def _manifest(where: "Location") -> Any:
    return load_manifest(where.local_path if where.is_local else where)


def _shards(manifest: Any) -> list[str]:
    """One file name per shard: the Parquet one, or the MCAP one where the run wrote MCAP only."""
    stems: dict[str, str] = {}
    for name, entry in sorted(manifest.shards.items()):
        stem = name.rsplit("/", 1)[-1].rsplit(".", 1)[0]
        if entry.format == "parquet" or stem not in stems:
            stems[stem] = name
    return [stems[s] for s in sorted(stems)]


def _read_shard(
    where: "Location", name: str, columns: list[str] | None = None, missing_ok: bool = False
) -> tuple[pa.Table, dict[str, Any]]:
    """One shard's ``columns`` (all: None) and metadata; ``missing_ok`` leaves out columns it lacks."""
    if name.endswith(".mcap"):
        from priorkit.shards.mcap import read_mcap_shard

        with where.reading(name) as path:
            table, md = read_mcap_shard(path)
        if columns and missing_ok:
            columns = [c for c in columns if c in table.column_names]
        return (table.select(columns) if columns else table), md
    source = where.source(name)
    try:
        return read_parquet_shard(source, columns=columns, where=where.display(name), missing_ok=missing_ok)
    finally:
        if not isinstance(source, str):
            source.close()


def _class_counts(column: pa.ChunkedArray) -> dict[int, int]:
    flat = pc.list_flatten(column).to_numpy(zero_copy_only=False).astype(np.int64)
    return {k: int(v) for k, v in enumerate(np.bincount(flat)) if v}


def summarize(out_dir: str | Path, classes: bool = True) -> dict[str, Any]:
    """Frames, logs, presence per prior with absence reasons, polylines per class, window, CRS, versions.

    Reads the Parquet shards listed in the manifest (only the small columns). ``out_dir`` may also be its
    manifest file. ``classes=False`` leaves out the polylines per class (``{}``; the class columns are the
    costly part, and the dataset card needs none of them).
    """
    out_dir = _folder(out_dir)
    manifest = _manifest(out_dir)
    shards = _shards(manifest)
    presence: dict[str, Counter[str]] = {p: Counter() for p in PRESENCE_FIELDS}
    sd_classes: Counter[int] = Counter()
    element_classes: dict[str, Counter[int]] = {"hd": Counter(), "gt": Counter()}
    splits: Counter[str] = Counter()
    sources: Counter[str] = Counter()
    logs: Counter[str] = Counter()
    metadata: dict[str, Any] = {}
    crs: dict[str, Any] = {}
    ego: Counter[str] = Counter()  # the ego state (schema 1.1): present, or absent with the reason
    zero_sd = 0
    for path in shards:
        columns = _SUMMARY_COLUMNS if classes else [c for c in _SUMMARY_COLUMNS if not c.endswith("_class")]
        table, md = _read_shard(out_dir, path, columns=columns + ["ego_absent_reason"], missing_ok=True)
        metadata = metadata or md
        if "ego_absent_reason" in table.column_names:
            ego.update("present" if r is None else f"absent: {r}" for r in table.column("ego_absent_reason").to_pylist())
        else:
            ego["absent: shards of schema v1.0"] += table.num_rows
        crs[md["log_id"]] = md["crs"]
        logs.update(table.column("log_id").to_pylist())
        splits.update("none" if s is None else str(s) for s in table.column("split").to_pylist())
        sources.update(table.column("frame_source").to_pylist())
        present = table.column("present")
        reasons = table.column("absent_reason")
        for p in PRESENCE_FIELDS:
            flags = pc.struct_field(present, p).to_pylist()
            why = pc.struct_field(reasons, p).to_pylist()
            for f, r in zip(flags, why):
                presence[p]["present" if f else f"absent: {r}"] += 1
        if not classes:
            continue
        sd_classes.update(_class_counts(table.column("sd_class")))
        sd_present = np.asarray(pc.struct_field(present, "sd").to_pylist(), dtype=bool)
        sd_counts = pc.list_value_length(table.column("sd_class")).to_numpy(zero_copy_only=False)
        zero_sd += int((sd_present & (sd_counts == 0)).sum())
        for name in ("hd", "gt"):
            element_classes[name].update(_class_counts(table.column(f"{name}_class")))
    sd_names = metadata.get("sd_classes", {}).get("names", [])
    el_names = metadata.get("element_classes", {}).get("names", [])
    return {
        "dir": str(out_dir),
        "frames": sum(logs.values()),
        "logs": dict(logs),
        "shards": len(shards),
        "formats": sorted({e.format for e in manifest.shards.values()}),
        "schema_version": manifest.schema_version,
        "priorkit_version": manifest.priorkit_version,
        "config_hash": manifest.config_hash,
        "splits": dict(splits),
        "frame_sources": dict(sources),
        "presence": {p: dict(c) for p, c in presence.items()},
        "ego_state": dict(ego),
        "sd_frames_with_no_road": zero_sd,
        "sd_polylines_per_class": {sd_names[k] if k < len(sd_names) else str(k): v for k, v in sorted(sd_classes.items())},
        "hd_polylines_per_class": {
            el_names[k] if k < len(el_names) else str(k): v for k, v in sorted(element_classes["hd"].items())
        },
        "gt_elements_per_class": {
            el_names[k] if k < len(el_names) else str(k): v for k, v in sorted(element_classes["gt"].items())
        },
        "window": metadata.get("window"),
        "crs": crs,
        "sources": metadata.get("sources"),
        "attribution": metadata.get("attribution", []),
        "failures": manifest.failures,
    }


def _ranges(manifest: Any, log_id: str | None) -> str:
    spans = sorted({(e.first_frame_index, e.last_frame_index) for e in manifest.shards.values() if e.log_id == log_id})
    return ", ".join(f"{a}..{b}" for a, b in spans[:8]) + (" ..." if len(spans) > 8 else "") if spans else "none"


def find_frame(out_dir: str | Path, frame_index: int, log_id: str | None = None) -> tuple[FrameRecord, dict[str, Any]]:
    """The record (and shard metadata) of one frame, by ``frame_index`` within its log.

    Raises:
        ShardError: no such frame, or several logs hold one and ``log_id`` was not given.
    """
    out_dir = _folder(out_dir)
    manifest = _manifest(out_dir)
    log_ids = sorted({e.log_id for e in manifest.shards.values()})
    if log_id is None:
        if len(log_ids) > 1:
            raise ShardError(
                f"{out_dir} holds {len(log_ids)} logs; pass --log with one of: {', '.join(log_ids[:10])}"
                + (" ..." if len(log_ids) > 10 else "")
            )
        log_id = log_ids[0] if log_ids else None
    elif log_id not in log_ids:
        raise ShardError(
            f"{out_dir} holds no log {log_id!r}; its logs: {', '.join(log_ids[:10])}" + (" ..." if len(log_ids) > 10 else "")
        )
    for path in _shards(manifest):
        entry = manifest.shards[path]
        if entry.log_id != log_id or not entry.first_frame_index <= frame_index <= entry.last_frame_index:
            continue
        table, md = _read_shard(out_dir, path)
        rows = table.filter(pc.equal(table.column("frame_index"), pa.scalar(frame_index, pa.int32())))
        if rows.num_rows:
            enc = (md.get("sources", {}).get("satellite", {}) or {}).get("encoding")
            return table_to_records(rows, enc)[0], md
    raise ShardError(f"{out_dir}: log {log_id} has no frame {frame_index}; its shards hold frames {_ranges(manifest, log_id)}")
