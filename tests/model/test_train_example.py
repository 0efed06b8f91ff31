"""The training example (examples/train_umpe.py): overfits one fixed, seeded batch at small C (loss falls by
at least half), follows the paper's curriculum (parameter groups, alpha 0 -> 0.2 -> 0.6, stage-2 learning
rates), perturbs the HD prior exactly as the shards do, checkpoints round-trip through safetensors, and every
prior subset is predicted in the ``priorkit eval`` format and scored in mAP."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import re
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pyarrow.parquet as pq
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


@pytest.fixture(scope="module")
def demo_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Real shards: the bundled demo (a real Argoverse 2 log, real OSM; HD prior and ground truth from the
    log's map, HD prior unperturbed)."""
    from priorkit import extract, load_config

    out = tmp_path_factory.mktemp("example") / "demo"
    report = extract(load_config(REPO / "examples" / "pittsburgh" / "demo.toml"), out)
    assert report.ok, report.failures
    return out


def _fast_config(example: ModuleType, **overrides: object) -> object:
    base = dict(bev_downsample=4, hd_perturb="off", source_dropout_p=0.0, lr_prior=3e-3, lr_host=3e-3,
                log_every=0, encoder_layers=1, seed=0, num_queries=10, decoder_layers=1, warmup_steps=0)
    base.update(overrides)
    return example.TrainConfig(**base)


def _overfit(example: ModuleType, batch: dict, tmp_path: Path, shard_dir: Path | None = None) -> None:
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
        a, b = result.model(batch), model.eval()(batch)
    torch.testing.assert_close(a.seg_logits, b.seg_logits)
    torch.testing.assert_close(a.elements.points_uv[-1], b.elements.points_uv[-1])

    # Every prior subset predicts with the one model, in the eval format.
    rows, meters, prior_frames = example.predict_subsets(model, [batch], cfg)
    n = batch["present"].shape[0]
    assert len(rows) == 16 * n and len(meters) == 16
    assert {r["subset"] for r in rows} == {"none", "hd", "sd", "satellite", "sd_raster", "hd+sd", "hd+satellite",
                                           "hd+sd_raster", "sd+satellite", "sd+sd_raster", "satellite+sd_raster",
                                           "hd+sd+satellite", "hd+sd+sd_raster", "hd+satellite+sd_raster",
                                           "sd+satellite+sd_raster", "hd+sd+satellite+sd_raster"}
    assert prior_frames == {name: int(batch["present"][:, i].sum())
                            for i, name in enumerate(("hd", "sd", "satellite", "sd_raster"))}
    r = rows[0]
    assert len(r["pred_points"]) == cfg.num_queries and r["pred_points"][0].shape == (cfg.num_points, 2)
    assert len(r["pred_class"]) == len(r["pred_score"]) == cfg.num_queries
    if shard_dir is not None:
        res = example.evaluate_subsets(model, [batch], cfg, shard_dir, tmp_path / "pred.parquet")
        assert len(res["by_subset"]) == 16 and res["frames"] == 16 * n
        assert all(v["mAP"] is None or 0.0 <= v["mAP"] <= 1.0 for v in res["by_subset"].values())
        table = pq.read_table(tmp_path / "pred.parquet")
        assert table.num_rows == 16 * n and "subset" in table.column_names


@pytest.mark.slow
def test_overfits_one_fixed_synthetic_batch(example: ModuleType, tmp_path: Path) -> None:
    _overfit(example, example.synthetic_batch(batch_size=2, seed=0), tmp_path)


@pytest.mark.slow
def test_overfits_one_fixed_batch_of_real_shards(example: ModuleType, demo_shards: Path, tmp_path: Path) -> None:
    batch = example.fixed_batch_from_shards(demo_shards, batch_size=2, seed=0)
    assert bool(batch["gt_present"].all()) and bool(batch["gt_mask"].any())
    assert bool(batch["present"][:, :2].all())  # HD and SD priors are real, not padding
    _overfit(example, batch, tmp_path, shard_dir=demo_shards)


@pytest.mark.slow
def test_the_curriculum_is_the_papers(example: ModuleType) -> None:
    """Two parameter groups (UMPE vs host); alpha 0 -> 0.2 over stage 1 then -> 0.6; stage 2 at the lower
    rates; SourceDropout in the data path (the batches the model sees lose sources)."""
    cfg = _fast_config(example, lr_prior=2e-3, lr_host=5e-4, stage2_lr_scale=0.1, log_every=1, warmup_steps=2,
                       stage1_fraction=0.5, channels=8, num_queries=4)
    model = example.PriorOnlyMapper(example.umpe_config_for(cfg), cfg)
    groups = example.param_groups(model, cfg)
    assert [g["name"] for g in groups] == ["prior", "host"] and [g["lr"] for g in groups] == [2e-3, 5e-4]
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(model.parameters()))
    assert {id(p) for p in groups[0]["params"]} == {id(p) for p in model.umpe.parameters()}

    lines: list[str] = []
    seen: list[torch.Tensor] = []
    source_dropout = example.default_source_dropout(0.3, seed=1)

    def dropout(batch: dict) -> dict:
        out = source_dropout(batch)
        seen.append(out["present"].clone())
        return out

    batch = example.synthetic_batch(batch_size=4, seed=3)
    example.train(None, 10, 8, batches=[batch], train_cfg=cfg, source_dropout=dropout, log=lines.append)
    steps = [line for line in lines if line.startswith("step")]
    alphas = [float(re.search(r"alpha (\S+)", line).group(1)) for line in steps]
    scales = [float(re.search(r"lr x(\S+)", line).group(1)) for line in steps]
    assert alphas == pytest.approx([0.0, 0.04, 0.08, 0.12, 0.16, 0.2, 0.28, 0.36, 0.44, 0.52], abs=0.006)
    assert scales == pytest.approx([0.5, 1, 1, 1, 1, 0.1, 0.1, 0.1, 0.1, 0.1])
    dropped = torch.stack(seen)  # [steps, B, 4]
    assert not bool(dropped.all()) and bool(dropped.any(-1).all())  # some sources dropped, never a whole frame


