"""The output folder as a published dataset: ``_dataset_card.md`` (written by extract, printed by
``priorkit inspect --card``, parsed by huggingface_hub as a dataset card), and Hugging Face
``datasets.load_dataset("parquet", data_dir=...)`` reading the folder offline."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import priorkit
from priorkit.cli import app
from priorkit.shards.card import CARD_NAME, licence_ids, render_card
from priorkit.shards.validate import validate_dir

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "pittsburgh" / "demo.toml"
runner = CliRunner()


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("card") / "out"
    report = priorkit.extract(priorkit.load_config(DEMO), out)
    assert report.ok, report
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


def test_hugging_face_datasets_reads_the_folder_offline(demo: Path, tmp_path: Path, monkeypatch) -> None:
    """The folder form (``load_dataset(out_dir)``: the parquet builder inferred, other files filtered out by
    extension), the parquet builder on the shards' glob, and ``data_dir`` with ``on_bad_files="skip"``.
    The issue's plain ``load_dataset("parquet", data_dir=out_dir)`` is not among them: datasets 5.2 hands
    that builder every file of the folder with a data extension, ``_manifest.json`` and ``_dataset_card.md``
    included (it skips only ``.`` names), and fails on them (docs/integrations.md says so)."""
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf-home"))
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf-cache"))
    import datasets

    expect = pq.read_table(sorted(demo.glob("*.parquet"))[0])
    for ds in (
        datasets.load_dataset(str(demo), cache_dir=str(tmp_path / "hf-cache")),
        datasets.load_dataset("parquet", data_files=str(demo / "*.parquet"), cache_dir=str(tmp_path / "hf-cache")),
        datasets.load_dataset("parquet", data_dir=str(demo), on_bad_files="skip", cache_dir=str(tmp_path / "hf-c2")),
    ):
        split = ds["train"]
        assert split.num_rows == 160
        assert set(expect.column_names) <= set(split.column_names)
        first = split.filter(lambda r: r["frame_index"] == 0)[0]
        assert first["log_id"] == expect.column("log_id")[0].as_py()
        assert first["ego_future"] == expect.column("ego_future")[0].as_py()
        assert first["present"] == expect.column("present")[0].as_py()
        assert sorted(split["frame_index"]) == list(range(160))
