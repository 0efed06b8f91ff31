"""The fleet benchmark's synthetic logs are valid GPS logs along real roads at plausible speeds."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyproj

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import bench_fleet  # noqa: E402

from priorkit.sources.logs import read_gps_log  # noqa: E402


def test_fleet_logs_read_back_with_plausible_speeds_and_headings(tmp_path):
    bench_fleet.write_fleet(tmp_path, 3, 150)
    geod = pyproj.Geod(ellps="WGS84")
    starts = []
    for i in range(3):
        log = read_gps_log(tmp_path / f"log_{i:04d}.parquet")  # the reader's own checks: heading vs track, times
        assert len(log) == 150
        assert np.all(np.diff(log.timestamp_ns) == 100_000_000)
        az, _, dist = geod.inv(log.lon_deg[:-1], log.lat_deg[:-1], log.lon_deg[1:], log.lat_deg[1:])
        speed = dist / 0.1
        assert 2.9 < speed.min() and speed.max() < 16.1  # 3..16 m/s, arc length along the road >= chord
        starts.append((float(log.lat_deg[0]), float(log.lon_deg[0])))
        # Pittsburgh, inside the bundled extract.
        assert 40.35 < log.lat_deg.min() and log.lat_deg.max() < 40.51
        assert -80.11 < log.lon_deg.min() and log.lon_deg.max() < -79.85
    assert len(set(starts)) == 3  # seeded per log: different drives
    # Seeded: the same fleet again is byte-for-byte the same data.
    bench_fleet.write_fleet(tmp_path / "again", 1, 150)
    a = read_gps_log(tmp_path / "log_0000.parquet")
    b = read_gps_log(tmp_path / "again" / "log_0000.parquet")
    np.testing.assert_array_equal(a.lat_deg, b.lat_deg)