def test_settings_are_on_the_command_line(example: ModuleType) -> None:
    parser = example.build_parser()
    args = parser.parse_args(["out/lanes"])
    assert args.source_dropout_p == 0.3 and args.stage1_alpha == 0.2 and args.stage2_alpha == 0.6
    assert args.lr_host < args.lr_prior and args.stage2_lr_scale < 1
    for f in dataclasses.fields(example.TrainConfig):
        assert "--" + f.name.replace("_", "-") in parser.format_help(), f.name
    args = parser.parse_args(["x", "--lr-prior", "0.01", "--stage2-lr-scale", "0.5", "--hd-perturb", "on"])
    assert (args.lr_prior, args.stage2_lr_scale, args.hd_perturb) == (0.01, 0.5, "on")
    with pytest.raises(SystemExit):
        parser.parse_args(["x", "--hd-perturb", "sometimes"])


def test_hd_perturbation_is_the_shards_definition(example: ModuleType, demo_shards: Path, tmp_path: Path) -> None:
    """The demo extracted with [hd.perturb]: each frame's hd_offset is the example's draw for that frame; the
    example's auto mode perturbs the unperturbed demo and leaves the perturbed shards alone."""
    from priorkit import extract, load_config
    from priorkit.config import HdPerturbation

    perturb = HdPerturbation(sigma_x_m=1.0, sigma_y_m=0.5, sigma_theta_rad=0.02, dropout=0.0, seed=7)
    cfg = load_config(REPO / "examples" / "pittsburgh" / "demo.toml")
    cfg = cfg.replace(hd=dataclasses.replace(cfg.hd, perturb=perturb))
    out = tmp_path / "perturbed"
    assert extract(cfg, out).ok
    rows = pq.read_table(sorted(out.glob("*.parquet"))[0], columns=["log_id", "frame_index", "hd_offset"]).to_pylist()
    rows = [r for r in rows if r["hd_offset"] is not None]  # null where the HD prior is absent
    assert len(rows) > 50
    for r in rows:
        _, offset = example.hd_offset(perturb, r["log_id"], r["frame_index"])
        got = r["hd_offset"]
        np.testing.assert_allclose(offset, [got["x_m"], got["y_m"], got["theta_rad"]], rtol=0, atol=1e-12)

    train_cfg = example.TrainConfig(hd_perturb="auto", hd_sigma_m=1.0, hd_sigma_rad=0.02, hd_seed=7)
    assert example.resolve_hd_perturbation(train_cfg, out) is None
    assert example.resolve_hd_perturbation(train_cfg, demo_shards) == train_cfg.hd_perturbation()
    assert example.resolve_hd_perturbation(dataclasses.replace(train_cfg, hd_perturb="off"), demo_shards) is None
    assert example.resolve_hd_perturbation(dataclasses.replace(train_cfg, hd_perturb="on"), out) is not None


def test_perturb_hd_moves_rigidly_and_drops_polylines(example: ModuleType) -> None:
    from priorkit.config import HdPerturbation

    batch = example.synthetic_batch(batch_size=2, seed=1)
    perturb = HdPerturbation(sigma_x_m=1.0, sigma_y_m=1.0, sigma_theta_rad=0.02, dropout=0.0, seed=0)
    moved = example.perturb_hd(batch, perturb)
    for i in range(2):
        _, (dx, dy, dth) = example.hd_offset(perturb, "synthetic", i)
        c, s = math.cos(dth), math.sin(dth)
        expected = batch["hd_points"][i] @ torch.tensor([[c, s], [-s, c]], dtype=torch.float32) + torch.tensor(
            [dx, dy], dtype=torch.float32)
        torch.testing.assert_close(moved["hd_points"][i], expected)
    assert torch.equal(moved["hd_mask"], batch["hd_mask"])
    assert example.perturb_hd(batch, None) is batch
    dropped = example.perturb_hd(batch, dataclasses.replace(perturb, dropout=1.0))
    assert not bool(dropped["hd_mask"].any())
    assert torch.equal(dropped["sd_mask"], batch["sd_mask"])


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


def test_mask_priors(example: ModuleType) -> None:
    batch = example.synthetic_batch(batch_size=2, seed=1)
    masked = example.mask_priors(batch, (True, False, True, False))
    assert masked["present"].tolist() == [[True, False, True, False]] * 2
