"""MCAP shards: one frame = one message group, on Foxglove's well-known protobuf schemas.

A shard opens in Foxglove as a recording, and holds exactly what the Parquet row holds:

| topic | schema | carries |
|---|---|---|
| ``/tf`` | ``foxglove.FrameTransform`` | ``map`` → ``base_link``: (ego_x, ego_y, 0), yaw about +z |
| ``/gps`` | ``foxglove.LocationFix`` | lat, lon (WGS84) |
| ``/prior/hd``, ``/prior/sd``, ``/gt/map`` | ``foxglove.SceneUpdate`` | one ``SceneEntity`` per polyline / element in ``base_link``, one ``LinePrimitive`` each; the class name and id in the entity's metadata; a delete-all first, so each frame replaces the last |
| ``/prior/satellite``, ``/prior/sd_raster`` | ``foxglove.CompressedImage`` | the encoded image bytes, unchanged (no message when null) |
| ``/priorkit/frame`` | JSON (``jsonschema``) | what Foxglove has no field for: presence, reasons, classes, HD offset, frame metadata |

Every message is stamped with the frame time (log time = publish time = ``timestamp_ns``) and its
``sequence`` is the frame's row in the shard, so rows are rebuilt exactly even when two frames share a
time. File metadata record ``priorkit`` holds the same JSON as the Parquet key-value metadata (key
``priorkit``); record ``priorkit.row_groups`` holds the row-group layout (64 frames each, as Parquet's),
and each row group is one zstd chunk, so the Dataset reads one row group by seeking to its chunk. The file
is fully indexed (chunk, message, metadata indexes, statistics, summary offsets) and chunk CRCs are
written and checked on read.

Points travel as protobuf doubles: float32 → float64 → float32 is exact, so a Parquet → MCAP → Arrow
round trip gives the same table (:func:`read_mcap_shard`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyarrow as pa

from priorkit.errors import PriorkitError, SchemaError, ShardError
from priorkit.shards.files import commit_temporary, temporary_path
from priorkit.shards.schema import PRESENCE_FIELDS, arrow_schema, check_version

__all__ = [
    "TOPICS",
    "FRAME_TOPIC",
    "METADATA_NAME",
    "LAYOUT_NAME",
    "McapLayout",
    "write_mcap_shard",
    "read_mcap_shard",
    "read_mcap_layout",
]

#: Frames per row group (= per MCAP chunk): the Dataset's unit of random access, as in Parquet.
ROW_GROUP_FRAMES = 64
FRAME_TOPIC = "/priorkit/frame"
#: topic -> Foxglove schema name.
TOPICS: dict[str, str] = {
    "/tf": "foxglove.FrameTransform",
    "/gps": "foxglove.LocationFix",
    "/prior/hd": "foxglove.SceneUpdate",
    "/prior/sd": "foxglove.SceneUpdate",
    "/gt/map": "foxglove.SceneUpdate",
    "/prior/satellite": "foxglove.CompressedImage",
    "/prior/sd_raster": "foxglove.CompressedImage",
    FRAME_TOPIC: "priorkit.Frame",
}
METADATA_NAME = "priorkit"
LAYOUT_NAME = "priorkit.row_groups"
MAP_FRAME, EGO_FRAME = "map", "base_link"

_VECTOR_TOPICS = {"hd": "/prior/hd", "sd": "/prior/sd", "gt": "/gt/map"}
_IMAGE_TOPICS = {"satellite": "/prior/satellite", "sd_raster": "/prior/sd_raster"}
_LINE_THICKNESS_M = {"hd": 0.25, "sd": 0.4, "gt": 0.15}
_SCALARS = ("log_id", "frame_index", "timestamp_ns", "frame_source", "split", "lat", "lon", "yaw", "ego_x", "ego_y")

#: JSON schema of the ``/priorkit/frame`` messages.
FRAME_JSON_SCHEMA: dict[str, Any] = {
    "title": "priorkit.Frame",
    "description": "The parts of a priorkit frame (schema v1 row) that Foxglove's schemas have no field for.",
    "type": "object",
    "properties": {
        "row": {"type": "integer", "description": "row of the frame in the shard (= message sequence)"},
        "log_id": {"type": "string"},
        "frame_index": {"type": "integer"},
        "timestamp_ns": {"type": "integer"},
        "frame_source": {"type": "string"},
        "split": {"type": ["string", "null"]},
        "lat": {"type": "number"},
        "lon": {"type": "number"},
        "yaw": {"type": "number", "description": "rad, counter-clockwise from the log CRS's +x"},
        "ego_x": {"type": "number"},
        "ego_y": {"type": "number"},
        "present": {"type": "object", "additionalProperties": {"type": "boolean"}},
        "absent_reason": {"type": "object", "additionalProperties": {"type": ["string", "null"]}},
        "hd_offset": {
            "type": ["object", "null"],
            "properties": {"x_m": {"type": "number"}, "y_m": {"type": "number"}, "theta_rad": {"type": "number"}},
        },
        "hd_class": {"type": "array", "items": {"type": "integer"}},
        "sd_class": {"type": "array", "items": {"type": "integer"}},
        "gt_class": {"type": "array", "items": {"type": "integer"}},
        "sample_token": {"type": ["string", "null"], "description": "schema v1.1: nuScenes key-frame sample token"},
        "ego_future": {
            "type": ["array", "null"],
            "items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
            "description": "schema v1.1: future waypoints [x, y], metres, ego frame (x forward, y left)",
        },
        "ego_future_valid": {"type": ["array", "null"], "items": {"type": "boolean"}},
        "ego_velocity": {"type": ["array", "null"], "items": {"type": "number"}, "description": "m/s, ego frame"},
        "ego_acceleration": {"type": ["array", "null"], "items": {"type": "number"}, "description": "m/s^2, ego frame"},
        "ego_yaw_rate": {"type": ["number", "null"], "description": "rad/s"},
        "command": {"type": ["string", "null"], "description": "turn_left / turn_right / go_straight"},
        "ego_absent_reason": {"type": ["string", "null"]},
    },
}
#: The schema v1.1 columns carried as they are (Arrow -> JSON -> Arrow) in the ``/priorkit/frame`` messages.
_V11_COLUMNS = (
    "sample_token", "ego_future", "ego_future_valid", "ego_velocity", "ego_acceleration", "ego_yaw_rate", "command",
    "ego_absent_reason",
)


def _foxglove() -> dict[str, Any]:
    """Foxglove message classes by schema name (imported on first use)."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return {
        "foxglove.FrameTransform": FrameTransform,
        "foxglove.LocationFix": LocationFix,
        "foxglove.SceneUpdate": SceneUpdate,
        "foxglove.CompressedImage": CompressedImage,
    }


