"""Real inputs made wrong: the demo Argoverse 2 log, the demo GPS drive and real OSM extracts, mutated.

Each ``write_*`` function writes one damaged copy under the folder it is given and returns its path. The
sources are the real files of this repository (``examples/pittsburgh/data``, ``tests/data``); nothing is
synthetic but the damage. Used by ``tests/sources/test_pose_checks.py``,
``tests/sources/test_osm_missing_nodes.py`` and ``benchmarks/bench_bad_inputs.py`` (before/after figures).
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import osmium
import pyarrow as pa
import pyarrow.feather as feather

from priorkit.sources.logs import select_frames

ROOT = Path(__file__).resolve().parents[2]
AV2_LOG = ROOT / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
AV2_POSES = AV2_LOG / "city_SE3_egovehicle.feather"
GPS_DRIVE = ROOT / "examples/pittsburgh/data/gps_drive.csv"
PITTSBURGH_OSM = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"
OAKLAND_OSM = ROOT / "tests/data/west-oakland.osm.bz2"


# ------------------------------------------------------------------------------------ Argoverse 2 poses


def av2_table() -> pa.Table:
    """The demo log's 2,637 poses as stored (timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m)."""
    return feather.read_table(AV2_POSES)


def av2_frame_rows(table: pa.Table, rate_hz: float = 10.0) -> np.ndarray:
    """Row (in the file) of the pose each frame takes at ``rate_hz``, [F] int64."""
    ts = table.column("timestamp_ns").to_numpy()
    order = np.argsort(ts, kind="stable")
    _, _, pick = select_frames(ts[order], rate_hz)
    return order[pick]


def write_av2_log(folder: Path, table: pa.Table) -> Path:
    """A copy of the demo log folder (its map included) under ``folder`` with ``table`` as its poses."""
    dst = Path(folder) / AV2_LOG.name
    shutil.copytree(AV2_LOG, dst)
    feather.write_feather(table, dst / AV2_POSES.name)
    return dst


def _with_column(table: pa.Table, name: str, values: np.ndarray) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, pa.array(values))


def write_av2_conflicting_duplicates(folder: Path, frames: int = 35, offset_m: float = 50.0) -> Path:
    """The poses of the first ``frames`` frames each repeated at the same timestamp ``offset_m`` metres
    east, the wrong copy first in the file (the round-1 reader kept it: those frames 50 m off)."""
    table = av2_table()
    rows = av2_frame_rows(table)[:frames]
    wrong = table.take(pa.array(rows))
    wrong = _with_column(wrong, "tx_m", wrong.column("tx_m").to_numpy() + offset_m)
    return write_av2_log(folder, pa.concat_tables([wrong, table]))


def write_av2_exact_duplicates(folder: Path, rows: int = 35) -> Path:
    """Every 10th of the first ``rows`` * 10 poses written twice, identical."""
    table = av2_table()
    again = table.take(pa.array(np.arange(rows) * 10))
    return write_av2_log(folder, pa.concat_tables([table, again]))


def write_av2_bad_quaternion(folder: Path, frame: int = 17, scale: float = 0.0) -> Path:
    """The quaternion of the pose frame ``frame`` takes multiplied by ``scale`` (0: all zero)."""
    table = av2_table()
    row = int(av2_frame_rows(table)[frame])
    for name in ("qw", "qx", "qy", "qz"):
        q = table.column(name).to_numpy().copy()
        q[row] *= scale
        table = _with_column(table, name, q)
    return write_av2_log(folder, table)


def write_av2_time_unit(folder: Path, ns_per_unit: int = 1_000_000) -> Path:
    """The timestamps written in another unit (1e6: milliseconds, 1e9: seconds), still named timestamp_ns."""
    table = av2_table()
    ts = table.column("timestamp_ns").to_numpy() // ns_per_unit
    return write_av2_log(folder, _with_column(table, "timestamp_ns", ts.astype(np.int64)))


# ------------------------------------------------------------------------------------------- GPS drive


def gps_columns() -> dict[str, np.ndarray]:
    """The demo GPS drive (160 fixes at 10 Hz): timestamp_s, lat, lon, heading_deg as float64 arrays."""
    with GPS_DRIVE.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {name: np.array([float(r[name]) for r in rows]) for name in rows[0]}


def write_gps_csv(path: Path, columns: dict[str, np.ndarray]) -> Path:
    """Write columns as a GPS CSV (full precision)."""
    names = list(columns)
    n = len(columns[names[0]])
    lines = [",".join(names)] + [",".join(repr(float(columns[c][i])) for c in names) for i in range(n)]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def write_gps_swapped(path: Path) -> Path:
    """The drive with its lat and lon columns swapped (both still in range: -79.99, 40.44)."""
    c = gps_columns()
    c["lat"], c["lon"] = c["lon"].copy(), c["lat"].copy()
    return write_gps_csv(path, c)


def write_gps_heading_radians(path: Path) -> Path:
    """The drive with heading_deg holding radians."""
    c = gps_columns()
    c["heading_deg"] = np.radians(c["heading_deg"])
    return write_gps_csv(path, c)


def write_gps_heading_ccw_from_east(path: Path) -> Path:
    """The drive with heading_deg holding a yaw counter-clockwise from east, in degrees."""
    c = gps_columns()
    c["heading_deg"] = (90.0 - c["heading_deg"]) % 360.0
    return write_gps_csv(path, c)


def write_gps_ms_as_ns(path: Path) -> Path:
    """The drive's times in milliseconds written as timestamp_ns."""
    c = gps_columns()
    t = c.pop("timestamp_s")
    return write_gps_csv(path, {"timestamp_ns": np.round(t * 1000.0), **c})


def write_gps_duplicates(path: Path, exact: bool, rows: int = 10) -> Path:
    """The first ``rows`` even fixes written twice: identical (``exact``) or 50 m further north."""
    c = gps_columns()
    idx = np.arange(rows) * 2
    extra = {k: v[idx].copy() for k, v in c.items()}
    if not exact:
        extra["lat"] = extra["lat"] + 50.0 / 111_000.0
    return write_gps_csv(path, {k: np.concatenate([v, extra[k]]) for k, v in c.items()})


def write_gps_null_island(path: Path, row: int = 40) -> Path:
    """The drive with one fix at lat = lon = 0 (a receiver's "no fix")."""
    c = gps_columns()
    c["lat"][row] = 0.0
    c["lon"][row] = 0.0
    return write_gps_csv(path, c)


# ------------------------------------------------------------------------------------------------- OSM


def write_osm_without_nodes(src: Path, dst: Path, fraction: float = 0.2, seed: int = 0) -> Path:
    """Copy an OSM file dropping ``fraction`` of its nodes at random (seeded); ways and relations kept whole.

    The format follows ``dst``'s name (``.osm`` XML, ``.osm.pbf``); the header's bounding box is kept.
    """
    reader = osmium.io.Reader(str(src), osmium.osm.osm_entity_bits.NOTHING)
    try:
        header = reader.header()
    finally:
        reader.close()
    rng = np.random.default_rng(seed)
    writer = osmium.SimpleWriter(str(dst), header=header, overwrite=True)
    try:
        for obj in osmium.FileProcessor(str(src)):
            if obj.is_node():
                if rng.random() >= fraction:
                    writer.add_node(obj)
            elif obj.is_way():
                writer.add_way(obj)
            elif obj.is_relation():
                writer.add_relation(obj)
    finally:
        writer.close()
    return Path(dst)
