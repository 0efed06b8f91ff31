"""Schema v1 as Arrow: built from ``schemas/frame.json``, never spelled twice.

- :func:`arrow_schema` parses the definition's type strings (``list<fixed_size_list<float32, 2P>>`` …)
  into a ``pyarrow.Schema`` for a window's P.
- :class:`FrameRecord` is one frame in memory; :func:`records_to_table` / :func:`table_to_records` convert
  between records and Arrow tables (the Parquet and MCAP writers and readers share them).
- :func:`shard_metadata` builds the ``priorkit`` key-value metadata; :func:`check_version` enforces that a
  reader accepts newer minor versions and refuses another major one.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from priorkit.errors import SchemaError
from priorkit.geometry.ego_state import EgoFrame
from priorkit.priors.base import PRIOR_NAMES, Absent, ElementSet, EncodedImage, VectorPrior
from priorkit.schemas import frame_schema_definition

__all__ = [
    "SCHEMA_VERSION",
    "METADATA_KEY",
    "PRESENCE_FIELDS",
    "FrameRecord",
    "parse_type",
    "arrow_schema",
    "records_to_table",
    "table_to_records",
    "shard_metadata",
    "read_metadata",
    "check_version",
    "schema_markdown",
    "EGO_COLUMNS",
    "NO_EGO_IN_V1_0",
    "columns_of_version",
]

SCHEMA_VERSION: str = frame_schema_definition()["version"]
METADATA_KEY = b"priorkit"
#: The ego-state columns of schema v1.1 (null together, with ``ego_absent_reason``, where a frame has none).
EGO_COLUMNS: tuple[str, ...] = (
    "ego_future", "ego_future_valid", "ego_velocity", "ego_acceleration", "ego_yaw_rate", "command",
)
#: The reason a reader gives for the ego state of a shard written before v1.1.
NO_EGO_IN_V1_0 = "the shard was written with frame schema v1.0, which has no ego state; re-extract it"
#: The presence / absent_reason struct fields: the four priors in the paper's order, then the ground truth.
PRESENCE_FIELDS: tuple[str, ...] = PRIOR_NAMES + ("gt",)

_PRIMITIVES: dict[str, pa.DataType] = {
    "string": pa.string(),
    "binary": pa.binary(),
    "bool": pa.bool_(),
    "int8": pa.int8(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
}


def _split_top(text: str) -> list[str]:
    """Split ``a, b<c, d>, e`` at top-level commas."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch == "<":
            depth += 1
        elif ch == ">":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur.strip())
    return parts


def parse_type(text: str, symbols: dict[str, int]) -> pa.DataType:
    """Parse a schema type string into an Arrow type.

    Grammar: a primitive (``string``, ``binary``, ``bool``, ``int8``, ``int32``, ``int64``, ``float32``,
    ``float64``), ``list<T>``, ``fixed_size_list<T, N>`` where N is an integer or ``kS`` for a symbol S
    (``2P``), or ``struct<name: T, ...>``.
    """
    text = text.strip()
    if text in _PRIMITIVES:
        return _PRIMITIVES[text]
    m = re.fullmatch(r"(\w+)<(.*)>", text)
    if not m:
        raise SchemaError(f"unknown type {text!r} in the frame schema definition")
    kind, inner = m.group(1), m.group(2)
    if kind == "list":
        return pa.list_(parse_type(inner, symbols))
    if kind == "fixed_size_list":
        item, size = _split_top(inner)
        sm = re.fullmatch(r"(\d*)([A-Za-z]\w*)?", size.strip())
        if not sm:
            raise SchemaError(f"bad fixed_size_list size {size!r}")
        factor = int(sm.group(1)) if sm.group(1) else 1
        n = factor * symbols[sm.group(2)] if sm.group(2) else factor
        return pa.list_(parse_type(item, symbols), n)
    if kind == "struct":
        fields = []
        for part in _split_top(inner):
            name, _, typ = part.partition(":")
            fields.append(pa.field(name.strip(), parse_type(typ, symbols)))
        return pa.struct(fields)
    raise SchemaError(f"unknown type constructor {kind!r} in the frame schema definition")