# ------------------------------------------------------------------------------------------ columns
@dataclass(frozen=True)
class _Nested:
    """A list column as numpy: row r's items are ``values[offsets[r]:offsets[r+1]]``."""

    offsets: np.ndarray
    values: np.ndarray


def _list_column(table: pa.Table, name: str, width: int | None) -> _Nested:
    arr = table.column(name).combine_chunks()
    counts = arr.value_lengths().fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    flat = arr.flatten()
    if width is None:  # list<int8>
        values = flat.to_numpy(zero_copy_only=False)
    else:  # list<fixed_size_list<float32, width>>
        values = flat.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, width)
    return _Nested(offsets, values)


def _gt_column(table: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row offsets into elements [R+1], element offsets into vertices [M+1], vertices [V, 2])."""
    arr = table.column("gt_points").combine_chunks()
    counts = arr.value_lengths().fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)
    row_off = np.concatenate([[0], np.cumsum(counts)])
    elems = arr.flatten()
    vcounts = elems.value_lengths().fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)
    elem_off = np.concatenate([[0], np.cumsum(vcounts)])
    verts = elems.flatten().flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, 2)
    return row_off, elem_off, verts


def _image_format(data: bytes) -> str:
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    return "png"


# ------------------------------------------------------------------------------------------- writer
def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _ld(field_number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field."""
    return _varint(field_number << 3 | 2) + _varint(len(payload)) + payload


