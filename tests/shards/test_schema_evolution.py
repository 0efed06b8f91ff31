"""Schema versions: a newer minor (a new column) reads everywhere; another major is refused clearly.
And the committed reference page is the generated one."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pyarrow as pa
import pytest

from priorkit.errors import SchemaError
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import MANIFEST_NAME
from priorkit.shards.mcap import read_mcap_layout, read_mcap_shard, write_mcap_shard
from priorkit.shards.parquet import read_parquet_shard, write_parquet_shard
from priorkit.shards.schema import METADATA_KEY, SCHEMA_VERSION, arrow_schema, records_to_table, schema_markdown
from priorkit.shards.validate import validate_dir

REPO = Path(__file__).resolve().parents[2]


def _with_version(md: dict, version: str) -> dict:
    out = copy.deepcopy(md)
    out["schema"]["version"] = version
    return out


def _rewrite_dir(src: Path, dst: Path, version: str, extra_column: bool) -> Path:
    """A copy of a shard folder whose shards (and manifest) claim ``version``; optionally with a new column."""
    import shutil

    shutil.copytree(src, dst)
    manifest = json.loads((dst / MANIFEST_NAME).read_text())
    manifest["schema_version"] = version
    for entry in manifest["shards"]:
        path = dst / entry["name"]
        if entry["format"] == "parquet":
            table, md = read_parquet_shard(path)
        else:
            table, md = read_mcap_shard(path)
        md = _with_version(md, version)
        if entry["format"] == "parquet":
            if extra_column:
                table = table.append_column("lane_count", pa.array(range(table.num_rows), pa.int16()))
            table = table.replace_schema_metadata({METADATA_KEY: json.dumps(md, sort_keys=True).encode()})
            write_parquet_shard(table, path)
        else:
            write_mcap_shard(table, md, path)
        entry["sha256"], entry["bytes"] = sha256_of_file(path), path.stat().st_size
    (dst / MANIFEST_NAME).write_text(json.dumps(manifest))
    return dst


def _newer(minor: bool) -> str:
    major, m = (int(x) for x in SCHEMA_VERSION.split("."))
    return f"{major}.{m + 7}" if minor else f"{major + 1}.0"


def test_newer_minor_with_a_new_column_reads(synthetic_dir: Path, tmp_path: Path) -> None:
    out = _rewrite_dir(synthetic_dir, tmp_path / "out", _newer(minor=True), extra_column=True)
    table, md = read_parquet_shard(out / "log-a-00000.parquet")
    assert md["schema"]["version"] == _newer(minor=True)
    assert "lane_count" in table.column_names
    table, md = read_mcap_shard(out / "log-a-00000.mcap")
    assert md["schema"]["version"] == _newer(minor=True) and table.num_rows == 100
    report = validate_dir(out)
    assert report.ok, report.lines()


@pytest.mark.parametrize("fmt", ["parquet", "mcap"])
def test_newer_major_is_refused_with_a_clear_error(synthetic_dir: Path, tmp_path: Path, fmt: str) -> None:
    version = _newer(minor=False)
    out = _rewrite_dir(synthetic_dir, tmp_path / "out", version, extra_column=False)
    path = out / f"log-b-00000.{fmt}"
    read = read_parquet_shard if fmt == "parquet" else read_mcap_shard
    with pytest.raises(SchemaError) as info:
        read(path)
    message = str(info.value)
    assert str(path) in message and f"v{version}" in message and "re-extract" in message
    if fmt == "mcap":
        with pytest.raises(SchemaError, match="log-b-00000.mcap"):
            read_mcap_layout(path)
    report = validate_dir(out)
    kinds = {(Path(p.path).name, p.kind) for p in report.problems}
    assert (Path(MANIFEST_NAME).name, "schema") in kinds and ("log-b-00000.mcap", "schema") in kinds
    assert ("log-a-00000.parquet", "schema") in kinds


def test_mcap_of_a_table_without_metadata_is_refused(tmp_path: Path, shardgen) -> None:
    from mcap.writer import Writer

    with open(tmp_path / "plain.mcap", "wb") as fh:  # a valid MCAP that priorkit did not write
        w = Writer(fh)
        w.start()
        w.finish()
    with pytest.raises(SchemaError, match="no priorkit metadata"):
        read_mcap_shard(tmp_path / "plain.mcap")
    records = shardgen.make_records(3)
    table = records_to_table(records, arrow_schema(shardgen.P))  # no metadata
    pq_path = tmp_path / "bare.parquet"
    write_parquet_shard(table, pq_path)
    with pytest.raises(SchemaError, match="no priorkit metadata"):
        read_parquet_shard(pq_path)


def test_committed_schema_page_is_the_generated_one() -> None:
    committed = (REPO / "docs" / "schema.md").read_text(encoding="utf-8")
    assert committed == schema_markdown() + "\n", "regenerate: python -m priorkit.shards.schema > docs/schema.md"
