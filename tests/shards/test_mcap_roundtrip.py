"""MCAP shards: Parquet -> MCAP -> Arrow gives the same table; the file is a proper Foxglove recording."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader

from priorkit.errors import ShardError
from priorkit.shards.manifest import load_manifest
from priorkit.shards.mcap import FRAME_TOPIC, LAYOUT_NAME, METADATA_NAME, TOPICS, read_mcap_layout, read_mcap_shard, write_mcap_shard
from priorkit.shards.parquet import read_parquet_shard, write_parquet_shard
from priorkit.shards.schema import METADATA_KEY, arrow_schema, records_to_table, table_to_records


def _assert_same(a: pa.Table, b: pa.Table) -> None:
    # (Parquet names list items "element", Arrow "item": the same type otherwise)
    assert a.schema.equals(b.schema) and a.schema.metadata == b.schema.metadata
    for name in a.column_names:
        assert a.column(name).combine_chunks().equals(b.column(name).combine_chunks()), name


def test_demo_parquet_to_mcap_round_trip_is_exact(demo_dir: Path, tmp_path: Path) -> None:
    manifest = load_manifest(demo_dir)
    for entry in manifest.shards.values():
        table, md = read_parquet_shard(demo_dir / entry.name)
        path = tmp_path / entry.name.replace(".parquet", ".mcap")
        write_mcap_shard(table, md, path)
        back, md_back = read_mcap_shard(path)
        assert md_back == md
        _assert_same(table, back)
        assert back.num_rows == entry.frames


def test_synthetic_presence_variety_round_trip(tmp_path: Path, shardgen) -> None:
    """hd / sd / satellite (JPEG and PNG) / sd_raster / gt each present and absent, N = 0, offsets, splits."""
    records = shardgen.make_records(70, seed=5)
    md = shardgen.metadata_for("synthetic-log")
    table = records_to_table(records, arrow_schema(shardgen.P, md))
    present = table.column("present").to_pylist()
    for name in ("hd", "sd", "satellite", "sd_raster", "gt"):
        assert {row[name] for row in present} == {True, False}, name
    write_mcap_shard(table, md, tmp_path / "s.mcap")
    back, md_back = read_mcap_shard(tmp_path / "s.mcap")
    assert md_back == md
    _assert_same(table, back)
    # ... and Parquet -> MCAP -> Parquet -> records gives the same arrays
    write_parquet_shard(back, tmp_path / "s.parquet")
    again, _ = read_parquet_shard(tmp_path / "s.parquet")
    for r0, r1 in zip(records, table_to_records(again, "jpeg")):
        assert r0.presence() == r1.presence() and r0.reasons() == r1.reasons()
        assert r0.hd_offset == r1.hd_offset and r0.split == r1.split and r0.lat == r1.lat
        for name in ("hd", "sd"):
            v0, v1 = getattr(r0, name), getattr(r1, name)
            if r0.presence()[name]:
                np.testing.assert_array_equal(v0.points, v1.points)
                np.testing.assert_array_equal(v0.classes, v1.classes)
        if r0.presence()["gt"]:
            np.testing.assert_array_equal(r0.gt.coords, r1.gt.coords)
            np.testing.assert_array_equal(r0.gt.offsets, r1.gt.offsets)
            np.testing.assert_array_equal(r0.gt.classes, r1.gt.classes)
        for name in ("satellite", "sd_raster"):
            if r0.presence()[name]:
                assert getattr(r0, name).data == getattr(r1, name).data


def test_row_group_reads_match_slices(tmp_path: Path, shardgen) -> None:
    records = shardgen.make_records(150, seed=7)
    md = shardgen.metadata_for("synthetic-log")
    table = records_to_table(records, arrow_schema(shardgen.P, md))
    write_mcap_shard(table, md, tmp_path / "s.mcap")
    layout = read_mcap_layout(tmp_path / "s.mcap")
    assert layout.rows == (64, 64, 22) and layout.metadata == md
    for g in range(3):
        part, _ = read_mcap_shard(tmp_path / "s.mcap", row_group=g)
        start, end = layout.row_range(g)
        _assert_same(table.slice(start, end - start), part)
    with pytest.raises(ShardError, match="row groups"):
        read_mcap_shard(tmp_path / "s.mcap", row_group=3)


def test_duplicate_timestamps_keep_rows_apart(tmp_path: Path, shardgen) -> None:
    """Rows are told apart by the message sequence, not by time."""
    import dataclasses

    records = [dataclasses.replace(r, timestamp_ns=123) for r in shardgen.make_records(10, seed=2)]
    md = shardgen.metadata_for("synthetic-log")
    table = records_to_table(records, arrow_schema(shardgen.P, md))
    write_mcap_shard(table, md, tmp_path / "d.mcap", row_group_frames=4)
    _assert_same(table, read_mcap_shard(tmp_path / "d.mcap")[0])
    _assert_same(table.slice(4, 4), read_mcap_shard(tmp_path / "d.mcap", row_group=1)[0])


def test_foxglove_recording_structure(tmp_path: Path, shardgen) -> None:
    """Topics with Foxglove schemas, every message stamped with its frame time, file metadata = the
    Parquet key-value JSON, zstd chunks (one per row group), full index."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    records = shardgen.make_records(70, seed=4)
    md = shardgen.metadata_for("synthetic-log")
    schema = arrow_schema(shardgen.P, md)
    table = records_to_table(records, schema)
    write_mcap_shard(table, md, tmp_path / "s.mcap")
    write_parquet_shard(table, tmp_path / "s.parquet")
    with open(tmp_path / "s.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} == TOPICS
        for c in summary.channels.values():
            enc = summary.schemas[c.schema_id].encoding
            assert enc == ("jsonschema" if c.topic == FRAME_TOPIC else "protobuf")
        assert len(summary.chunk_indexes) == 2  # 64 + 6 frames
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)  # message indexes written
        assert summary.statistics is not None and summary.statistics.message_count > 0
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert set(metadata) == {METADATA_NAME, LAYOUT_NAME}
        parquet_json = schema.metadata[METADATA_KEY].decode()
        assert metadata[METADATA_NAME][METADATA_NAME] == parquet_json
        times = table.column("timestamp_ns").to_pylist()
        seen_frames = 0
        for _s, channel, message in reader.iter_messages():
            t = times[message.sequence]
            assert message.log_time == message.publish_time == t
            if channel.topic == "/tf":
                tf = FrameTransform.FromString(message.data)
                assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "base_link")
                assert tf.timestamp.seconds * 10**9 + tf.timestamp.nanos == t
                yaw = table.column("yaw")[message.sequence].as_py()
                assert np.isclose(2 * np.arctan2(tf.rotation.z, tf.rotation.w), yaw)
            elif channel.topic == "/prior/sd":
                update = SceneUpdate.FromString(message.data)
                for e in update.entities:
                    assert e.frame_id == "base_link"
                    assert e.timestamp.seconds * 10**9 + e.timestamp.nanos == t
                    keys = {kv.key: kv.value for kv in e.metadata}
                    assert keys["class"] == md["sd_classes"]["names"][int(keys["class_id"])]
            elif channel.topic == FRAME_TOPIC:
                seen_frames += 1
                assert json.loads(message.data)["row"] == message.sequence
        assert seen_frames == 70
    # the schemas are self-describing: a generic protobuf decoder (as Foxglove's) decodes every message
    from mcap_protobuf.decoder import DecoderFactory

    with open(tmp_path / "s.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        decoded = [
            (c.topic, type(d).__name__)
            for _s, c, _m, d in reader.iter_decoded_messages(topics=[t for t in TOPICS if t != FRAME_TOPIC])
        ]
    assert {t for t, _ in decoded} == set(TOPICS) - {FRAME_TOPIC}
    assert all(name == TOPICS[t].split(".")[1] for t, name in decoded)