class _MessageBuilder:
    """Builds the protobuf messages of one frame (templates made once per shard)."""

    def __init__(self, metadata: dict[str, Any]) -> None:
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
        from foxglove_schemas_protobuf.Point3_pb2 import Point3
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
        from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
        from google.protobuf.timestamp_pb2 import Timestamp

        from priorkit.schemas import ELEMENT_CLASS_NAMES, ELEMENT_PALETTE_RGB, SD_CLASS_NAMES, SD_PALETTE_RGB

        self.cls = _foxglove()
        self.Timestamp, self.Point3, self.SceneEntity = Timestamp, Point3, SceneEntity
        self.LinePrimitive, self.KeyValuePair, self.Vector3, self.Quaternion = (
            LinePrimitive,
            KeyValuePair,
            Vector3,
            Quaternion,
        )
        self.Deletion = SceneEntityDeletion
        self.identity = Pose(orientation=Quaternion(w=1.0))
        sd_names = metadata.get("sd_classes", {}).get("names") or list(SD_CLASS_NAMES)
        el_names = metadata.get("element_classes", {}).get("names") or list(ELEMENT_CLASS_NAMES)
        sd_pal = metadata.get("sd_classes", {}).get("palette_rgb") or [list(c) for c in SD_PALETTE_RGB]
        el_pal = metadata.get("element_classes", {}).get("palette_rgb") or [list(c) for c in ELEMENT_PALETTE_RGB]

        def colors(pal: list) -> list:
            return [Color(r=c[0] / 255.0, g=c[1] / 255.0, b=c[2] / 255.0, a=1.0) for c in pal]

        self.names = {"sd": sd_names, "hd": el_names, "gt": el_names}
        self.colors = {"sd": colors(sd_pal), "hd": colors(el_pal), "gt": colors(el_pal)}
        self.grey = Color(r=0.5, g=0.5, b=0.5, a=1.0)
        self._prepare_wire()

    def stamp(self, t_ns: int) -> Any:
        return self.Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)

    def tf(self, stamp: Any, x: float, y: float, yaw: float) -> bytes:
        return self.cls["foxglove.FrameTransform"](
            timestamp=stamp,
            parent_frame_id=MAP_FRAME,
            child_frame_id=EGO_FRAME,
            translation=self.Vector3(x=x, y=y, z=0.0),
            rotation=self.Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw)),
        ).SerializeToString()

    def gps(self, stamp: Any, lat: float, lon: float) -> bytes:
        return self.cls["foxglove.LocationFix"](
            timestamp=stamp, frame_id=EGO_FRAME, latitude=lat, longitude=lon, altitude=0.0
        ).SerializeToString()

    def scene_reference(self, stamp: Any, kind: str, lines: list[np.ndarray], classes: np.ndarray) -> bytes:
        """The SceneUpdate built with the protobuf API (slow; the reference :meth:`scene` is tested against)."""
        names, palette = self.names[kind], self.colors[kind]
        Point3, KV, Line = self.Point3, self.KeyValuePair, self.LinePrimitive
        entities = []
        cls_list = classes.tolist()
        for i, pts in enumerate(lines):
            c = int(cls_list[i]) if i < len(cls_list) else -1
            known = 0 <= c < len(names)
            entities.append(
                self.SceneEntity(
                    timestamp=stamp,
                    frame_id=EGO_FRAME,
                    id=f"{kind}/{i}",
                    frame_locked=True,
                    metadata=[
                        KV(key="class", value=names[c] if known else "unknown"),
                        KV(key="class_id", value=str(c)),
                        KV(key="index", value=str(i)),
                    ],
                    lines=[
                        Line(
                            type=0,  # LINE_STRIP
                            pose=self.identity,
                            thickness=_LINE_THICKNESS_M[kind],
                            points=[Point3(x=x, y=y) for x, y in pts.tolist()],
                            color=palette[c] if known else self.grey,
                        )
                    ],
                )
            )
        return self.cls["foxglove.SceneUpdate"](
            deletions=[self.Deletion(timestamp=stamp, type=1)],  # ALL
            entities=entities,
        ).SerializeToString()

    def _prepare_wire(self) -> None:
        """Field numbers (from the descriptors) and the constant byte strings of :meth:`scene`."""

        def no(message: Any, name: str) -> int:
            return int(message.DESCRIPTOR.fields_by_name[name].number)

        E, L, P3, KV = self.SceneEntity, self.LinePrimitive, self.Point3, self.KeyValuePair
        U = self.cls["foxglove.SceneUpdate"]
        self.f_deletions, self.f_entities = no(U, "deletions"), no(U, "entities")
        self.f_ts, self.f_id, self.f_meta, self.f_lines = no(E, "timestamp"), no(E, "id"), no(E, "metadata"), no(E, "lines")
        self.entity_const = _ld(no(E, "frame_id"), EGO_FRAME.encode()) + _varint(no(E, "frame_locked") << 3) + b"\x01"
        self.kv_key, self.kv_value = no(KV, "key"), no(KV, "value")
        self.point_dtype = np.dtype([("tag", "u1"), ("len", "u1"), ("kx", "u1"), ("x", "<f8"), ("ky", "u1"), ("y", "<f8")])
        assert self.point_dtype.itemsize == 20
        self.point_tags = (no(L, "points") << 3 | 2, 18, no(P3, "x") << 3 | 1, no(P3, "y") << 3 | 1)
        self.line_head: dict[str, list[bytes]] = {}
        self.class_meta: dict[str, list[bytes]] = {}
        for kind, names in self.names.items():
            heads, metas = [], []
            for c, colour in enumerate([*self.colors[kind], self.grey]):
                heads.append(
                    L(type=0, pose=self.identity, thickness=_LINE_THICKNESS_M[kind], color=colour).SerializeToString()
                )
                if c < len(names):
                    metas.append(self._kv("class", names[c]) + self._kv("class_id", str(c)))
            self.line_head[kind], self.class_meta[kind] = heads, metas

    def _kv(self, key: str, value: str) -> bytes:
        return _ld(self.f_meta, _ld(self.kv_key, key.encode()) + _ld(self.kv_value, value.encode()))

    def scene(self, stamp: Any, kind: str, points: np.ndarray, counts: np.ndarray, classes: np.ndarray) -> bytes:
        """SceneUpdate of one frame, encoded straight to protobuf wire format (same message as
        :meth:`scene_reference`): delete-all, then one entity per polyline / element in ``base_link``.

        ``points`` [V, 2] float32: the polylines' vertices one after another; ``counts`` [K] vertices each.
        """
        stamp_bytes = stamp.SerializeToString()
        parts = [_ld(self.f_deletions, self.Deletion(timestamp=stamp, type=1).SerializeToString())]
        n = int(counts.shape[0])
        if n:
            wire = np.empty(points.shape[0], self.point_dtype)
            wire["tag"], wire["len"], wire["kx"], wire["ky"] = self.point_tags
            wire["x"], wire["y"] = points[:, 0], points[:, 1]
            buf = wire.tobytes()
            stamp_field = _ld(self.f_ts, stamp_bytes)
            heads, metas, names = self.line_head[kind], self.class_meta[kind], self.names[kind]
            cls_list = classes.tolist()
            off = 0
            for i, k in enumerate(counts.tolist()):
                c = int(cls_list[i]) if i < len(cls_list) else -1
                known = 0 <= c < len(names)
                line = (heads[c] if known else heads[-1]) + buf[20 * off : 20 * (off + k)]
                off += k
                meta = metas[c] if known else self._kv("class", "unknown") + self._kv("class_id", str(c))
                entity = b"".join(
                    (
                        stamp_field,
                        self.entity_const,
                        _ld(self.f_id, f"{kind}/{i}".encode()),
                        meta,
                        self._kv("index", str(i)),
                        _ld(self.f_lines, line),
                    )
                )
                parts.append(_ld(self.f_entities, entity))
        return b"".join(parts)

    def image(self, stamp: Any, data: bytes) -> bytes:
        return self.cls["foxglove.CompressedImage"](
            timestamp=stamp, frame_id=EGO_FRAME, data=data, format=_image_format(data)
        ).SerializeToString()


