"""The whole demo through a real S3-compatible server on 127.0.0.1 (moto server mode).

Extract to ``s3://``, rerun skips, validate, a flipped byte caught and repaired, read back with the
Dataset (each shard downloaded once), bytes identical to a local extract, the lock object excludes a
second run, inputs given as URIs copied once into the local cache, and the secret key never reaches an
output, a log line or an error.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
from pathlib import Path

import pytest

from priorkit import extract, load_config
from priorkit.errors import LockedError
from priorkit.shards.card import CARD_NAME
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import MANIFEST_NAME, load_manifest
from priorkit.shards.validate import validate_dir
from priorkit.storage import LOCK_NAME, CacheStore, Location, OutputLock, localize_input, redact_uri

sys.path.insert(0, str(Path(__file__).parent))
from s3server import ACCESS_KEY, SECRET, all_objects, make_bucket, s3_server  # noqa: E402

ROOT = Path(__file__).parents[1]
DEMO = ROOT / "examples/pittsburgh/demo.toml"


@pytest.fixture(scope="module")
def s3():
    with s3_server() as endpoint:
        make_bucket("priors")
        yield endpoint


@pytest.fixture(scope="module")
def cfg():
    c = load_config(DEMO)
    return c.replace(output=dataclasses.replace(c.output, frames_per_shard=40))


@pytest.fixture(scope="module")
def local_out(cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "demo"
    assert extract(cfg, out).ok
    return out


def test_redact_uri_hides_user_info_and_secret_parameters():
    assert redact_uri("s3://AKIA:supersecret@bucket/p") == "s3://***@bucket/p"
    shown = redact_uri("s3://bucket/p?access_key=AKIA&secret_key=xyz&region=us-east-1")
    assert "xyz" not in shown and "AKIA" not in shown and "region=us-east-1" in shown
    assert redact_uri("/a/plain/path") == "/a/plain/path"


def test_demo_to_s3_rerun_validate_and_bytes(s3, cfg, local_out, caplog):
    caplog.set_level(logging.DEBUG, logger="priorkit")
    uri = "s3://priors/runs/demo"
    report = extract(cfg, uri)
    assert report.ok and report.frames_written == 160 and len(report.written) == 4
    objects = all_objects("priors")
    # Four shards, the manifest and the dataset card; the lock object is gone with the run; no temporary object. (Deleting the
    # lock, the last object of its "folder" at that moment, makes pyarrow leave an empty folder marker.)
    names = sorted(k[len("runs/demo/"):] for k in objects if k.startswith("runs/demo/") and k != "runs/demo/")
    assert names == sorted([MANIFEST_NAME, CARD_NAME, *(p.name for p in local_out.glob("*.parquet"))])
    # The card is the local one's but for the folder it names.
    assert objects[f"runs/demo/{CARD_NAME}"].decode().replace(uri, "DIR") == (local_out / CARD_NAME).read_text().replace(str(local_out), "DIR")
    # Bytes identical to the local extract: a shard holds no output location.
    for p in local_out.glob("*.parquet"):
        assert objects[f"runs/demo/{p.name}"] == p.read_bytes(), p.name
    remote_manifest = load_manifest(uri)
    local_manifest = load_manifest(local_out)
    assert {n: e.sha256 for n, e in remote_manifest.shards.items()} == {n: e.sha256 for n, e in local_manifest.shards.items()}
    # A rerun skips every shard (each one's sha256 checked against the manifest).
    again = extract(cfg, uri)
    assert again.written == [] and len(again.skipped) == 4
    assert validate_dir(uri).ok
    # inspect reads it too.
    from priorkit.shards.summary import find_frame, summarize

    assert summarize(uri)["frames"] == 160
    record, _ = find_frame(uri, 5)
    assert record.frame_index == 5
    # Secrets: never in an object, a log line.
    for key, data in all_objects("priors").items():
        assert SECRET.encode() not in data and ACCESS_KEY.encode() not in data, key
    ours = "\n".join(r.getMessage() for r in caplog.records if r.name.startswith("priorkit"))
    assert SECRET not in ours and ACCESS_KEY not in ours


def test_a_flipped_byte_is_caught_and_repaired(s3, cfg, local_out):
    uri = "s3://priors/runs/flip"
    assert extract(cfg, uri).ok
    where = Location(uri)
    name = sorted(n for n in where.list_files() if n.endswith(".parquet"))[0]
    assert name.endswith(".parquet")
    data = bytearray(where.read_bytes(name))
    data[len(data) // 2] ^= 0x01
    where.write_bytes(name, bytes(data))
    report = validate_dir(uri)
    assert not report.ok
    bad = [p for p in report.problems if p.kind == "corrupt"]
    assert len(bad) == 1 and name in bad[0].path and bad[0].path.startswith("s3://priors/runs/flip/")
    rerun = extract(cfg, uri)
    assert rerun.repaired == [name.rsplit(".", 1)[0]] and len(rerun.skipped) == 3
    assert where.read_bytes(name) == (local_out / name).read_bytes()
    assert validate_dir(uri).ok


def test_dataset_reads_s3_with_a_bounded_cache(s3, cfg, local_out, tmp_path):
    from priorkit.torch import PriorDataset, PriorStore

    uri = "s3://priors/runs/ds"
    assert extract(cfg, uri).ok
    remote = PriorDataset(uri, shard_cache_dir=tmp_path / "cache", shard_cache_bytes=1 << 30)
    local = PriorDataset(local_out)
    assert len(remote) == len(local) == 160
    assert remote._shard_cache.downloads == []  # the index comes from footers (range reads), no download
    for i in range(len(remote)):  # an epoch
        a, b = remote[i], local[i]
        assert a["frame_index"] == b["frame_index"] and a["timestamp_ns"] == b["timestamp_ns"]
        assert (a["sd_points"] == b["sd_points"]).all() and (a["hd_points"] == b["hd_points"]).all()
    assert sorted(remote._shard_cache.downloads) == sorted(p.name for p in local_out.glob("*.parquet"))
    for i in range(0, len(remote), 7):  # a second pass downloads nothing
        remote[i]
    assert len(remote._shard_cache.downloads) == 4
    # A cache smaller than two shards keeps at most one besides the one in use.
    small = PriorDataset(uri, shard_cache_dir=tmp_path / "small", shard_cache_bytes=1)
    for i in range(len(small)):
        small[i]
    assert len(small._shard_cache.downloads) == 4 and len(list((tmp_path / "small").glob("*.parquet"))) == 1
    store = PriorStore(uri, shard_cache_dir=tmp_path / "cache")
    sample = store.get(local[3]["log_id"], int(local[3]["timestamp_ns"]))
    assert sample["frame_index"] == local[3]["frame_index"]


def test_a_bucket_folder_of_the_older_layout_is_read_and_moved(s3, cfg, local_out, tmp_path):
    """A folder uploaded with an older layout's ``_manifest.json`` at the top (no ``__priorkit__/``):
    load_manifest, validate, inspect and the Dataset read it by the folder and by the manifest's URI; a
    rerun skips every shard, writes ``__priorkit__/manifest.json`` and the card and deletes the old object."""
    from priorkit.shards.summary import summarize
    from priorkit.torch import PriorDataset

    uri = "s3://priors/runs/legacy"
    where = Location(uri)
    for p in local_out.glob("*.parquet"):
        where.upload(p, p.name)
    where.upload(local_out / MANIFEST_NAME, "_manifest.json")
    assert not any(k.startswith("runs/legacy/__priorkit__") for k in all_objects("priors"))
    for arg in (uri, f"{uri}/_manifest.json"):
        assert len(load_manifest(arg).shards) == 4
        assert validate_dir(arg).ok
        assert summarize(arg)["frames"] == 160
        assert len(PriorDataset(arg, shard_cache_dir=tmp_path / "cache")) == 160
    report = extract(cfg, uri)
    assert report.written == [] and len(report.skipped) == 4
    keys = {k[len("runs/legacy/"):] for k in all_objects("priors") if k.startswith("runs/legacy/")}
    assert "_manifest.json" not in keys and {MANIFEST_NAME, CARD_NAME} <= keys
    assert validate_dir(f"{uri}/{MANIFEST_NAME}").ok and len(load_manifest(f"{uri}/{MANIFEST_NAME}").shards) == 4


def test_the_lock_object_excludes_a_second_run(s3, cfg):
    uri = "s3://priors/runs/locked"
    first = OutputLock(uri, "extract").acquire()
    try:
        assert first.conditional is True  # If-None-Match: * through boto3, honoured by the server
        body = json.loads(Location(uri).read_bytes(LOCK_NAME))
        assert body["pid"] == os.getpid() and SECRET not in json.dumps(body)
        with pytest.raises(LockedError, match=f"pid {os.getpid()}"):
            OutputLock(uri, "extract").acquire()
        with pytest.raises(LockedError):
            extract(cfg, uri)
    finally:
        first.release()
    assert not Location(uri).exists(LOCK_NAME)
    # A lock left by a killed run (no heartbeat since) is taken over once it is stale.
    dead = OutputLock(uri, "extract").acquire()
    dead._stop.set()  # as if the process died: no heartbeat, no release
    dead._token = None
    with pytest.raises(LockedError):
        OutputLock(uri, "extract", stale_after_s=600).acquire()
    taker = OutputLock(uri, "extract", stale_after_s=0.0).acquire()
    taker.release()


def test_the_lock_without_conditional_writes(s3, monkeypatch):
    """Where boto3 cannot be used the lock falls back to check-then-write (the weaker guarantee)."""
    monkeypatch.setattr(OutputLock, "_s3_client", lambda self: None)
    uri = "s3://priors/runs/weak"
    first = OutputLock(uri, settle_s=0.05).acquire()
    try:
        assert first.conditional is False
        with pytest.raises(LockedError):
            OutputLock(uri, settle_s=0.05).acquire()
    finally:
        first.release()
    assert not Location(uri).exists(LOCK_NAME)


def test_inputs_from_s3_are_copied_once(s3, tmp_path):
    src = ROOT / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
    where = Location("s3://priors/inputs/log")
    for p in sorted(src.rglob("*")):
        if p.is_file():
            where.upload(p, p.relative_to(src).as_posix())
    local = localize_input("s3://priors/inputs/log", tmp_path)
    files = {p.relative_to(src).as_posix(): p.read_bytes() for p in src.rglob("*") if p.is_file()}
    assert {p.relative_to(local).as_posix(): p.read_bytes() for p in local.rglob("*") if p.is_file()} == files
    stamps = {p: p.stat().st_mtime_ns for p in local.rglob("*") if p.is_file()}
    assert localize_input("s3://priors/inputs/log", tmp_path) == local
    assert {p: p.stat().st_mtime_ns for p in local.rglob("*") if p.is_file()} == stamps  # nothing copied again
    # A changed object is copied again.
    first = sorted(files)[0]
    where.write_bytes(first, b"changed")
    localize_input("s3://priors/inputs/log", tmp_path)
    assert (local / first).read_bytes() == b"changed"


def test_cache_store_round_trip(s3, tmp_path):
    a = CacheStore("s3://priors/cache", tmp_path / "a")
    (a.local_dir / "tiles/x/1/2").mkdir(parents=True)
    (a.local_dir / "tiles/x/1/2/3.jpg").write_bytes(b"tile")
    (a.local_dir / "tiles/x/.fetch.lock").write_bytes(b"")
    assert a.push() == 1 and a.push() == 0  # hidden files stay local; nothing twice
    b = CacheStore("s3://priors/cache", tmp_path / "b")
    assert b.local_path("tiles/x/1/2/3.jpg").read_bytes() == b"tile"
    assert not b.local_path("tiles/x/9/9/9.jpg").exists()
    assert b.pull("tiles") == 0  # already there


def test_demo_with_inputs_cache_and_output_on_s3(s3, cfg, local_out, tmp_path):
    """A config whose logs, OSM extract and cache are URIs: the same shards as the local run."""
    data = ROOT / "examples/pittsburgh/data"
    inputs = Location("s3://priors/demo-inputs")
    for p in sorted(data.rglob("*")):
        if p.is_file() and "gps" not in p.name:
            inputs.upload(p, p.relative_to(data).as_posix())
    text = DEMO.read_text()
    text = text.replace('logs = ["data/', 'logs = ["s3://priors/demo-inputs/').replace(
        'osm = "data/pittsburgh.osm.pbf"', 'osm = "s3://priors/demo-inputs/pittsburgh.osm.pbf"').replace(
        'dir = ".priorkit-cache"', f'dir = "s3://priors/demo-cache"\nlocal_dir = "{tmp_path / "mirror"}"').replace(
        "frames_per_shard = 100", "frames_per_shard = 40")
    config = tmp_path / "demo.toml"
    config.write_text(text)
    os.environ["PRIORKIT_CACHE_DIR"] = str(tmp_path / "pk-cache")
    try:
        remote_cfg = load_config(config)
        assert {u for _, u in remote_cfg.remote_inputs} == {
            "s3://priors/demo-inputs/adcf7d18-0510-35b0-a2fa-b4cea13a6d76", "s3://priors/demo-inputs/pittsburgh.osm.pbf"}
        assert all(Path(p).is_relative_to(tmp_path / "pk-cache") for p, _ in remote_cfg.remote_inputs)
        report = extract(remote_cfg, "s3://priors/runs/all-remote")
    finally:
        os.environ.pop("PRIORKIT_CACHE_DIR")
    assert report.ok and report.frames_written == 160
    # The same rows as the local run (the config hash in the metadata differs: the logs are named by URI).
    import pyarrow.parquet as pq

    where = Location("s3://priors/runs/all-remote")
    for p in local_out.glob("*.parquet"):
        with where.reading(p.name) as got:
            assert pq.read_table(got).equals(pq.read_table(p)), p.name


def test_tile_cache_on_s3_filled_by_one_fetch_read_by_another_machine(s3, tmp_path):
    """`priorkit fetch` on one machine fills a tile cache in the bucket; an extract elsewhere (a fresh local
    mirror) reads the tiles it needs from there, one download each, no tile server request."""
    from servers import TileServer

    from priorkit.pipeline.fetch import fetch

    with TileServer() as server:
        def config(mirror: Path, cache: str) -> Path:
            text = DEMO.read_text().replace('"data/', f'"{DEMO.parent}/data/').replace(
                'dir = ".priorkit-cache"', f'dir = "{cache}"' + (f'\nlocal_dir = "{mirror}"' if "://" in cache else ""))
            text = text.replace("# [satellite] is opt-in", f'[satellite]\ntiles = "{server.template(False)}"\n'
                                'encoding = "png"\ntile_size_px = 256\nrequests_per_second = 1000.0\n#')
            path = mirror.parent / f"{mirror.name}.toml"
            path.write_text(text)
            return path

        first = load_config(config(tmp_path / "machine-a", "s3://priors/tilecache"))
        summary = fetch(first)
        assert not summary.failures, summary.failures
        requests = len(server.log)
        assert requests > 0
        uploaded = [k for k in Location("s3://priors/tilecache").list_files() if k.endswith(".png")]
        assert len(uploaded) == requests
        second = load_config(config(tmp_path / "machine-b", "s3://priors/tilecache"))
        report = extract(second, tmp_path / "out-b")
        assert report.ok and report.presence["satellite"] == {"present": 160}
        assert len(server.log) == requests  # nothing asked of the tile server
        mirrored = list((tmp_path / "machine-b").rglob("*.png"))
        assert 0 < len(mirrored) <= len(uploaded)
        # The same shards as a run whose cache is a local folder filled by the same fetch.
        local_cache = load_config(config(tmp_path / "machine-c", str(tmp_path / "machine-a")))
        report_c = extract(local_cache, tmp_path / "out-c")
        assert report_c.ok
        for p in (tmp_path / "out-c").glob("*.parquet"):
            assert (tmp_path / "out-b" / p.name).read_bytes() == p.read_bytes()


def test_both_formats_keep_the_folder_a_parquet_dataset(cfg, local_out, tmp_path):
    """Beside Parquet, MCAP shards go under __mcap__/: every other top-level name is a folder starting with
    __ or a hidden file, so pyarrow reads the folder as one dataset; an MCAP-only output keeps them at the top."""
    import pyarrow.dataset as ds

    both = cfg.replace(output=dataclasses.replace(cfg.output, format=("parquet", "mcap")))
    out = tmp_path / "both"
    assert extract(both, out).ok
    top = sorted(p.name for p in out.iterdir())
    assert all(n.endswith(".parquet") or n in ("__priorkit__", "__mcap__") or n.startswith(".") for n in top), top
    assert sorted(p.name for p in (out / "__mcap__").iterdir()) == sorted(p.name.replace(".parquet", ".mcap") for p in local_out.glob("*.parquet"))
    assert ds.dataset(out).count_rows() == 160
    assert validate_dir(out).ok
    from priorkit.shards.summary import summarize
    from priorkit.torch import PriorDataset

    assert summarize(out)["frames"] == 160
    assert len(PriorDataset(out)) == 160 and len(PriorDataset(out, format="mcap")) == 160
    assert PriorDataset(out, format="mcap")[17]["frame_index"] == PriorDataset(out)[17]["frame_index"]
    mcap_only = cfg.replace(output=dataclasses.replace(cfg.output, format=("mcap",)))
    assert extract(mcap_only, tmp_path / "mcap").ok
    assert len(list((tmp_path / "mcap").glob("*.mcap"))) == 4 and not (tmp_path / "mcap" / "__mcap__").exists()


def test_cli_on_s3_and_credentials_in_a_uri_are_never_shown(s3, cfg):
    from typer.testing import CliRunner

    from priorkit.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["extract", str(DEMO), "--out", "s3://priors/cli", "-q", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["manifest"] == "s3://priors/cli/__priorkit__/manifest.json"
    assert runner.invoke(app, ["validate", "s3://priors/cli"]).exit_code == 0
    inspected = runner.invoke(app, ["inspect", "s3://priors/cli", "--json"])
    assert inspected.exit_code == 0 and json.loads(inspected.stdout)["frames"] == 160
    # A URI carrying credentials (discouraged, but seen): a failure names it redacted.
    bad = runner.invoke(app, ["extract", str(DEMO), "--out", f"s3://{ACCESS_KEY}:{SECRET}@no-such-bucket/x"])
    assert bad.exit_code != 0
    assert SECRET not in bad.output and ACCESS_KEY not in bad.output


def test_iterable_dataset_over_s3_in_dataloader_workers(s3, cfg, tmp_path):
    """Two DataLoader workers stream a remote folder through one shared shard cache: every frame once."""
    import torch

    from priorkit.torch import PriorIterableDataset, collate_priors

    uri = "s3://priors/runs/iter"
    assert extract(cfg, uri).ok
    ds = PriorIterableDataset(uri, shuffle=True, seed=3, shard_cache_dir=tmp_path / "cache")
    loader = torch.utils.data.DataLoader(ds, batch_size=16, num_workers=2, collate_fn=collate_priors)
    seen = [int(i) for batch in loader for i in batch["frame_index"]]
    assert sorted(seen) == list(range(160))
    assert len(list((tmp_path / "cache").glob("*.parquet"))) == 4  # the shared cache holds each shard once