def test_corrupt_or_truncated_mcap_names_the_file(tmp_path: Path, shardgen) -> None:
    records = shardgen.make_records(80, seed=6, all_present=True)
    md = shardgen.metadata_for("synthetic-log")
    table = records_to_table(records, arrow_schema(shardgen.P, md))
    good = tmp_path / "good.mcap"
    write_mcap_shard(table, md, good)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes())
    shardgen.truncate(cut, 0.7)
    with pytest.raises(ShardError, match="cut.mcap"):
        read_mcap_shard(cut)
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(good.read_bytes())
    shardgen.flip_bytes(flipped, at=0.3)
    with pytest.raises(ShardError, match=r"flipped\.mcap row group 0"):
        read_mcap_shard(flipped, row_group=0)
    with pytest.raises(ShardError, match="missing.mcap"):
        read_mcap_shard(tmp_path / "missing.mcap")


def test_foxglove_layout_shows_the_shard_topics() -> None:
    layout = json.loads((Path(__file__).resolve().parents[2] / "examples" / "foxglove_layout.json").read_text())
    panels = layout["configById"]
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert three_d["followTf"] == "base_link"
    assert {"/prior/sd", "/prior/hd", "/gt/map"} <= {t for t, c in three_d["topics"].items() if c["visible"]}
    images = {v["imageMode"]["imageTopic"] for k, v in panels.items() if k.startswith("Image!")}
    assert images == {"/prior/satellite", "/prior/sd_raster"}
    used = {t for t in three_d["topics"]} | images | {panels["map!gps"]["followTopic"], panels["RawMessages!frame"]["topicPath"]}
    assert used == set(TOPICS)  # a panel on every topic

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)


