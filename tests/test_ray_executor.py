"""Extraction on Ray (a local Ray cluster the test starts): the same shards as the local executor."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import ray

from priorkit import extract, load_config
from priorkit.shards.manifest import load_manifest

ROOT = Path(__file__).parents[1]
pytestmark = pytest.mark.slow  # starts a local Ray cluster (7 s here, more on a busy machine)


def test_ray_writes_the_same_shards_as_the_local_executor(tmp_path):
    cfg = load_config(ROOT / "examples/pittsburgh/demo.toml")
    cfg = cfg.replace(output=dataclasses.replace(cfg.output, frames_per_shard=40))
    local = extract(cfg, tmp_path / "local")
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
        on_ray = extract(cfg, tmp_path / "ray", executor="ray", workers=2)
        assert on_ray.ok and on_ray.frames_written == local.frames_written == 160
        a, b = load_manifest(tmp_path / "local"), load_manifest(tmp_path / "ray")
        assert {n: e.sha256 for n, e in a.shards.items()} == {n: e.sha256 for n, e in b.shards.items()}
        assert len(b.shards) == 4
        # A rerun on Ray skips everything.
        again = extract(cfg, tmp_path / "ray", executor="ray", workers=2)
        assert again.written == [] and len(again.skipped) == 4
    finally:
        ray.shutdown()