def write_mcap_shard(
    table: pa.Table, metadata: dict[str, Any], path: Path, row_group_frames: int = ROW_GROUP_FRAMES
) -> None:
    """Write one shard (an Arrow table of schema v1) as MCAP, atomically (temporary name, then rename).

    ``metadata`` is the shard's priorkit metadata (:func:`~priorkit.shards.schema.shard_metadata`); it is
    stored as the ``priorkit`` metadata record, JSON-encoded exactly as in the Parquet key-value metadata.
    Each row group of ``row_group_frames`` frames is one zstd chunk.
    """
    from mcap.writer import CompressionType, Writer
    from mcap_protobuf.schema import build_file_descriptor_set

    import priorkit

    path = Path(path)
    n = table.num_rows
    p2 = table.schema.field("sd_points").type.value_type.list_size
    scalars = {name: table.column(name).to_pylist() for name in _SCALARS}
    present = table.column("present").to_pylist()
    reasons = table.column("absent_reason").to_pylist()
    offsets = table.column("hd_offset").to_pylist()
    vec = {k: _list_column(table, f"{k}_points", p2) for k in ("hd", "sd")}
    cls = {k: _list_column(table, f"{k}_class", None) for k in ("hd", "sd", "gt")}
    gt_rows, gt_elems, gt_verts = _gt_column(table)
    images = {k: table.column(k).to_pylist() for k in _IMAGE_TOPICS}
    extra = {k: table.column(k).to_pylist() for k in _V11_COLUMNS if k in table.column_names}
    ts = scalars["timestamp_ns"]
    groups = [(s, min(s + row_group_frames, n)) for s in range(0, n, row_group_frames)]
    layout = {
        "row_group_frames": str(row_group_frames),
        "frames": str(n),
        "rows": json.dumps([e - s for s, e in groups]),
        "first_time_ns": json.dumps([min(ts[s:e]) for s, e in groups]),
        "last_time_ns": json.dumps([max(ts[s:e]) for s, e in groups]),
    }
    build = _MessageBuilder(metadata)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as fh:
            writer = Writer(fh, chunk_size=1 << 40, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"priorkit {priorkit.__version__}")
            writer.add_metadata(METADATA_NAME, {METADATA_NAME: json.dumps(metadata, sort_keys=True)})
            writer.add_metadata(LAYOUT_NAME, layout)
            schema_ids: dict[str, int] = {}
            for name, klass in _foxglove().items():
                schema_ids[name] = writer.register_schema(
                    name=name, encoding="protobuf", data=build_file_descriptor_set(klass).SerializeToString()
                )
            schema_ids["priorkit.Frame"] = writer.register_schema(
                name="priorkit.Frame", encoding="jsonschema", data=json.dumps(FRAME_JSON_SCHEMA).encode()
            )
            channel = {
                topic: writer.register_channel(
                    topic=topic,
                    message_encoding="json" if topic == FRAME_TOPIC else "protobuf",
                    schema_id=schema_ids[schema],
                )
                for topic, schema in TOPICS.items()
            }

            for start, end in groups:
                for r in range(start, end):
                    t = int(ts[r])
                    stamp = build.stamp(t)

                    def put(topic: str, data: bytes) -> None:
                        writer.add_message(channel[topic], log_time=t, data=data, publish_time=t, sequence=r)

                    frame = {"row": r, **{k: scalars[k][r] for k in _SCALARS}}
                    frame.update(
                        present=present[r],
                        absent_reason=reasons[r],
                        hd_offset=offsets[r],
                        hd_class=cls["hd"].values[cls["hd"].offsets[r] : cls["hd"].offsets[r + 1]].tolist(),
                        sd_class=cls["sd"].values[cls["sd"].offsets[r] : cls["sd"].offsets[r + 1]].tolist(),
                        gt_class=cls["gt"].values[cls["gt"].offsets[r] : cls["gt"].offsets[r + 1]].tolist(),
                    )
                    frame.update({k: v[r] for k, v in extra.items()})
                    put(FRAME_TOPIC, json.dumps(frame, separators=(",", ":")).encode())
                    put("/tf", build.tf(stamp, scalars["ego_x"][r], scalars["ego_y"][r], scalars["yaw"][r]))
                    put("/gps", build.gps(stamp, scalars["lat"][r], scalars["lon"][r]))
                    for kind in ("hd", "sd"):
                        v = vec[kind]
                        pts = v.values[v.offsets[r] : v.offsets[r + 1]].reshape(-1, 2)
                        counts = np.full(v.offsets[r + 1] - v.offsets[r], p2 // 2)
                        c = cls[kind].values[cls[kind].offsets[r] : cls[kind].offsets[r + 1]]
                        put(_VECTOR_TOPICS[kind], build.scene(stamp, kind, pts, counts, c))
                    e0, e1 = gt_rows[r], gt_rows[r + 1]
                    pts = gt_verts[gt_elems[e0] : gt_elems[e1]]
                    c = cls["gt"].values[cls["gt"].offsets[r] : cls["gt"].offsets[r + 1]]
                    put("/gt/map", build.scene(stamp, "gt", pts, np.diff(gt_elems[e0 : e1 + 1]), c))
                    for kind, topic in _IMAGE_TOPICS.items():
                        data = images[kind][r]
                        if data is not None:
                            put(topic, build.image(stamp, data))
                writer.flush()  # one chunk per row group
            writer.finish()
        commit_temporary(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# ------------------------------------------------------------------------------------------- reader
@dataclass(frozen=True)
class McapLayout:
    """What an MCAP shard's metadata records say: the priorkit metadata and the row groups."""

    metadata: dict[str, Any]
    rows: tuple[int, ...]
    first_time_ns: tuple[int, ...]
    last_time_ns: tuple[int, ...]

    @property
    def frames(self) -> int:
        """Frames in the shard."""
        return sum(self.rows)

    def row_range(self, row_group: int) -> tuple[int, int]:
        """[start, end) rows of a row group."""
        start = sum(self.rows[:row_group])
        return start, start + self.rows[row_group]


def _layout_from(reader: Any, where: str) -> McapLayout:
    records = {m.name: m.metadata for m in reader.iter_metadata()}
    if METADATA_NAME not in records or METADATA_NAME not in records[METADATA_NAME]:
        raise SchemaError(f"{where} has no priorkit metadata record; it was not written by priorkit")
    try:
        md = json.loads(records[METADATA_NAME][METADATA_NAME])
    except json.JSONDecodeError:
        raise SchemaError(f"{where}: its priorkit metadata is not valid JSON") from None
    check_version(str(md.get("schema", {}).get("version", "")), where)
    lay = records.get(LAYOUT_NAME)
    if lay is None:
        raise SchemaError(f"{where} has no {LAYOUT_NAME} metadata record; it was not written by priorkit")
    return McapLayout(
        metadata=md,
        rows=tuple(int(x) for x in json.loads(lay["rows"])),
        first_time_ns=tuple(int(x) for x in json.loads(lay["first_time_ns"])),
        last_time_ns=tuple(int(x) for x in json.loads(lay["last_time_ns"])),
    )


def _wrap(path: Path, row_group: int | None, exc: Exception) -> ShardError:
    where = f"MCAP shard {path}" + (f" row group {row_group}" if row_group is not None else "")
    return ShardError(
        f"{where} cannot be read ({type(exc).__name__}: {exc}); it is truncated or corrupt: "
        f"run `priorkit validate {path.parent}` and re-extract it"
    )


def read_mcap_layout(path: Any, where: str | None = None) -> McapLayout:
    """The version-checked metadata and row-group layout of an MCAP shard (reads only the summary).

    ``path``: a local path, or an open seekable binary file (a remote object); ``where``: its name in
    messages.

    Raises:
        ShardError: missing, truncated or not MCAP. SchemaError: not priorkit's, or another major version.
    """
    from mcap.reader import make_reader

    if hasattr(path, "read"):
        label = Path(where or "shard.mcap")
        try:
            return _layout_from(make_reader(path, validate_crcs=True), str(label))
        except PriorkitError:
            raise
        except Exception as exc:  # a corrupt file can make the MCAP parser raise anything
            raise _wrap(label, None, exc) from exc
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return _layout_from(make_reader(fh, validate_crcs=True), str(path))
    except PriorkitError:
        raise
    except Exception as exc:  # a corrupt file can make the MCAP parser raise anything
        raise _wrap(path, None, exc) from exc


def _points(line: Any) -> list[tuple[float, float]]:
    return [(p.x, p.y) for p in line.points]


def _iter_rows(reader: Any, layout: McapLayout, start: int, end: int, row_group: int | None) -> Iterator[Any]:
    if row_group is None:
        kwargs: dict[str, Any] = {}
    else:
        kwargs = {
            "starting_at": layout.first_time_ns[row_group],
            "ending_before": layout.last_time_ns[row_group] + 1,
        }
    for _schema, channel, message in reader.iter_messages(log_time_order=False, **kwargs):
        if start <= message.sequence < end:
            yield channel.topic, message


def read_mcap_shard(path: Path, row_group: int | None = None) -> tuple[pa.Table, dict[str, Any]]:
    """Rebuild the Arrow table of schema v1 (and the priorkit metadata) from an MCAP shard.

    ``row_group``: read only that row group (its frames, in order), else the whole shard.

    Raises:
        ShardError: missing, truncated or corrupt (CRC, protobuf, missing messages), naming the file and
            the row group. SchemaError: not priorkit's, or another major schema version.
    """
    from mcap.reader import make_reader

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh, validate_crcs=True)
            layout = _layout_from(reader, str(path))
            if row_group is None:
                start, end = 0, layout.frames
            else:
                if not 0 <= row_group < len(layout.rows):
                    raise ShardError(f"MCAP shard {path} has {len(layout.rows)} row groups, not {row_group + 1}")
                start, end = layout.row_range(row_group)
            table = _rebuild(path, reader, layout, start, end, row_group)
    except PriorkitError:
        raise
    except Exception as exc:  # a corrupt file can make the MCAP / protobuf parsers raise anything
        raise _wrap(path, row_group, exc) from exc
    return table, layout.metadata


def _rebuild(path: Path, reader: Any, layout: McapLayout, start: int, end: int, row_group: int | None) -> pa.Table:
    classes = _foxglove()
    SceneUpdate, CompressedImage = classes["foxglove.SceneUpdate"], classes["foxglove.CompressedImage"]
    n = end - start
    p = int(layout.metadata["window"]["points_per_polyline"])
    frames: list[dict[str, Any] | None] = [None] * n
    lines: dict[str, list[list[list[tuple[float, float]]]]] = {k: [[] for _ in range(n)] for k in _VECTOR_TOPICS}
    images: dict[str, list[bytes | None]] = {k: [None] * n for k in _IMAGE_TOPICS}
    topic_kind = {t: k for k, t in _VECTOR_TOPICS.items()}
    image_kind = {t: k for k, t in _IMAGE_TOPICS.items()}
    for topic, message in _iter_rows(reader, layout, start, end, row_group):
        i = message.sequence - start
        if topic == FRAME_TOPIC:
            frames[i] = json.loads(message.data)
        elif topic in topic_kind:
            update = SceneUpdate.FromString(message.data)
            lines[topic_kind[topic]][i] = [_points(e.lines[0]) if e.lines else [] for e in update.entities]
        elif topic in image_kind:
            images[image_kind[topic]][i] = CompressedImage.FromString(message.data).data
    where = f"MCAP shard {path}" + (f" row group {row_group}" if row_group is not None else "")
    missing = [start + i for i, f in enumerate(frames) if f is None]
    if missing:
        raise ShardError(
            f"{where}: frame rows {missing[:5]} have no {FRAME_TOPIC} message; the file is truncated or "
            f"corrupt: re-extract it"
        )
    schema = arrow_schema(p, layout.metadata, version=str(layout.metadata["schema"]["version"]))
    return _table_from(schema, frames, lines, images, p, where)  # type: ignore[arg-type]


def _fixed_lists(rows: list[list[list[tuple[float, float]]]], p: int, where: str, kind: str) -> pa.Array:
    counts = np.array([len(r) for r in rows], dtype=np.int64)
    flat_pts = [pt for r in rows for line in r for pt in line]
    if any(len(line) != p for r in rows for line in r):
        raise ShardError(f"{where}: a {kind} polyline does not have {p} points; the file is corrupt: re-extract it")
    flat = np.asarray(flat_pts, dtype=np.float32).reshape(-1)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.FixedSizeListArray.from_arrays(pa.array(flat), 2 * p))


