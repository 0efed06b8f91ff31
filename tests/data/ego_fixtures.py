"""Helpers shared by the ego-state tests and ``benchmarks/bench_ego_state.py``: the synthetic nuScenes
writer, and an output folder rewritten as schema v1.0 (as priorkit 0.1 wrote it)."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path
from types import ModuleType

import pyarrow.parquet as pq

from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import MANIFEST_NAME
from priorkit.shards.parquet import write_parquet_shard
from priorkit.shards.schema import METADATA_KEY, arrow_schema

DATA = Path(__file__).resolve().parent


def make_nuscenes_module() -> ModuleType:
    """``tests/data/nuscenes/make_nuscenes.py``, which writes the synthetic nuScenes tables."""
    spec = importlib.util.spec_from_file_location("make_nuscenes", DATA / "nuscenes" / "make_nuscenes.py")
    assert spec is not None and spec.loader is not None
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    return mk


def as_v1_0(src: Path, dst: Path) -> Path:
    """A copy of the output folder ``src`` at ``dst``, its shards rewritten with schema v1.0's columns and
    version, and its manifest's checksums updated."""
    shutil.copytree(src, dst)
    manifest = json.loads((dst / MANIFEST_NAME).read_text())
    manifest["schema_version"] = "1.0"
    for entry in manifest["shards"]:
        path = dst / entry["name"]
        table = pq.read_table(path)
        md = json.loads(table.schema.metadata[METADATA_KEY])
        md["schema"]["version"] = "1.0"
        old = arrow_schema(int(md["window"]["points_per_polyline"]), md, version="1.0")
        write_parquet_shard(table.select(old.names).cast(old), path)
        entry["sha256"], entry["bytes"] = sha256_of_file(path), path.stat().st_size
    (dst / MANIFEST_NAME).write_text(json.dumps(manifest))
    return dst
