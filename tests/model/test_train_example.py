"""The training example (examples/train_umpe.py): overfits one fixed, seeded batch at small C (loss falls
by at least half), checkpoints round-trip through safetensors, every prior subset evaluates."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import pytest

import torch

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "train_umpe.py"


def _load_example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("priorkit_example_train_umpe", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def example() -> ModuleType:
    return _load_example()


def _demo_shards(tmp_dir: Path) -> Path:
    """Real shards: the bundled demo (a real Argoverse 2 log, real OSM; HD prior and ground truth from the
    log's map) extracted into ``tmp_dir``."""
    from priorkit import extract, load_config

    report = extract(load_config(REPO / "examples" / "pittsburgh" / "demo.toml"), tmp_dir / "demo")
    assert report.ok, report.failures
    return tmp_dir / "demo"


def _fast_config(example: ModuleType) -> object:
    return example.TrainConfig(bev_downsample=4, hd_perturb_m=0.0, hd_perturb_rad=0.0, source_dropout_p=0.0,
                               lr=3e-3, log_every=0, encoder_layers=1, seed=0)


def _overfit(example: ModuleType, batch: dict, tmp_path: Path) -> None:
    torch.set_num_threads(min(2, torch.get_num_threads()))
    result = example.train(None, 60, 16, batches=[batch], train_cfg=_fast_config(example), source_dropout=None,
                           out_dir=tmp_path, log=lambda _: None)
    assert all(math.isfinite(v) for v in result.losses)
    assert result.losses[-1] <= 0.5 * result.losses[0], (result.losses[0], result.losses[-1])

    # Checkpoint round trip: same weights, same predictions.
    model, cfg, step = example.load_checkpoint(result.checkpoint)
    assert step == 60 and cfg.channels == 16
    result.model.eval()
    with torch.no_grad():
        a, _ = result.model(batch)
        b, _ = model.eval()(batch)
    torch.testing.assert_close(a, b)

    # Every prior subset evaluates with the one model; the table has a row per subset.
    rows = example.evaluate_subsets(model, [batch], cfg)
    assert len(rows) == 16 and len({s for s, _ in rows}) == 16
    table = example.format_subset_table(rows)
    assert len(table.splitlines()) == 18


def test_overfits_one_fixed_synthetic_batch(example: ModuleType, tmp_path: Path) -> None:
    _overfit(example, example.synthetic_batch(batch_size=2, seed=0), tmp_path)


def test_overfits_one_fixed_batch_of_real_shards(example: ModuleType, tmp_path: Path) -> None:
    batch = example.fixed_batch_from_shards(_demo_shards(tmp_path), batch_size=2, seed=0)
    assert bool(batch["gt_present"].all()) and bool(batch["gt_mask"].any())
    assert bool(batch["present"][:, :2].all())  # HD and SD priors are real, not padding
    _overfit(example, batch, tmp_path)


def test_ground_truth_raster_follows_the_canvas_convention(example: ModuleType) -> None:
    """A ground-truth line along x at y = +6 m is drawn in column (15 - 6) / 0.3 - 0.5 = 29.5."""
    from priorkit.model.config import PRIORKIT_CANVAS

    q = 20
    xs = torch.linspace(-20, 20, q)
    pts = torch.stack([xs, torch.full_like(xs, 6.0)], -1)[None, None]
    batch = {"gt_points": pts, "gt_class": torch.tensor([[1]]), "gt_mask": torch.tensor([[True]]),
             "gt_present": torch.tensor([True])}
    raster = example.render_gt_raster(batch, PRIORKIT_CANVAS, line_width_m=0.3)
    assert raster.shape == (1, 3, 200, 100)
    assert float(raster[0, 0].sum()) == 0 and float(raster[0, 2].sum()) == 0
    cols = torch.nonzero(raster[0, 1])[:, 1].unique().tolist()
    assert set(cols) <= {29, 30}
    rows = torch.nonzero(raster[0, 1])[:, 0]
    assert int(rows.min()) == pytest.approx((30 - 20) / 0.3 - 0.5, abs=1)  # x = +20 m is near the top
    absent = dict(batch, gt_present=torch.tensor([False]))
    assert float(example.render_gt_raster(absent, PRIORKIT_CANVAS).sum()) == 0


def test_mask_priors_and_perturb_hd(example: ModuleType) -> None:
    batch = example.synthetic_batch(batch_size=2, seed=1)
    masked = example.mask_priors(batch, (True, False, True, False))
    assert masked["present"].tolist() == [[True, False, True, False]] * 2
    moved = example.perturb_hd(batch, 1.0, 0.02, torch.Generator().manual_seed(0))
    delta = (moved["hd_points"] - batch["hd_points"]).norm(dim=-1)
    assert float(delta.max()) < 1.0 * math.sqrt(2) + 0.02 * 35 and float(delta.max()) > 0
