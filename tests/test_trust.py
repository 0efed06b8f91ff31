"""Runs a data engineer can trust: one run per output folder, damaged shards never trusted, nothing
finished lost or redone, the output format not part of what the priors are (issue "trustworthy runs")."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from priorkit import extract, load_config
from priorkit.cli import app
from priorkit.config import OutputConfig
from priorkit.errors import LockedError
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import LEGACY_MANIFEST_NAME, MANIFEST_NAME, load_manifest
from priorkit.shards.validate import validate_dir
from priorkit.storage import LOCK_NAME

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples/pittsburgh/demo.toml"
runner = CliRunner()


def _hold_lock(out: Path) -> subprocess.Popen:
    """Another process holding ``out``'s lock (as a running extract does) until it is killed."""
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from priorkit.storage import OutputLock; "
         f"OutputLock(__import__('pathlib').Path({str(out)!r})).acquire(); print('held', flush=True); time.sleep(120)"],
        stdout=subprocess.PIPE, text=True,
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_run_into_a_held_folder_fails_at_once_and_removes_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    holder = _hold_lock(out)
    try:
        in_flight = out / ".adcf7d18-0510-35b0-a2fa-b4cea13a6d76-00000.parquet.tmp-999999"
        in_flight.write_bytes(b"another run's shard, half written")
        t = time.perf_counter()
        with pytest.raises(LockedError, match=f"pid {holder.pid} on host {socket.gethostname()}"):
            extract(load_config(DEMO), out)
        assert time.perf_counter() - t < 5.0
        assert in_flight.exists() and not list(out.glob("*.parquet")) and not (out / MANIFEST_NAME).exists()
        result = runner.invoke(app, ["extract", str(DEMO), "--out", str(out)])
        assert result.exit_code == 1
        line = result.output.strip()
        assert f"pid {holder.pid}" in line.replace("\n", "") and "in use by another priorkit run" in line.replace("\n", "")
    finally:
        holder.kill()  # kill -9: the kernel drops the lock with the process
        holder.wait()
    # No stale lock: the next run goes ahead (and, holding the lock, clears the dead run's leftovers).
    report = extract(load_config(DEMO), out)
    assert report.ok and len(report.written) == 2
    assert not in_flight.exists() and (out / LOCK_NAME).exists()
    assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_two_runs_of_different_configs_started_together_never_mix(tmp_path):
    other = tmp_path / "other.toml"
    other.write_text(DEMO.read_text().replace('rate_hz = 10.0', 'rate_hz = 5.0').replace('"data/', f'"{DEMO.parent}/data/'))
    out = tmp_path / "out"
    cmd = [str(Path(sys.executable).parent / "priorkit"), "extract"]
    procs = [subprocess.Popen([*cmd, str(c), "--out", str(out), "-q"], stderr=subprocess.PIPE, text=True) for c in (DEMO, other)]
    results = [(p.wait(), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    # One wins; the other fails (the folder is in use, or already holds the winner's config), never both 0.
    assert codes == [0, 1], results
    loser = next(msg for code, msg in results if code == 1)
    assert "in use by another priorkit run" in loser or "another config" in loser
    assert validate_dir(out).ok


def test_a_damaged_shard_is_found_and_extracted_again(tmp_path):
    cfg = load_config(DEMO)
    extract(cfg, tmp_path)
    name = sorted(load_manifest(tmp_path).shards)[0]
    path = tmp_path / name
    good = sha256_of_file(path)
    # Flip one byte inside a data page of the hd_points column (same size).
    pf = pq.ParquetFile(path)
    col = pf.schema_arrow.names.index("hd_points")
    offset = pf.metadata.row_group(0).column(col).data_page_offset + 40
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))
    # A reader that checks page checksums fails loudly, and so does validate.
    with pytest.raises(OSError):
        pq.ParquetFile(path, page_checksum_verification=True).read()
    assert not validate_dir(tmp_path).ok
    assert runner.invoke(app, ["validate", str(tmp_path)]).exit_code == 1
    # A plain rerun does not trust it: it says so and extracts it again, byte for byte as before.
    result = runner.invoke(app, ["extract", str(DEMO), "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "re-extracted damaged 1" in result.output and "skipped 1" in result.output
    assert sha256_of_file(path) == good
    assert validate_dir(tmp_path).ok


def test_finished_shards_left_out_of_the_manifest_are_adopted_not_redone(tmp_path):
    cfg = load_config(DEMO)
    extract(cfg, tmp_path)
    manifest = load_manifest(tmp_path)
    lost = sorted(manifest.shards)[1]
    del manifest.shards[lost]  # as if the driver died between a worker's rename and the manifest's save
    manifest.save(tmp_path)
    mtime = (tmp_path / lost).stat().st_mtime_ns
    report = extract(cfg, tmp_path)
    assert report.adopted == [lost] and report.written == [] and len(report.skipped) == 2
    assert (tmp_path / lost).stat().st_mtime_ns == mtime
    assert load_manifest(tmp_path).shards[lost].sha256 == sha256_of_file(tmp_path / lost)
    assert validate_dir(tmp_path).ok


def test_a_shard_of_another_config_is_not_adopted(tmp_path):
    other = load_config(DEMO)
    other = other.replace(sd=dataclasses.replace(other.sd, line_width_m=3.0))
    extract(other, tmp_path / "a")
    cfg = load_config(DEMO)
    extract(cfg, tmp_path / "b")
    manifest = load_manifest(tmp_path / "b")
    name = sorted(manifest.shards)[0]
    del manifest.shards[name]
    manifest.save(tmp_path / "b")
    (tmp_path / "b" / name).write_bytes((tmp_path / "a" / name).read_bytes())
    report = extract(cfg, tmp_path / "b")
    assert report.adopted == [] and [e.name for e in report.written] == [name]
    assert json.loads(pq.read_schema(tmp_path / "b" / name).metadata[b"priorkit"])["config_hash"] == cfg.config_hash()


def test_the_output_format_is_not_part_of_the_config_hash(tmp_path):
    cfg = load_config(DEMO)
    both = cfg.replace(output=OutputConfig(format=("parquet", "mcap"), frames_per_shard=cfg.output.frames_per_shard))
    assert cfg.config_hash() == both.config_hash()
    extract(cfg, tmp_path)
    parquet = {n: sha256_of_file(tmp_path / n) for n in load_manifest(tmp_path).shards}
    # Adding MCAP to a Parquet output is the same run: no "another config", the Parquet bytes unchanged.
    # Nothing is extracted again: each MCAP file is converted from its finished Parquet shard.
    report = extract(both, tmp_path)
    assert report.ok and report.written == [] and sorted(e.format for e in report.converted) == ["mcap", "mcap"]
    assert {n: sha256_of_file(tmp_path / n) for n in parquet} == parquet
    assert validate_dir(tmp_path).ok


def test_a_round_1_manifest_is_still_read_and_replaced(tmp_path):
    cfg = load_config(DEMO)
    extract(cfg, tmp_path)
    (tmp_path / MANIFEST_NAME).rename(tmp_path / LEGACY_MANIFEST_NAME)
    report = extract(cfg, tmp_path)
    assert len(report.skipped) == 2 and report.written == []
    assert (tmp_path / MANIFEST_NAME).exists() and not (tmp_path / LEGACY_MANIFEST_NAME).exists()


def test_every_parquet_reader_opens_the_output_folder(tmp_path):
    import duckdb
    import pandas as pd

    extract(load_config(DEMO), tmp_path)
    assert pq.read_table(tmp_path).num_rows == 160
    assert len(pd.read_parquet(tmp_path)) == 160
    assert duckdb.sql(f"select count(*) from read_parquet('{tmp_path}/*.parquet')").fetchall() == [(160,)]