def _minor(version: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)\.(\d+)", version)
    if not m:
        raise SchemaError(f"schema version {version!r} is not major.minor")
    return int(m.group(1)), int(m.group(2))


def columns_of_version(version: str | None = None) -> list[dict[str, Any]]:
    """The column definitions of schema ``version`` (default: this one): those whose ``since`` (1.0 when
    not given) is not newer. A newer minor than this priorkit knows gets every column it knows."""
    columns = frame_schema_definition()["columns"]
    if version is None:
        return list(columns)
    want = _minor(version)
    return [c for c in columns if _minor(c.get("since", "1.0")) <= want]


def arrow_schema(
    points_per_polyline: int, metadata: dict[str, Any] | None = None, version: str | None = None
) -> pa.Schema:
    """The frame schema as a ``pyarrow.Schema`` for P = ``points_per_polyline``, with optional priorkit
    metadata; ``version`` "1.0" gives the columns of that version (default: the current one)."""
    symbols = {"P": points_per_polyline}
    fields = [
        pa.field(c["name"], parse_type(c["type"], symbols), nullable=c["nullable"]) for c in columns_of_version(version)
    ]
    md = {METADATA_KEY: json.dumps(metadata, sort_keys=True).encode()} if metadata is not None else None
    return pa.schema(fields, metadata=md)


@dataclass(frozen=True)
class FrameRecord:
    """One frame: its pose and the outcome of each prior (a value or :class:`Absent`).

    ``hd`` / ``sd``: :class:`VectorPrior`; ``satellite`` / ``sd_raster``: :class:`EncodedImage`;
    ``gt``: :class:`ElementSet`. ``hd_offset``: (x_m, y_m, theta_rad) of the HD perturbation, or None.
    """

    log_id: str
    frame_index: int
    timestamp_ns: int
    frame_source: str
    split: str | None
    lat: float
    lon: float
    yaw: float
    ego_x: float
    ego_y: float
    hd: VectorPrior | Absent
    sd: VectorPrior | Absent
    satellite: EncodedImage | Absent
    sd_raster: EncodedImage | Absent
    gt: ElementSet | Absent
    hd_offset: tuple[float, float, float] | None = None
    sample_token: str | None = None
    ego: EgoFrame | Absent = Absent("no ego state was computed for this frame")

    def presence(self) -> dict[str, bool]:
        """``{prior: present}`` for hd, sd, satellite, sd_raster, gt."""
        return {name: not isinstance(getattr(self, name), Absent) for name in PRESENCE_FIELDS}

    def reasons(self) -> dict[str, str | None]:
        """``{prior: reason}``; None where present."""
        return {
            name: (v.reason if isinstance(v := getattr(self, name), Absent) else None) for name in PRESENCE_FIELDS
        }


def _polyline_column(values: Sequence[VectorPrior | Absent], p: int) -> tuple[pa.Array, pa.Array]:
    counts = np.array([v.count if isinstance(v, VectorPrior) else 0 for v in values], dtype=np.int32)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    present = [v for v in values if isinstance(v, VectorPrior) and v.count]
    flat = (
        np.concatenate([v.points.reshape(-1) for v in present]).astype(np.float32)
        if present
        else np.zeros(0, np.float32)
    )
    cls = (
        np.concatenate([v.classes for v in present]).astype(np.int8) if present else np.zeros(0, np.int8)
    )
    points = pa.ListArray.from_arrays(pa.array(offsets), pa.FixedSizeListArray.from_arrays(pa.array(flat), 2 * p))
    classes = pa.ListArray.from_arrays(pa.array(offsets), pa.array(cls, type=pa.int8()))
    return points, classes


