"""priorkit.integrations.mmdet3d.LoadMapPriors without mmdet3d: on results dicts shaped like MapTR's / VAD's
(nuScenes: ``sample_idx`` / ``token`` with ``timestamp`` in seconds; Argoverse 2: ``log_id`` with
``timestamp`` in ns, the lidar sweep's time), hits equal the store's sample, a miss is every prior absent
with its reason, and the registry registration where an mm* registry is importable."""

from __future__ import annotations

import importlib.util
import pickle
from pathlib import Path

import numpy as np
import pyarrow.feather as feather
import pytest
import torch

import priorkit
from priorkit.errors import PriorkitError
from priorkit.integrations import mmdet3d as integration
from priorkit.integrations.mmdet3d import LoadMapPriors
from priorkit.torch import PriorStore, collate_priors

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def _extract(tmp: Path, frames: str, extra: str = "") -> Path:
    cfg = tmp / "run.toml"
    cfg.write_text(f"[frames]\n{frames}\n{extra}")
    report = priorkit.extract(priorkit.load_config(cfg), tmp / "out")
    assert report.ok, report
    return tmp / "out"


@pytest.fixture(scope="module")
def av2_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _extract(
        tmp_path_factory.mktemp("mm-av2"), f'source = "av2"\nlogs = ["{LOG}"]\nrate_hz = 10.0',
        f'[sd]\nosm = "{ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"}"\n[hd]\n',
    )


@pytest.fixture(scope="module")
def nuscenes_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    spec = importlib.util.spec_from_file_location("make_nuscenes", ROOT / "tests/data/nuscenes/make_nuscenes.py")
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    tmp = tmp_path_factory.mktemp("mm-nuscenes")
    dataroot = mk.make_nuscenes(tmp / "nuscenes")
    return _extract(tmp, f'source = "nuscenes"\nlogs = ["{dataroot}"]\nnuscenes_version = "v1.0-mini"', "[hd]\n")


def _same(a: dict, b: dict) -> None:
    for key, value in b.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(a[key], value), key
        else:
            assert a[key] == value, key


def test_nuscenes_results_like_maptr_and_vad(nuscenes_out: Path) -> None:
    store = PriorStore(nuscenes_out)
    transform = LoadMapPriors(store)
    # MapTR / VAD get_data_info: sample_idx=info['token'], timestamp=info['timestamp'] / 1e6 (seconds)
    results = {"sample_idx": "sample-0-004", "timestamp": 1532402929.647951, "pts_filename": "x.pcd.bin",
               "scene_token": "scene-token", "img_filename": ["a.jpg"]}
    out = transform(results)
    assert out is results and out["prior_miss"] is None
    assert out["pts_filename"] == "x.pcd.bin"  # their keys are kept
    _same(out, store.get_token("sample-0-004"))
    assert out["frame_index"] == 4 and bool(out["present"][0]) and out["hd_points"].shape[1:] == (11, 2)
    assert out["ego_future"].shape == (6, 2) and out["command"] == "go_straight"
    by_token = transform({"token": "sample-1-002"})  # an info record itself
    assert by_token["log_id"] == "scene-0103" and by_token["frame_index"] == 2
    batch = collate_priors([transform({"token": f"sample-0-00{k}"}) for k in range(3)])
    assert batch["present"].shape == (3, 4) and batch["ego_future"].shape == (3, 6, 2)


def test_a_miss_is_every_prior_absent_with_its_reason(nuscenes_out: Path) -> None:
    transform = LoadMapPriors(str(nuscenes_out))  # a path opens the store
    out = transform({"sample_idx": "not-a-token", "timestamp": 1.0})
    assert "not-a-token" in out["prior_miss"]
    assert out["present"].tolist() == [False] * 4 and not bool(out["gt_present"]) and not bool(out["ego_present"])
    assert set(out["absent_reason"].values()) == {out["prior_miss"]} and out["ego_absent_reason"] == out["prior_miss"]
    assert out["hd_points"].shape == (0, 11, 2) and out["hd_mask"].shape == (0,)
    assert out["satellite"].shape == (3, 200, 100) and out["satellite"].sum() == 0
    hit = transform({"sample_idx": "sample-0-000", "timestamp": 1.0})
    assert set(out) == set(hit)  # the same keys, so a batch mixes hits and misses
    batch = collate_priors([out, hit])
    assert batch["present"][:, 0].tolist() == [False, True] and batch["hd_mask"][0].sum() == 0
    with pytest.raises(PriorkitError, match="neither a sample token"):
        transform({"pts_filename": "x"})
    with pytest.raises(ValueError, match="key must be"):
        LoadMapPriors(str(nuscenes_out), key="frame")


def test_argoverse2_results_by_log_id_and_lidar_timestamp(av2_out: Path) -> None:
    store = PriorStore(av2_out, priors=("hd", "sd"))
    transform = LoadMapPriors(store)
    # MapTR's Argoverse 2 infos: log_id and the lidar sweep's timestamp (ns); sensor times are not the
    # frames' nominal t0 + k / 10 Hz: take the raw pose times nearest to some frames
    poses = feather.read_table(LOG / "city_SE3_egovehicle.feather").column("timestamp_ns").to_numpy()
    log_id = LOG.name
    frames = store.timestamps(log_id)
    for t_frame in frames[[0, 37, 159]]:
        sensor_t = int(poses[np.argsort(np.abs(poses - t_frame))[1]])  # the second-nearest pose: a few ms off
        assert sensor_t != t_frame
        results = {"log_id": log_id, "timestamp": sensor_t, "lidar_path": "sweep.feather", "scene_token": log_id}
        out = transform(results)
        assert out["prior_miss"] is None and out["timestamp_ns"] == int(t_frame)
        _same(out, store.get(log_id, int(t_frame)))
    exact = LoadMapPriors(store, key="log_id", tolerance_ns=0)
    assert exact({"log_id": log_id, "timestamp": int(frames[5])})["timestamp_ns"] == int(frames[5])
    missed = exact({"log_id": log_id, "timestamp": int(frames[5]) + 1})
    assert "nearest is at" in missed["prior_miss"] and missed["log_id"] == log_id
    unknown = transform({"log_id": "another-log", "timestamp": int(frames[0])})
    assert "'another-log' is not in" in unknown["prior_miss"] and unknown["present"].sum() == 0
    assert "ego_future" in unknown and unknown["hd_points"].shape == (0, 11, 2)


def test_picklable_for_dataloader_workers(nuscenes_out: Path) -> None:
    transform = pickle.loads(pickle.dumps(LoadMapPriors(str(nuscenes_out))))
    assert transform({"token": "sample-0-001"})["frame_index"] == 1


def test_registry_registration_or_plain_callable(nuscenes_out: Path) -> None:
    importable = [m for m, _ in integration._REGISTRIES if importlib.util.find_spec(m.split(".")[0]) is not None]
    if not importable:  # the plain callable (tested above) and no registry
        assert integration.REGISTERED_IN == [] and integration.register() == []
        return
    # an mm* package is installed here: the transform is built from a pipeline config by its type name
    assert integration.REGISTERED_IN
    module_name, attr = integration.REGISTERED_IN[0].rsplit(".", 1)
    registry = getattr(importlib.import_module(module_name), attr)
    transform = registry.build(dict(type="LoadMapPriors", store=str(nuscenes_out)))
    assert isinstance(transform, LoadMapPriors)
    assert transform.transform({"token": "sample-0-003"})["frame_index"] == 3
