"""The output folder as a published dataset: ``__priorkit__/dataset_card.md`` (written by extract, printed by
``priorkit inspect --card``, parsed by huggingface_hub as a dataset card), and the folder as ``priorkit
extract --format parquet,mcap`` writes it opened as one Parquet dataset, with no option, by pyarrow, pandas,
DuckDB and Hugging Face ``datasets`` (offline); folders of the older layouts (``_manifest.json`` or 0.1's
``manifest.json`` at the top) still read, and moved to the new layout by a rerun."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import priorkit
from priorkit.cli import app
from priorkit.shards.card import CARD_NAME, licence_ids, render_card
from priorkit.shards.files import temporary_path
from priorkit.shards.manifest import MANIFEST_NAME, MCAP_DIR, META_DIR, PREVIOUS_MANIFEST_NAMES, load_manifest
from priorkit.shards.validate import validate_dir

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "pittsburgh" / "demo.toml"
runner = CliRunner()


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo as the CLI writes it with both formats (the card included)."""
    out = tmp_path_factory.mktemp("card") / "out"
    result = runner.invoke(app, ["extract", str(DEMO), "--out", str(out), "--format", "parquet,mcap", "-q"])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def parquet_only(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("parquet") / "out"
    assert priorkit.extract(priorkit.load_config(DEMO), out).ok
    return out


def test_extract_writes_the_card_and_the_folder_still_validates(demo: Path) -> None:
    card = (demo / CARD_NAME).read_text(encoding="utf-8")
    assert card == render_card(demo)
    config_hash = priorkit.load_config(DEMO).config_hash()
    assert f"`{config_hash}`" in card and "frame schema | v1.1" in card
    assert "| frames | 160 |" in card
    # presence counts, with the reason of the absent satellite
    assert "| hd | 160 | 0 |" in card and "| satellite | 0 | 160 | not configured (160) |" in card
    assert "Frames with the ego state" in card and ": 160; without: 0" in card
    assert "| null | 160 |" in card  # the demo log has no split
    # sources, licences and attribution
    assert "Map data © OpenStreetMap contributors, ODbL 1.0" in card and "Argoverse 2 data, CC BY-NC-SA 4.0" in card
    assert "pittsburgh.osm.pbf" in card
    assert validate_dir(demo).ok  # the card is no foreign file


def test_front_matter_is_a_hugging_face_dataset_card(demo: Path) -> None:
    from huggingface_hub import DatasetCard

    card = DatasetCard((demo / CARD_NAME).read_text(encoding="utf-8"))
    data = card.data.to_dict()
    assert data["license"] == ["cc-by-nc-sa-4.0", "odbl"]
    assert data["size_categories"] == ["n<1K"]
    assert data["configs"] == [{"config_name": "default", "data_files": "*.parquet"}]
    assert "priorkit" in data["tags"] and data["pretty_name"].startswith("priorkit map priors: 160 frames")


def test_licence_ids() -> None:
    assert licence_ids(["nuScenes data, CC BY-NC-SA 4.0 (Motional)"]) == ["cc-by-nc-sa-4.0"]
    assert licence_ids(["© Mapbox © OpenStreetMap © Maxar", "Map data © OpenStreetMap contributors, ODbL 1.0"]) == ["odbl", "other"]


def test_inspect_card_prints_it(demo: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["inspect", str(demo), "--card"])
    assert result.exit_code == 0, result.output
    assert result.stdout == (demo / CARD_NAME).read_text(encoding="utf-8")
    # a folder written before cards existed: rendered from its shards
    import shutil

    old = tmp_path / "old"
    shutil.copytree(demo, old)
    (old / CARD_NAME).unlink()
    again = runner.invoke(app, ["inspect", str(old), "--card"])
    assert again.exit_code == 0 and again.stdout.startswith("---\npretty_name:")


def _offline_hf(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> str:
    """Hugging Face libraries offline (nothing beyond loopback), with a cache of their own; the cache dir."""
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf-home"))
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf-cache"))
    import datasets.config
    import huggingface_hub.constants

    # Read at import: set them too where another test imported the libraries first.
    monkeypatch.setattr(datasets.config, "HF_DATASETS_OFFLINE", True)
    monkeypatch.setattr(datasets.config, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    return str(tmp_path / "hf-cache")


def _listing(folder: Path) -> list[tuple[str, int]]:
    return sorted((p.relative_to(folder).as_posix(), p.stat().st_size) for p in folder.rglob("*") if p.is_file())


def _assert_every_reader_reads(folder: Path, cache_dir: str) -> None:
    """pyarrow, pandas, DuckDB (glob and folder) and HF datasets open ``folder`` with no option: 160 rows,
    the Parquet shards' rows."""
    import datasets
    import duckdb
    import pandas as pd
    import pyarrow.dataset as ds

    expect = pq.read_table(sorted(folder.glob("*.parquet"))[0])
    before = _listing(folder)
    assert ds.dataset(folder).to_table().num_rows == 160
    assert ds.dataset(str(folder), format="parquet").count_rows() == 160
    assert pq.read_table(folder).num_rows == 160
    frame = pd.read_parquet(folder)
    assert len(frame) == 160 and sorted(frame["frame_index"]) == list(range(160))
    assert duckdb.sql(f"select count(*) from read_parquet('{folder}/*.parquet')").fetchall() == [(160,)]
    assert duckdb.sql(f"select count(*), count(distinct frame_index) from read_parquet('{folder}')").fetchall() == [(160, 160)]
    split = datasets.load_dataset("parquet", data_dir=str(folder), cache_dir=cache_dir)["train"]
    assert split.num_rows == 160
    assert set(expect.column_names) <= set(split.column_names)
    first = split.filter(lambda r: r["frame_index"] == 0)[0]
    assert first["log_id"] == expect.column("log_id")[0].as_py()
    assert first["ego_future"] == expect.column("ego_future")[0].as_py()
    assert first["present"] == expect.column("present")[0].as_py()
    assert sorted(split["frame_index"]) == list(range(160))
    assert _listing(folder) == before  # no reader wrote into the folder


def test_every_reader_opens_the_folder_extract_writes(demo: Path, tmp_path: Path, monkeypatch) -> None:
    """The folder of `extract --format parquet,mcap`: Parquet shards at the top, everything else in
    ``__priorkit__/`` (manifest, card), ``__mcap__/`` (the MCAP twins) or hidden (the lock)."""
    top = sorted(p.name for p in demo.iterdir())
    assert {META_DIR, MCAP_DIR, ".priorkit.lock"} <= set(top)
    assert all(n.endswith(".parquet") for n in top if n not in (META_DIR, MCAP_DIR, ".priorkit.lock")), top
    assert sorted(p.name for p in (demo / META_DIR).iterdir()) == ["dataset_card.md", "manifest.json"]
    assert (demo / CARD_NAME).is_file() and (demo / MANIFEST_NAME).is_file()
    mcap = sorted(p.name for p in (demo / MCAP_DIR).iterdir())
    assert mcap == sorted(p.name.replace(".parquet", ".mcap") for p in demo.glob("*.parquet")) and len(mcap) == 2
    assert not any(name in top for name in PREVIOUS_MANIFEST_NAMES)
    _assert_every_reader_reads(demo, _offline_hf(monkeypatch, tmp_path))
    # The folder form, builder inferred, reads it too.
    import datasets

    assert datasets.load_dataset(str(demo), cache_dir=str(tmp_path / "hf-c2"))["train"].num_rows == 160


def test_leftover_temporary_files_are_skipped_by_every_reader(demo: Path, tmp_path: Path, monkeypatch) -> None:
    """A run killed mid-write leaves ``.NAME.tmp-PID`` files beside the file it wrote: Parquet shards at the
    top, MCAP shards in ``__mcap__/``, the manifest and the card in ``__priorkit__/``. Every reader skips
    them; validate names them; the next extract removes them."""
    out = tmp_path / "out"
    shutil.copytree(demo, out)
    shard = sorted(out.glob("*.parquet"))[0]
    leftovers = [temporary_path(p) for p in (shard, out / MANIFEST_NAME, out / CARD_NAME,
                                              sorted((out / MCAP_DIR).iterdir())[0])]
    for tmp in leftovers:
        tmp.write_bytes(b"half written")
    assert {t.parent.name for t in leftovers} == {out.name, META_DIR, MCAP_DIR}
    _assert_every_reader_reads(out, _offline_hf(monkeypatch, tmp_path))
    report = validate_dir(out)
    assert sorted(Path(p.path) for p in report.problems) == sorted(leftovers)
    assert {p.kind for p in report.problems} == {"leftover"}
    result = runner.invoke(app, ["extract", str(DEMO), "--out", str(out), "--format", "parquet,mcap", "-q"])
    assert result.exit_code == 0, result.output
    assert not any(t.exists() for t in leftovers) and validate_dir(out).ok


def test_validate_still_flags_foreign_files(demo: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(demo, out)
    foreign = [out / "notes.txt", out / META_DIR / "other.json", out / MCAP_DIR / "extra.mcap", out / "_manifest.json.bak"]
    for f in foreign:
        f.write_text("x")
    (out / "__other__").mkdir()
    report = validate_dir(out)
    assert {p.kind for p in report.problems} == {"foreign"}
    assert sorted(Path(p.path) for p in report.problems) == sorted([*foreign, out / "__other__"])


def _legacy(parquet_only: Path, dest: Path, name: str) -> Path:
    """A folder of an older layout: its manifest ``name`` at the top, no ``__priorkit__/``."""
    shutil.copytree(parquet_only, dest)
    (dest / MANIFEST_NAME).rename(dest / name)
    shutil.rmtree(dest / META_DIR)
    return dest


@pytest.mark.parametrize("name", PREVIOUS_MANIFEST_NAMES)
def test_a_folder_of_an_older_layout_is_read_and_moved_by_a_rerun(parquet_only: Path, tmp_path: Path, name: str) -> None:
    """``_manifest.json`` (this round, before ``__priorkit__/``) and 0.1's ``manifest.json``: inspect,
    validate and PriorDataset read the folder and the manifest file given for it; a rerun of extract
    skips every shard, writes ``__priorkit__/manifest.json`` and the card, and drops the old manifest."""
    from priorkit.torch import PriorDataset

    old = _legacy(parquet_only, tmp_path / "old", name)
    manifest = json.loads((old / name).read_text())
    for arg in (old, old / name):
        shown = runner.invoke(app, ["inspect", str(arg)])
        assert shown.exit_code == 0 and f"{old}: 160 frames" in shown.stdout, shown.output
        assert runner.invoke(app, ["validate", str(arg)]).exit_code == 0
        assert validate_dir(arg).ok
        assert len(PriorDataset(arg)) == 160
    assert sorted(load_manifest(old).shards) == sorted(s["name"] for s in manifest["shards"])
    card = runner.invoke(app, ["inspect", str(old), "--card"])  # no card there: rendered
    assert card.exit_code == 0 and card.stdout.startswith("---\npretty_name:")
    result = runner.invoke(app, ["extract", str(DEMO), "--out", str(old), "--json", "-q"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["shards_written"] == 0 and len(summary["shards_skipped"]) == 2
    assert summary["manifest"] == str(old / MANIFEST_NAME)
    assert not (old / name).exists() and (old / MANIFEST_NAME).is_file() and (old / CARD_NAME).is_file()
    assert load_manifest(old).shards.keys() == load_manifest(parquet_only).shards.keys()
    assert validate_dir(old).ok and len(PriorDataset(old / MANIFEST_NAME)) == 160


def test_a_folder_holding_both_manifests_reads_the_new_one(parquet_only: Path, tmp_path: Path) -> None:
    """A save interrupted between writing the new manifest and dropping the old one: the new one is read,
    the stale one is priorkit's (not foreign), and the next save drops it."""
    out = tmp_path / "out"
    shutil.copytree(parquet_only, out)
    stale = json.loads((out / MANIFEST_NAME).read_text())
    stale["shards"] = stale["shards"][:1]
    (out / "_manifest.json").write_text(json.dumps(stale))
    assert len(load_manifest(out).shards) == 2 and validate_dir(out).ok
    load_manifest(out).save(out)
    assert not (out / "_manifest.json").exists()