def _gt_column(values: Sequence[ElementSet | Absent]) -> tuple[pa.Array, pa.Array]:
    elem_counts, coords, vert_counts, classes = [], [], [], []
    for v in values:
        if isinstance(v, ElementSet) and v.count:
            elem_counts.append(v.count)
            coords.append(np.asarray(v.coords, np.float32).reshape(-1, 2))
            vert_counts.append(np.diff(v.offsets))
            classes.append(np.asarray(v.classes, np.int8))
        else:
            elem_counts.append(0)
    row_offsets = np.concatenate([[0], np.cumsum(elem_counts)]).astype(np.int32)
    vc = np.concatenate(vert_counts) if vert_counts else np.zeros(0, np.int64)
    elem_offsets = np.concatenate([[0], np.cumsum(vc)]).astype(np.int32)
    flat = np.concatenate(coords).reshape(-1) if coords else np.zeros(0, np.float32)
    pts = pa.FixedSizeListArray.from_arrays(pa.array(flat.astype(np.float32)), 2)
    elements = pa.ListArray.from_arrays(pa.array(elem_offsets), pts)
    gt_points = pa.ListArray.from_arrays(pa.array(row_offsets), elements)
    cls = np.concatenate(classes) if classes else np.zeros(0, np.int8)
    gt_class = pa.ListArray.from_arrays(pa.array(row_offsets), pa.array(cls, type=pa.int8()))
    return gt_points, gt_class


def records_to_table(records: Sequence[FrameRecord], schema: pa.Schema) -> pa.Table:
    """Build the Arrow table of ``schema`` (v1.0 or v1.1: its columns decide) for frames, vectorised per column."""
    p = schema.field("sd_points").type.value_type.list_size // 2
    hd_points, hd_class = _polyline_column([r.hd for r in records], p)
    sd_points, sd_class = _polyline_column([r.sd for r in records], p)
    gt_points, gt_class = _gt_column([r.gt for r in records])
    offset_type = schema.field("hd_offset").type
    offsets = pa.array(
        [None if r.hd_offset is None else dict(zip(("x_m", "y_m", "theta_rad"), r.hd_offset)) for r in records],
        type=offset_type,
    )
    presence = [r.presence() for r in records]
    reasons = [r.reasons() for r in records]
    columns: dict[str, pa.Array] = {
        "log_id": pa.array([r.log_id for r in records], pa.string()),
        "frame_index": pa.array([r.frame_index for r in records], pa.int32()),
        "timestamp_ns": pa.array([r.timestamp_ns for r in records], pa.int64()),
        "frame_source": pa.array([r.frame_source for r in records], pa.string()),
        "split": pa.array([r.split for r in records], pa.string()),
        "lat": pa.array([r.lat for r in records], pa.float64()),
        "lon": pa.array([r.lon for r in records], pa.float64()),
        "yaw": pa.array([r.yaw for r in records], pa.float64()),
        "ego_x": pa.array([r.ego_x for r in records], pa.float64()),
        "ego_y": pa.array([r.ego_y for r in records], pa.float64()),
        "hd_points": hd_points,
        "hd_class": hd_class,
        "hd_offset": offsets,
        "sd_points": sd_points,
        "sd_class": sd_class,
        "gt_points": gt_points,
        "gt_class": gt_class,
        "satellite": pa.array(
            [r.satellite.data if isinstance(r.satellite, EncodedImage) else None for r in records], pa.binary()
        ),
        "sd_raster": pa.array(
            [r.sd_raster.data if isinstance(r.sd_raster, EncodedImage) else None for r in records], pa.binary()
        ),
        "present": pa.array(presence, type=schema.field("present").type),
        "absent_reason": pa.array(reasons, type=schema.field("absent_reason").type),
        "sample_token": pa.array([r.sample_token for r in records], pa.string()),
        **_ego_columns([r.ego for r in records]),
    }
    return pa.Table.from_arrays([columns[f.name].cast(f.type) for f in schema], schema=schema)