def test_wire_encoded_scene_equals_the_protobuf_api(shardgen) -> None:
    """The fast SceneUpdate encoder gives the message the protobuf API builds (unknown classes included)."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from priorkit.shards.mcap import _MessageBuilder

    build = _MessageBuilder(shardgen.metadata_for("x"))
    stamp = build.stamp(1_700_000_000_123_456_789)
    rng = np.random.default_rng(0)
    for kind, n_classes in (("sd", 8), ("hd", 3), ("gt", 3)):
        counts = rng.integers(1, 15, 6)
        pts = rng.normal(0, 10, (int(counts.sum()), 2)).astype(np.float32)
        pts[0] = 0.0  # zeros are written explicitly, and read back the same
        classes = np.array([0, n_classes - 1, 1, 99, -1, 2], np.int8)
        lines = np.split(pts, np.cumsum(counts)[:-1])
        fast = SceneUpdate.FromString(build.scene(stamp, kind, pts, counts, classes))
        ref = SceneUpdate.FromString(build.scene_reference(stamp, kind, lines, classes))
        assert fast == ref
    empty = build.scene(stamp, "sd", np.zeros((0, 2), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int8))
    assert SceneUpdate.FromString(empty) == SceneUpdate.FromString(
        build.scene_reference(stamp, "sd", [], np.zeros(0, np.int8))
    )


def test_the_documented_decoder_reads_every_channel(demo_dir: Path) -> None:
    """docs/mcap.md's decoder, run as written, on a real demo shard written as MCAP."""
    import re

    doc = (Path(__file__).resolve().parents[2] / "docs" / "mcap.md").read_text(encoding="utf-8")
    code = re.search(r"```python\n(.*?)```", doc, re.S).group(1)
    manifest = load_manifest(demo_dir)
    entry = next(e for e in manifest.shards.values() if e.format == "parquet")
    table, md = read_parquet_shard(demo_dir / entry.name)
    path = demo_dir.parent / "doc.mcap"
    write_mcap_shard(table, md, path)
    code = code.replace('"out/demo/__mcap__/SHARD.mcap"', repr(str(path)))
    assert repr(str(path)) in code
    scope: dict = {}
    exec(compile(code, "docs/mcap.md", "exec"), scope)
    shard = scope["shard"]
    assert set(shard) == set(TOPICS) - {"/prior/satellite"}  # the demo has no satellite: no message
    n = table.num_rows
    for topic in ("/tf", "/gps", "/prior/hd", "/prior/sd", "/gt/map", "/priorkit/frame", "/prior/sd_raster"):
        assert len(shard[topic]) == n, topic
    frames = shard["/priorkit/frame"]
    assert [f["frame_index"] for f in frames] == table.column("frame_index").to_pylist()
    assert frames[0]["ego_future"] == table.column("ego_future")[0].as_py()
    assert shard["/tf"][0].translation.x == table.column("ego_x")[0].as_py()
    assert len(scope["sd"]) == len(table.column("sd_class")[0].as_py())
