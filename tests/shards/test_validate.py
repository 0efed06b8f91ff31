"""``validate_dir``: shards against the manifest and the schema; missing, corrupt and foreign files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from priorkit.shards.manifest import MANIFEST_NAME, load_manifest
from priorkit.shards.validate import validate_dir


def _kinds(report) -> dict[str, str]:
    return {Path(p.path).name: p.kind for p in report.problems}


def test_real_demo_and_synthetic_folders_validate(demo_dir: Path, synthetic_dir: Path) -> None:
    report = validate_dir(demo_dir)
    assert report.ok, report.lines()
    assert report.shards_checked == 2 and report.frames_checked == 160
    assert report.summary().endswith(": ok")
    report = validate_dir(synthetic_dir)
    assert report.ok, report.lines()
    assert report.shards_checked == 6  # 3 shards x (parquet, mcap)
    assert report.frames_checked == 2 * 170


@pytest.mark.parametrize("fmt", ["parquet", "mcap"])
@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_damaged_shard_is_corrupt(synthetic_dir: Path, tmp_path: Path, shardgen, fmt: str, damage: str) -> None:
    out = shardgen.copy_dir(synthetic_dir, tmp_path / "out")
    victim = out / f"log-a-00000.{fmt}"
    if damage == "flip":
        shardgen.flip_bytes(victim, at=0.4, count=16)
    else:
        shardgen.truncate(victim, 0.5)
    report = validate_dir(out)
    assert not report.ok
    assert _kinds(report) == {victim.name: "corrupt"}
    message = next(str(p) for p in report.problems)
    assert str(victim) in message and "rerun `priorkit extract" in message
    # the size / sha256 check alone finds it too
    assert _kinds(validate_dir(out, deep=False)) == {victim.name: "corrupt"}


def test_missing_foreign_and_leftover_files(synthetic_dir: Path, tmp_path: Path) -> None:
    out = Path(tmp_path / "out")
    import shutil

    shutil.copytree(synthetic_dir, out)
    (out / "log-b-00000.mcap").unlink()
    (out / "stranger.parquet").write_bytes(b"PAR1 not really")
    (out / ".log-a-00001.parquet.tmp-4242").write_bytes(b"half")
    (out / "notes").mkdir()
    report = validate_dir(out)
    assert _kinds(report) == {
        "log-b-00000.mcap": "missing",
        "stranger.parquet": "foreign",
        ".log-a-00001.parquet.tmp-4242": "leftover",
        "notes": "foreign",
    }
    assert [p.kind for p in report.problems] == ["missing", "foreign", "foreign", "leftover"]
    assert all(str(out) in p.path for p in report.problems)


def test_manifest_mismatches_and_failures(synthetic_dir: Path, tmp_path: Path, shardgen) -> None:
    out = shardgen.copy_dir(synthetic_dir, tmp_path / "out")
    data = json.loads((out / MANIFEST_NAME).read_text())
    for s in data["shards"]:
        if s["name"] == "log-a-00001.parquet":
            s["frames"] = 31  # wrong count (sha still right)
        if s["name"] == "log-b-00000.parquet":
            s["log_id"] = "log-z"
    data["failures"] = [{"what": "log log-c", "error": "LogError: no rows"}]
    (out / MANIFEST_NAME).write_text(json.dumps(data))
    report = validate_dir(out)
    msgs = [str(p) for p in report.problems]
    assert report.problems[0].kind == "failure" and "log log-c" in msgs[0]
    assert any("log-a-00001.parquet" in m and "holds 30 frames, the manifest says 31" in m for m in msgs)
    assert any("log-a-00001" in m and "different frame counts" in m for m in msgs)
    assert any("log-b-00000.parquet" in m and "'log-z'" in m for m in msgs)


def test_no_manifest_or_no_folder(tmp_path: Path) -> None:
    report = validate_dir(tmp_path / "nope")
    assert not report.ok and report.problems[0].kind == "missing"
    (tmp_path / "empty").mkdir()
    report = validate_dir(tmp_path / "empty")
    assert [p.kind for p in report.problems] == ["manifest"]
    assert "priorkit extract" in report.problems[0].message
    (tmp_path / "empty" / MANIFEST_NAME).parent.mkdir()
    (tmp_path / "empty" / MANIFEST_NAME).write_text("{not json")
    assert [p.kind for p in validate_dir(tmp_path / "empty").problems] == ["manifest"]


def test_manifest_entries_match_load_manifest(synthetic_dir: Path) -> None:
    """The fixture writes manifests that the real loader reads (names, formats)."""
    m = load_manifest(synthetic_dir)
    assert {e.format for e in m.shards.values()} == {"parquet", "mcap"}
