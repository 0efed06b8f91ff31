"""Argoverse 2 motion-forecasting scenarios written by the av2 package itself, from the real demo log.

The AV track is the demo log's own poses (10 Hz, city frame, yaw from its quaternions) for 110 timesteps
from ``first``; the focal track is a lead vehicle that drives the same path 2 s ahead; a pedestrian track
is observed for part of the scenario. The map archive is the demo log's (same city frame), named
``log_map_archive_<scenario_id>.json``. Writing goes through
``av2.datasets.motion_forecasting.scenario_serialization.serialize_argoverse_scenario_parquet``, so the
files are the official format, independent of priorkit's reader. Used by tests/sources/test_av2_scenario.py
and benchmarks/bench_av2_scenario.py.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DEMO_LOG = ROOT / "examples" / "pittsburgh" / "data" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
DEMO_MAP = DEMO_LOG / "map" / "log_map_archive_adcf7d18-0510-35b0-a2fa-b4cea13a6d76____PIT_city_57819.json"
TIMESTEPS = 110
FOCAL_AHEAD = 20  # timesteps


def demo_states() -> tuple[np.ndarray, np.ndarray]:
    """The demo log at 10 Hz: (timestamps_ns [F], states [F, 3] of x_m, y_m, yaw_rad in the PIT city frame)."""
    from priorkit.sources.av2 import read_av2_log

    log = read_av2_log(DEMO_LOG, rate_hz=10.0)
    return log.timestamp_ns, np.column_stack([log.x_m, log.y_m, log.yaw_rad])


def _track(track_id: str, states: np.ndarray, steps: np.ndarray, object_type, category):
    from av2.datasets.motion_forecasting.data_schema import ObjectState, Track

    vel = np.zeros((states.shape[0], 2))
    if states.shape[0] > 1:
        vel[1:] = np.diff(states[:, :2], axis=0) / 0.1
        vel[0] = vel[1]
    return Track(
        track_id=track_id,
        object_states=[
            ObjectState(observed=bool(s < 50), timestep=int(s), position=(float(p[0]), float(p[1])),
                        heading=float(p[2]), velocity=(float(v[0]), float(v[1])))
            for s, p, v in zip(steps, states, vel)
        ],
        object_type=object_type,
        category=category,
    )


def write_scenario(
    folder: Path,
    scenario_id: str,
    *,
    first: int = 0,
    city_name: str = "pittsburgh",
    with_map: bool = True,
    link_map: bool = False,
    states: tuple[np.ndarray, np.ndarray] | None = None,
) -> Path:
    """Write one scenario folder ``folder/<scenario_id>/`` and return it.

    ``first``: the demo timestep the scenario starts at (0..160-110-FOCAL_AHEAD). ``link_map``: hard-link
    the map instead of copying it (benchmarks writing thousands of scenarios).
    """
    from av2.datasets.motion_forecasting.data_schema import ArgoverseScenario, ObjectType, TrackCategory
    from av2.datasets.motion_forecasting.scenario_serialization import serialize_argoverse_scenario_parquet

    ts, xyz = states if states is not None else demo_states()
    steps = np.arange(TIMESTEPS)
    av = xyz[first : first + TIMESTEPS]
    lead = xyz[first + FOCAL_AHEAD : first + FOCAL_AHEAD + TIMESTEPS]
    if av.shape[0] < TIMESTEPS or lead.shape[0] < TIMESTEPS:
        raise ValueError(f"first={first}: the demo log has {xyz.shape[0]} frames at 10 Hz")
    ped_steps = np.arange(30, 80)
    ped = np.column_stack([av[30:80, 0] + 4.0, av[30:80, 1] - 3.0, np.full(50, 1.0)])
    tracks = [
        _track("AV", av, steps, ObjectType.VEHICLE, TrackCategory.TRACK_FRAGMENT),
        _track("lead-7", lead, steps, ObjectType.VEHICLE, TrackCategory.FOCAL_TRACK),
        _track("ped-3", ped, ped_steps, ObjectType.PEDESTRIAN, TrackCategory.UNSCORED_TRACK),
    ]
    start = int(ts[first])
    scenario = ArgoverseScenario(
        scenario_id=scenario_id,
        timestamps_ns=start + steps * 100_000_000,
        tracks=tracks,
        focal_track_id="lead-7",
        city_name=city_name,
        map_id=None,
        slice_id=None,
    )
    out = Path(folder) / scenario_id
    out.mkdir(parents=True, exist_ok=True)
    serialize_argoverse_scenario_parquet(out / f"scenario_{scenario_id}.parquet", scenario)
    if with_map:
        target = out / f"log_map_archive_{scenario_id}.json"
        if link_map:
            try:
                os.link(DEMO_MAP, target)
            except OSError:
                shutil.copyfile(DEMO_MAP, target)
        else:
            shutil.copyfile(DEMO_MAP, target)
    return out