def _ego_columns(values: Sequence[EgoFrame | Absent]) -> dict[str, pa.Array]:
    """The v1.1 ego-state columns of frames (null where Absent, its reason in ``ego_absent_reason``)."""
    has = np.array([isinstance(v, EgoFrame) for v in values], bool)
    mask = pa.array(~has)
    ego = [v for v in values if isinstance(v, EgoFrame)]
    counts = np.array([v.future_m.shape[0] if isinstance(v, EgoFrame) else 0 for v in values], np.int32)
    offsets = pa.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32))
    fut = np.concatenate([v.future_m.reshape(-1) for v in ego]).astype(np.float32) if ego else np.zeros(0, np.float32)
    val = np.concatenate([np.asarray(v.future_valid, bool) for v in ego]) if ego else np.zeros(0, bool)

    def pairs(name: str) -> pa.Array:
        flat = np.zeros((len(values), 2), np.float32)
        for i, v in enumerate(values):
            if isinstance(v, EgoFrame):
                flat[i] = getattr(v, name)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), 2, mask=mask)

    return {
        "ego_future": pa.ListArray.from_arrays(offsets, pa.FixedSizeListArray.from_arrays(pa.array(fut), 2), mask=mask),
        "ego_future_valid": pa.ListArray.from_arrays(offsets, pa.array(val, pa.bool_()), mask=mask),
        "ego_velocity": pairs("velocity_mps"),
        "ego_acceleration": pairs("acceleration_mps2"),
        "ego_yaw_rate": pa.array(
            [v.yaw_rate_radps if isinstance(v, EgoFrame) else None for v in values], pa.float32()
        ),
        "command": pa.array([v.command if isinstance(v, EgoFrame) else None for v in values], pa.string()),
        "ego_absent_reason": pa.array([v.reason if isinstance(v, Absent) else None for v in values], pa.string()),
    }


def _ego_from(row: dict[str, Any]) -> EgoFrame | Absent:
    """A row's ego state (v1.0 rows have none)."""
    if "ego_future" not in row:
        return Absent(NO_EGO_IN_V1_0)
    if row["ego_future"] is None:
        return Absent(row.get("ego_absent_reason") or "")
    fut = row["ego_future"]
    return EgoFrame(
        future_m=np.asarray(fut, np.float32).reshape(-1, 2),
        future_valid=np.asarray(row["ego_future_valid"], bool),
        velocity_mps=tuple(row["ego_velocity"]),
        acceleration_mps2=tuple(row["ego_acceleration"]),
        yaw_rate_radps=row["ego_yaw_rate"],
        command=row["command"],
    )


def _vector_from(points: list, classes: list, p: int) -> VectorPrior:
    pts = np.asarray(points, dtype=np.float32).reshape(-1, p, 2) if points else np.zeros((0, p, 2), np.float32)
    return VectorPrior(points=pts, classes=np.asarray(classes, dtype=np.int8).reshape(-1))


def table_to_records(table: pa.Table, image_encoding: str | None = None) -> list[FrameRecord]:
    """Rebuild :class:`FrameRecord` s from an Arrow table of schema v1 (the inverse of :func:`records_to_table`).

    ``image_encoding``: the satellite encoding recorded in the metadata (PNG raster is always "png").
    """
    p = table.schema.field("sd_points").type.value_type.list_size // 2
    rows = table.to_pylist()
    out = []
    sat_enc = image_encoding or "jpeg"
    for row in rows:
        present, reason = row["present"], row["absent_reason"]

        def pick(name: str, value: Any) -> Any:
            return value if present[name] else Absent(reason[name] or "")

        gt: ElementSet | Absent
        if present["gt"]:
            elems = row["gt_points"]
            counts = [len(e) for e in elems]
            coords = (
                np.asarray([pt for e in elems for pt in e], np.float32).reshape(-1, 2)
                if elems
                else np.zeros((0, 2), np.float32)
            )
            gt = ElementSet(
                coords=coords,
                offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                classes=np.asarray(row["gt_class"], np.int8),
            )
        else:
            gt = Absent(reason["gt"] or "")
        off = row["hd_offset"]
        out.append(
            FrameRecord(
                log_id=row["log_id"],
                frame_index=row["frame_index"],
                timestamp_ns=row["timestamp_ns"],
                frame_source=row["frame_source"],
                split=row["split"],
                lat=row["lat"],
                lon=row["lon"],
                yaw=row["yaw"],
                ego_x=row["ego_x"],
                ego_y=row["ego_y"],
                hd=pick("hd", _vector_from(row["hd_points"], row["hd_class"], p)),
                sd=pick("sd", _vector_from(row["sd_points"], row["sd_class"], p)),
                satellite=pick("satellite", EncodedImage(row["satellite"] or b"", sat_enc)),
                sd_raster=pick("sd_raster", EncodedImage(row["sd_raster"] or b"", "png")),
                gt=gt,
                hd_offset=None if off is None else (off["x_m"], off["y_m"], off["theta_rad"]),
                sample_token=row.get("sample_token"),
                ego=_ego_from(row),
            )
        )
    return out


