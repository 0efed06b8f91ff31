"""Shard fixtures: the real demo shards, and synthetic frames with every presence combination.

The plain functions (``make_records``, ``write_shard_dir``, ``demo_shard_dir``) are also used by
``tests/test_dataset.py``, which loads this file by path (a conftest is not importable by name).
"""

from __future__ import annotations

import shutil
from types import SimpleNamespace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import pytest

import priorkit
from priorkit.config import EgoWindow, load_config
from priorkit.priors.base import Absent, ElementSet, EncodedImage, VectorPrior
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import Manifest, ShardEntry, shard_stem
from priorkit.shards.mcap import write_mcap_shard
from priorkit.shards.parquet import write_parquet_shard
from priorkit.shards.schema import SCHEMA_VERSION, FrameRecord, arrow_schema, records_to_table, shard_metadata

REPO = Path(__file__).resolve().parents[2]
DEMO_CONFIG = REPO / "examples" / "pittsburgh" / "demo.toml"
WINDOW = EgoWindow()
P = WINDOW.points_per_polyline
H, W = WINDOW.height_px, WINDOW.width_px


def _image(rng: np.random.Generator, encoding: str) -> EncodedImage:
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = rng.integers(0, 255, 3, dtype=np.uint8)
    r0, c0 = int(rng.integers(0, H - 20)), int(rng.integers(0, W - 20))
    img[r0 : r0 + 20, c0 : c0 + 20] = rng.integers(0, 255, (20, 20, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg" if encoding == "jpeg" else ".png", img[:, :, ::-1])
    assert ok
    return EncodedImage(buf.tobytes(), encoding)


def _vector(rng: np.random.Generator, n: int, n_classes: int) -> VectorPrior:
    start = rng.uniform([-30, -15], [30, 15], (n, 1, 2))
    step = rng.normal(0, 2, (n, 1, 2))
    pts = (start + step * np.arange(P)[None, :, None]).astype(np.float32)
    return VectorPrior(points=pts, classes=rng.integers(0, n_classes, n).astype(np.int8))


def _elements(rng: np.random.Generator, m: int) -> ElementSet:
    counts = rng.integers(2, 30, m)
    coords = rng.uniform([-30, -15], [30, 15], (int(counts.sum()), 2)).astype(np.float32)
    return ElementSet(
        coords=coords,
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        classes=rng.integers(0, 3, m).astype(np.int8),
    )


def make_records(
    n: int, seed: int = 0, log_id: str = "synthetic-log", first_frame: int = 0, all_present: bool = False
) -> list[FrameRecord]:
    """``n`` frames cycling through presence patterns: each prior and the ground truth is present in some
    frames and absent in others (with a reason), N = 0 present frames included; satellite JPEG or PNG."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        pattern = (k * 7 + seed) % 16 if not all_present else 15
        has = {"hd": bool(pattern & 1), "sd": bool(pattern & 2), "sat": bool(pattern & 4), "gt": bool(pattern & 8)}
        if all_present:
            has = dict.fromkeys(has, True)
        n_sd = int(rng.integers(0, 12)) if k % 5 else 0  # N = 0 present every fifth frame
        out.append(
            FrameRecord(
                log_id=log_id,
                frame_index=first_frame + k,
                timestamp_ns=1_700_000_000_000_000_000 + (first_frame + k) * 100_000_000,
                frame_source="log",
                split=("train", "val", None)[k % 3],
                lat=40.44 + 1e-5 * k + 1e-13 * rng.random(),
                lon=-79.99 - 1e-5 * k,
                yaw=float(rng.uniform(-np.pi, np.pi)),
                ego_x=1000.0 + k * 1.2345678901,
                ego_y=200.0 - k * 0.3,
                hd=_vector(rng, int(rng.integers(1, 8)), 3) if has["hd"] else Absent("no HD map here"),
                sd=_vector(rng, n_sd, 8) if has["sd"] else Absent("outside the OSM extract"),
                satellite=_image(rng, "jpeg" if k % 2 else "png") if has["sat"] else Absent("no tile"),
                sd_raster=_image(rng, "png") if has["sd"] else Absent("outside the OSM extract"),
                gt=_elements(rng, int(rng.integers(0, 6))) if has["gt"] else Absent("not configured"),
                hd_offset=(float(rng.normal()), float(rng.normal()), float(rng.normal(0, 0.05)))
                if has["hd"] and k % 2
                else None,
            )
        )
    return out


def metadata_for(log_id: str) -> dict:
    """Shard metadata for a synthetic log (default window)."""
    return shard_metadata(
        window_json=WINDOW.to_json(),
        crs_json={"name": "synthetic", "crs": "EPSG:32617"},
        sources={"sd": {"name": "synthetic", "attribution": ["synthetic data"]}},
        config_hash="synthetic-config",
        log_id=log_id,
        priorkit_version=priorkit.__version__,
    )


def write_shard_dir(
    out_dir: Path,
    logs: dict[str, list[FrameRecord]],
    formats: Sequence[str] = ("parquet",),
    frames_per_shard: int = 100,
) -> Manifest:
    """Write the frames of each log as shards (cut by frame_index // frames_per_shard) plus the manifest."""
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = Manifest(config_hash="synthetic-config", priorkit_version=priorkit.__version__, schema_version=SCHEMA_VERSION)
    for log_id, records in logs.items():
        md = metadata_for(log_id)
        schema = arrow_schema(P, md)
        by_shard: dict[int, list[FrameRecord]] = {}
        for r in records:
            by_shard.setdefault(r.frame_index // frames_per_shard, []).append(r)
        for shard_index, recs in sorted(by_shard.items()):
            table = records_to_table(recs, schema)
            for fmt in formats:
                path = out_dir / f"{shard_stem(log_id, shard_index)}.{fmt}"
                if fmt == "parquet":
                    write_parquet_shard(table, path)
                else:
                    write_mcap_shard(table, md, path)
                manifest.add(
                    ShardEntry(
                        name=path.name,
                        format=fmt,
                        log_id=log_id,
                        shard_index=shard_index,
                        frames=len(recs),
                        sha256=sha256_of_file(path),
                        bytes=path.stat().st_size,
                        first_frame_index=recs[0].frame_index,
                        last_frame_index=recs[-1].frame_index,
                    )
                )
    manifest.save(out_dir)
    return manifest


def demo_shard_dir(out_dir: Path) -> Path:
    """The real demo (160 frames of a real Argoverse 2 log, real OSM), extracted into ``out_dir``."""
    from priorkit.pipeline import extract

    report = extract(load_config(DEMO_CONFIG), out_dir)
    assert report.ok, report
    return out_dir


def copy_dir(src: Path, dst: Path) -> Path:
    """A private copy of a shard folder (tests that damage files work on copies)."""
    shutil.copytree(src, dst)
    return dst


def flip_bytes(path: Path, at: float = 0.5, count: int = 64) -> None:
    """Overwrite ``count`` bytes at the relative position ``at`` of a file with their complement."""
    data = bytearray(path.read_bytes())
    i = int(len(data) * at)
    for j in range(i, min(i + count, len(data))):
        data[j] ^= 0xFF
    path.write_bytes(bytes(data))


def truncate(path: Path, keep: float = 0.6) -> None:
    """Cut a file to a fraction of its length."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real demo's Parquet shards (session-wide; copy before damaging)."""
    return demo_shard_dir(tmp_path_factory.mktemp("demo") / "out")


@pytest.fixture(scope="session")
def synthetic_records() -> list[FrameRecord]:
    """150 synthetic frames of one log with presence variety (hd / gt / satellite present in some)."""
    return make_records(150, seed=3)


@pytest.fixture(scope="session")
def synthetic_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two synthetic logs, Parquet and MCAP shards of both, with their manifest (session-wide)."""
    out = tmp_path_factory.mktemp("synthetic") / "out"
    write_shard_dir(
        out,
        {"log-a": make_records(130, seed=1, log_id="log-a"), "log-b": make_records(40, seed=2, log_id="log-b")},
        formats=("parquet", "mcap"),
        frames_per_shard=100,
    )
    return out


@pytest.fixture(scope="session")
def shardgen() -> SimpleNamespace:
    """The plain helpers of this file (a conftest is not importable by name from the tests)."""
    return SimpleNamespace(
        P=P,
        H=H,
        W=W,
        make_records=make_records,
        metadata_for=metadata_for,
        write_shard_dir=write_shard_dir,
        copy_dir=copy_dir,
        flip_bytes=flip_bytes,
        truncate=truncate,
    )
