"""Write a tiny synthetic nuScenes dataroot in the documented format (nuScenes data may not be shared).

Layout written under ``root``:

- ``<root>/v1.0-mini/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,log}.json``: two scenes in
  ``boston-seaport``: ``scene-0061`` (official mini_train) driving east and ``scene-0103`` (mini_val)
  driving west, each with :data:`KEYFRAMES` key frames at 2 Hz and LIDAR_TOP sweeps at 20 Hz between them;
  plus CAM_FRONT key frames (which the reader must ignore).
- ``<root>/maps/expansion/boston-seaport.json``: map expansion v1.3 layers: a straight two-way road along
  +x (x in [X0, X1], y in [Y0 - 7, Y0 + 7]) made of two road_segment polygons that meet at x = XM, four
  lane polygons (3.5 m), one road_divider (y = Y0), two lane_dividers (y = Y0 ± 3.5), one ped_crossing
  (x in [XC, XC + 4]), one drivable_area, arcline_path_3 for the four lanes.

Run as a script (``python make_nuscenes.py OUT``) or call :func:`make_nuscenes` from a fixture.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

LOCATION = "boston-seaport"
VERSION = "v1.0-mini"
X0, X1, XM, Y0, XC = 400.0, 600.0, 500.0, 800.0, 540.0
HALF_ROAD = 7.0
LANE_W = 3.5
KEYFRAMES = 20
SPEED_MPS = 6.0
T0_US = 1_532_402_927_647_951


def _quat_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


class _Map:
    def __init__(self) -> None:
        self.layers: dict[str, list] = {k: [] for k in (
            "node", "line", "polygon", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
            "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
            "lane_connector")}
        self.n = 0

    def tok(self, kind: str) -> str:
        self.n += 1
        return f"{kind}-{self.n:05d}"

    def nodes(self, pts: list[tuple[float, float]]) -> list[str]:
        toks = []
        for x, y in pts:
            t = self.tok("node")
            self.layers["node"].append({"token": t, "x": x, "y": y})
            toks.append(t)
        return toks

    def polygon(self, pts: list[tuple[float, float]], holes: list[list[tuple[float, float]]] = ()) -> str:
        t = self.tok("polygon")
        self.layers["polygon"].append({
            "token": t,
            "exterior_node_tokens": self.nodes(pts),
            "holes": [{"node_tokens": self.nodes(h)} for h in holes],
        })
        return t

    def line(self, pts: list[tuple[float, float]]) -> str:
        t = self.tok("line")
        self.layers["line"].append({"token": t, "node_tokens": self.nodes(pts)})
        return t


def _rect(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def map_expansion() -> dict:
    """The map expansion JSON of the synthetic location."""
    m = _Map()
    da = m.polygon(_rect(X0, Y0 - HALF_ROAD, X1, Y0 + HALF_ROAD))
    m.layers["drivable_area"].append({"token": m.tok("drivable_area"), "polygon_tokens": [da]})
    for xa, xb in ((X0, XM), (XM, X1)):
        m.layers["road_segment"].append({
            "token": m.tok("road_segment"), "polygon_token": m.polygon(_rect(xa, Y0 - HALF_ROAD, xb, Y0 + HALF_ROAD)),
            "is_intersection": False, "drivable_area_token": "",
        })
    arclines = {}
    for k in range(4):
        ya = Y0 - HALF_ROAD + k * LANE_W
        lt = m.tok("lane")
        m.layers["lane"].append({
            "token": lt, "polygon_token": m.polygon(_rect(X0, ya, X1, ya + LANE_W)), "lane_type": "CAR",
            "from_edge_line_token": "", "to_edge_line_token": "", "left_lane_divider_segments": [],
            "right_lane_divider_segments": [],
        })
        yc = ya + LANE_W / 2.0
        east = yc < Y0
        start = [X0, yc, 0.0] if east else [X1, yc, math.pi]
        end = [X1, yc, 0.0] if east else [X0, yc, math.pi]
        arclines[lt] = [{"start_pose": start, "end_pose": end, "shape": "LSL", "radius": 999.0,
                         "segment_length": [0.0, X1 - X0, 0.0]}]
    m.layers["road_divider"].append({"token": m.tok("road_divider"), "line_token": m.line([(X0, Y0), (X1, Y0)]),
                                     "road_segment_token": ""})
    for y in (Y0 - LANE_W, Y0 + LANE_W):
        m.layers["lane_divider"].append({"token": m.tok("lane_divider"), "line_token": m.line([(X0, y), (XM, y), (X1, y)]),
                                         "lane_divider_segments": []})
    m.layers["ped_crossing"].append({"token": m.tok("ped_crossing"),
                                     "polygon_token": m.polygon(_rect(XC, Y0 - HALF_ROAD, XC + 4.0, Y0 + HALF_ROAD)),
                                     "road_segment_token": ""})
    out = {"version": "1.3", **m.layers, "canvas_edge": [3000.0, 2000.0], "arcline_path_3": arclines,
           "connectivity": {}}
    return out


def tables(location: str = LOCATION) -> dict[str, list]:
    """The seven tables of the two synthetic scenes."""
    t: dict[str, list] = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log")}
    t["sensor"] = [{"token": "sensor-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
                   {"token": "sensor-cam", "channel": "CAM_FRONT", "modality": "camera"}]
    t["calibrated_sensor"] = [
        {"token": "calib-lidar", "sensor_token": "sensor-lidar", "translation": [0.94, 0.0, 1.84],
         "rotation": [0.707, 0.0, 0.0, -0.707], "camera_intrinsic": []},
        {"token": "calib-cam", "sensor_token": "sensor-cam", "translation": [1.7, 0.0, 1.5],
         "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]},
    ]
    t["log"] = [{"token": "log-1", "logfile": "n015-2018-07-24-11-22-45+0800", "vehicle": "n015",
                 "date_captured": "2018-07-24", "location": location}]
    n_pose = 0
    for s_i, (name, east) in enumerate((("scene-0061", True), ("scene-0103", False))):
        scene_tok = f"scene-tok-{s_i}"
        t0 = T0_US + s_i * 60_000_000
        sample_toks = [f"sample-{s_i}-{k:03d}" for k in range(KEYFRAMES)]
        y = Y0 - 1.75 - LANE_W / 2 + LANE_W if east else Y0 + 1.75
        y = (Y0 - LANE_W / 2.0) if east else (Y0 + LANE_W / 2.0)
        yaw = 0.0 if east else math.pi
        x_start = 420.0 if east else 580.0
        direction = 1.0 if east else -1.0
        prev_sd = ""
        for k, st in enumerate(sample_toks):
            ts = t0 + k * 500_000
            t["sample"].append({"token": st, "timestamp": ts, "scene_token": scene_tok,
                                "prev": sample_toks[k - 1] if k else "",
                                "next": sample_toks[k + 1] if k + 1 < KEYFRAMES else ""})
            n_sweeps = 10 if k + 1 < KEYFRAMES else 1
            for j in range(n_sweeps):  # 20 Hz lidar: the key frame then 9 sweeps
                tsj = ts + j * 50_000
                n_pose += 1
                ep = f"ego-{n_pose:06d}"
                x = x_start + direction * SPEED_MPS * (tsj - t0) / 1e6
                t["ego_pose"].append({"token": ep, "timestamp": tsj, "translation": [x, y, 0.0],
                                      "rotation": _quat_yaw(yaw)})
                sd = f"sd-lidar-{n_pose:06d}"
                t["sample_data"].append({"token": sd, "sample_token": st, "ego_pose_token": ep,
                                         "calibrated_sensor_token": "calib-lidar", "timestamp": tsj,
                                         "fileformat": "pcd", "is_key_frame": j == 0, "height": 0, "width": 0,
                                         "filename": f"samples/LIDAR_TOP/{sd}.pcd.bin", "prev": prev_sd, "next": ""})
                prev_sd = sd
                if j == 0:  # a camera key frame whose ego pose is off the road: must be ignored
                    n_pose += 1
                    ep2 = f"ego-{n_pose:06d}"
                    t["ego_pose"].append({"token": ep2, "timestamp": tsj + 10, "translation": [0.0, 0.0, 0.0],
                                          "rotation": _quat_yaw(1.0)})
                    t["sample_data"].insert(0, {"token": f"sd-cam-{n_pose:06d}", "sample_token": st,
                                                "ego_pose_token": ep2, "calibrated_sensor_token": "calib-cam",
                                                "timestamp": tsj + 10, "fileformat": "jpg", "is_key_frame": True,
                                                "height": 900, "width": 1600, "filename": "x.jpg", "prev": "", "next": ""})
        t["scene"].append({"token": scene_tok, "log_token": "log-1", "nbr_samples": KEYFRAMES,
                           "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                           "name": name, "description": "synthetic"})
    return t


def make_nuscenes(root: str | Path, location: str = LOCATION, version: str = VERSION) -> Path:
    """Write the synthetic dataroot under ``root``; returns ``root``."""
    root = Path(root)
    folder = root / version
    folder.mkdir(parents=True, exist_ok=True)
    for name, records in tables(location).items():
        (folder / f"{name}.json").write_text(json.dumps(records))
    maps = root / "maps" / "expansion"
    maps.mkdir(parents=True, exist_ok=True)
    (maps / f"{location}.json").write_text(json.dumps(map_expansion()))
    return root


if __name__ == "__main__":
    print(make_nuscenes(sys.argv[1] if len(sys.argv) > 1 else "nuscenes-synthetic"))