def shard_metadata(
    *,
    window_json: dict[str, Any],
    crs_json: dict[str, Any],
    sources: dict[str, Any],
    config_hash: str,
    log_id: str,
    priorkit_version: str,
) -> dict[str, Any]:
    """The ``priorkit`` key-value metadata of a shard (Parquet) / file metadata (MCAP)."""
    from priorkit.schemas import (
        ELEMENT_CLASS_NAMES,
        ELEMENT_PALETTE_RGB,
        SD_CLASS_NAMES,
        SD_PALETTE_RGB,
    )

    attribution = sorted({a for s in sources.values() if isinstance(s, dict) for a in s.get("attribution", [])})
    return {
        "schema": {"name": frame_schema_definition()["name"], "version": SCHEMA_VERSION},
        "priorkit_version": priorkit_version,
        "config_hash": config_hash,
        "log_id": log_id,
        "window": window_json,
        "crs": crs_json,
        "sd_classes": {"names": list(SD_CLASS_NAMES), "palette_rgb": [list(c) for c in SD_PALETTE_RGB]},
        "element_classes": {
            "names": list(ELEMENT_CLASS_NAMES),
            "palette_rgb": [list(c) for c in ELEMENT_PALETTE_RGB],
        },
        "priors_order": list(PRIOR_NAMES),
        "sources": sources,
        "attribution": attribution,
    }


def read_metadata(schema: pa.Schema, where: str) -> dict[str, Any]:
    """The ``priorkit`` metadata of a shard's Arrow schema, version-checked.

    Raises:
        SchemaError: no priorkit metadata, or a schema of another major version.
    """
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise SchemaError(f"{where} has no priorkit metadata; it was not written by priorkit (or was rewritten)")
    try:
        md = json.loads(raw)
    except json.JSONDecodeError:
        raise SchemaError(f"{where}: its priorkit metadata is not valid JSON") from None
    check_version(str(md.get("schema", {}).get("version", "")), where)
    return md


def check_version(version: str, where: str) -> None:
    """Accept this major version with any minor; refuse another major with a clear error."""
    m = re.fullmatch(r"(\d+)\.(\d+)", version)
    if not m:
        raise SchemaError(f"{where}: schema version {version!r} is not major.minor")
    mine = int(SCHEMA_VERSION.split(".")[0])
    if int(m.group(1)) != mine:
        raise SchemaError(
            f"{where} uses frame schema v{version}, but this priorkit reads v{mine}.x; "
            f"install a priorkit release that reads v{m.group(1)}.x, or re-extract the shards"
        )


def schema_markdown() -> str:
    """The schema reference page (``docs/schema.md``), generated from ``schemas/frame.json``."""
    d = frame_schema_definition()
    lines = [
        f"# Frame schema v{d['version']}",
        "",
        "Generated from `schemas/frame.json` by `python -m priorkit.shards.schema`; do not edit by hand.",
        "",
        d["description"],
        "",
        *[f"- `{k}`: {v}" for k, v in d.get("symbols", {}).items()],
        "",
        "| column | type | nullable | units | since | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for c in d["columns"]:
        lines.append(
            f"| `{c['name']}` | `{c['type']}` | {'yes' if c['nullable'] else 'no'} | {c['units']} | "
            f"{c.get('since', '1.0')} | {c['meaning']} |"
        )
    lines += [
        "",
        "Versioning: a new column is a minor version (readers accept newer minors); anything else is a major",
        "version, which readers refuse with an error naming the file. `since`: the version that added the",
        "column. Readers accept v1.0 shards (no `sample_token`, no ego state: a Dataset item reports the ego",
        "state absent with that reason); `priorkit validate` checks each shard against the columns of the",
        "version it declares. The ego state is defined in `docs/ego_state.md`.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover - docs generator
    print(schema_markdown())