def _int8_lists(rows: list[list[int]]) -> pa.Array:
    counts = np.array([len(r) for r in rows], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    flat = np.asarray([c for r in rows for c in r], dtype=np.int8)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, type=pa.int8()))


def _gt_lists(rows: list[list[list[tuple[float, float]]]]) -> pa.Array:
    elem_counts = np.array([len(r) for r in rows], dtype=np.int64)
    vert_counts = np.array([len(line) for r in rows for line in r], dtype=np.int64)
    flat = np.asarray([pt for r in rows for line in r for pt in line], dtype=np.float32).reshape(-1)
    row_off = np.concatenate([[0], np.cumsum(elem_counts)]).astype(np.int32)
    elem_off = np.concatenate([[0], np.cumsum(vert_counts)]).astype(np.int32)
    pts = pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), 2)
    return pa.ListArray.from_arrays(pa.array(row_off), pa.ListArray.from_arrays(pa.array(elem_off), pts))


def _table_from(
    schema: pa.Schema,
    frames: list[dict[str, Any]],
    lines: dict[str, list[list[list[tuple[float, float]]]]],
    images: dict[str, list[bytes | None]],
    p: int,
    where: str,
) -> pa.Table:
    columns: dict[str, pa.Array] = {}
    for name in _SCALARS:
        columns[name] = pa.array([f[name] for f in frames], type=schema.field(name).type)
    for kind in ("hd", "sd"):
        columns[f"{kind}_points"] = _fixed_lists(lines[kind], p, where, kind)
    columns["gt_points"] = _gt_lists(lines["gt"])
    for kind in ("hd", "sd", "gt"):
        columns[f"{kind}_class"] = _int8_lists([f[f"{kind}_class"] for f in frames])
    columns["hd_offset"] = pa.array([f["hd_offset"] for f in frames], type=schema.field("hd_offset").type)
    for kind in _IMAGE_TOPICS:
        columns[kind] = pa.array(images[kind], type=pa.binary())
    for name in _V11_COLUMNS:
        if name in schema.names:
            columns[name] = pa.array([f.get(name) for f in frames], type=schema.field(name).type)
    for name in ("present", "absent_reason"):
        columns[name] = pa.array(
            [{k: f[name].get(k) for k in PRESENCE_FIELDS} for f in frames], type=schema.field(name).type
        )
    return pa.Table.from_arrays([columns[f.name].cast(f.type) for f in schema], schema=schema)
