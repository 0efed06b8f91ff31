"""Frame sources: the frame-rate rule, the real Argoverse 2 log, GPS logs, and bad logs."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq
import pytest

from priorkit.errors import LogError
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.logs import read_gps_log, select_frames

ROOT = Path(__file__).parents[2]
LOG = ROOT / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def test_select_frames_hand_worked():
    # poses at 0, 40, 95, 210, 300 ms; 10 Hz frames at 0, 100, 200, 300 ms.
    ts = np.array([0, 40, 95, 210, 300]) * 1_000_000
    k, t, pick = select_frames(ts, 10.0)
    assert k.tolist() == [0, 1, 2, 3]
    assert t.tolist() == [0, 100_000_000, 200_000_000, 300_000_000]
    assert pick.tolist() == [0, 2, 3, 4]
    # A gap: no pose within 50 ms of 100 ms → no frame 1.
    ts = np.array([0, 160, 200]) * 1_000_000
    k, _, pick = select_frames(ts, 10.0)
    assert k.tolist() == [0, 2] and pick.tolist() == [0, 2]
    # No rate: every pose.
    k, t, pick = select_frames(ts, None)
    assert k.tolist() == [0, 1, 2] and t.tolist() == ts.tolist()


def test_real_av2_log_frames():
    frames = read_av2_log(LOG)
    # 15.94 s of poses at 10 Hz: frames 0..159, every one has a pose within 50 ms.
    assert len(frames) == 160
    assert frames.frame_index.tolist() == list(range(160))
    assert np.all(np.diff(frames.timestamp_ns) == 100_000_000)
    assert frames.crs.name == "av2:PIT"
    assert frames.split[0] is None
    assert frames.map_path is not None and frames.map_path.name.endswith("PIT_city_57819.json")
    # Downtown Pittsburgh.
    assert 40.44 < frames.lat_deg.min() < frames.lat_deg.max() < 40.445
    assert -79.997 < frames.lon_deg.min() < frames.lon_deg.max() < -79.994
    two_hz = read_av2_log(LOG, rate_hz=2.0)
    # 2 Hz: frames at 0, 0.5, ..., 16.0 s; the last pose (15.94 s) is within 0.25 s of 16.0 s.
    assert two_hz.frame_index.tolist() == list(range(33))
    np.testing.assert_allclose(two_hz.x_m[:32], frames.x_m[::5], atol=0.05)


def test_split_from_folder(tmp_path):
    dst = tmp_path / "sensor" / "val" / LOG.name
    shutil.copytree(LOG, dst)
    assert read_av2_log(dst).split[0] == "val"
    # Only the log's own parent folder counts, not a "test" folder further up.
    deeper = tmp_path / "test" / "runs" / LOG.name
    shutil.copytree(LOG, deeper)
    assert read_av2_log(deeper).split[0] is None


def _copy_with(tmp_path: Path, table: pa.Table) -> Path:
    dst = tmp_path / LOG.name
    shutil.copytree(LOG, dst)
    feather.write_feather(table, dst / "city_SE3_egovehicle.feather")
    return dst


def test_bad_av2_logs_name_file_and_row(tmp_path):
    table = feather.read_table(LOG / "city_SE3_egovehicle.feather")
    with pytest.raises(LogError, match="lacks column.*qz"):
        read_av2_log(_copy_with(tmp_path / "a", table.drop_columns(["qz"])))
    tx = table.column("tx_m").to_numpy().copy()
    tx[17] = np.nan
    nan_table = table.set_column(table.schema.get_field_index("tx_m"), "tx_m", pa.array(tx))
    with pytest.raises(LogError, match=r"row 17 has a non-finite tx_m"):
        read_av2_log(_copy_with(tmp_path / "b", nan_table))
    with pytest.raises(LogError, match="has no poses"):
        read_av2_log(_copy_with(tmp_path / "c", table.slice(0, 0)))
    truncated = _copy_with(tmp_path / "d", table)
    data = (truncated / "city_SE3_egovehicle.feather").read_bytes()
    (truncated / "city_SE3_egovehicle.feather").write_bytes(data[: len(data) // 3])
    with pytest.raises(LogError, match="truncated"):
        read_av2_log(truncated)
    with pytest.raises(LogError, match="does not exist"):
        read_av2_log(tmp_path / "missing-log")
    no_map = _copy_with(tmp_path / "e", table)
    shutil.rmtree(no_map / "map")
    with pytest.raises(LogError, match="cannot tell the city"):
        read_av2_log(no_map)
    assert read_av2_log(no_map, city="PIT").crs.name == "av2:PIT"


def _gps_rows(n: int = 30) -> dict[str, np.ndarray]:
    t = np.arange(n) * 0.1
    return {
        "timestamp_s": t,
        "lat": 60.17 + 1e-5 * np.arange(n),
        "lon": np.full(n, 24.94),
        "heading_deg": np.full(n, 0.0),
    }


def test_gps_log_csv_and_parquet_agree(tmp_path):
    rows = _gps_rows()
    csv = tmp_path / "drive.csv"
    header = ",".join(rows)
    body = "\n".join(",".join(repr(float(rows[k][i])) for k in rows) for i in range(len(rows["lat"])))
    csv.write_text(header + "\n" + body + "\n")
    parquet = tmp_path / "drive.parquet"
    pq.write_table(pa.table(rows), parquet)
    a, b = read_gps_log(csv), read_gps_log(parquet)
    assert len(a) == len(b) == 30
    np.testing.assert_allclose(a.x_m, b.x_m)
    # Centred on the first fix, driving north: x ≈ 0, y grows ~1.11 m per fix; heading 0 (north) → yaw +pi/2.
    assert abs(a.x_m[0]) < 1e-6 and abs(a.y_m[0]) < 1e-6
    assert a.y_m[1] == pytest.approx(1.113, abs=0.01)
    np.testing.assert_allclose(a.yaw_rad, np.pi / 2, atol=1e-6)
    assert a.crs.name == "tmerc@first-fix"
    assert len(read_gps_log(parquet, rate_hz=5.0)) == 15


def test_bad_gps_logs(tmp_path):
    rows = _gps_rows()
    rows["lat"][4] = np.nan
    bad = tmp_path / "nan.parquet"
    pq.write_table(pa.table(rows), bad)
    with pytest.raises(LogError, match=r"nan.parquet: row 4 has a non-finite lat"):
        read_gps_log(bad)
    rows = _gps_rows()
    del rows["heading_deg"]
    missing = tmp_path / "noheading.parquet"
    pq.write_table(pa.table(rows), missing)
    with pytest.raises(LogError, match="no heading column"):
        read_gps_log(missing)
    empty = tmp_path / "empty.csv"
    empty.write_text("timestamp_s,lat,lon,heading_deg\n")
    with pytest.raises(LogError, match="no rows"):
        read_gps_log(empty)
    floats = tmp_path / "float_ns.csv"
    floats.write_text("timestamp_ns,lat,lon,heading_deg\n1.7e18,60.1,24.9,0\n1700000000100000000,60.1,24.9,0\n")
    assert read_gps_log(floats).timestamp_ns.tolist() == [1_700_000_000_000_000_000, 1_700_000_000_100_000_000]
    text = tmp_path / "text.csv"
    text.write_text("timestamp_s,lat,lon,heading_deg\n0,60.1,24.9,0\n0.1,north,24.9,0\n")
    with pytest.raises(LogError, match=r"row 1 \(line 3\) has a lat that is not a number"):
        read_gps_log(text)
