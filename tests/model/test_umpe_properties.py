"""Property tests of UMPE (issues 6 and 14): do-no-harm at initialisation for all 16 presence subsets, hard
masking, no NaN, confidence bias, permutation invariance, per-sample independence in train mode, per-source
K / V projections, gradients everywhere, parameter counts against the paper."""

from __future__ import annotations

from collections.abc import Callable

import pytest

import torch

from priorkit.model import PAPER_PARAMS_M, UMPE, UMPEConfig  # noqa: E402
from priorkit.model.cross_attention import DualCrossAttention  # noqa: E402

SOURCES = ("hd", "sd", "satellite", "sd_raster")
SOURCE_KEYS = {
    "hd": ("hd_points", "hd_class", "hd_mask"),
    "sd": ("sd_points", "sd_class", "sd_mask"),
    "satellite": ("satellite",),
    "sd_raster": ("sd_raster",),
}


def _scramble(batch: dict, src: str, rows: torch.Tensor | None = None, seed: int = 7) -> dict:
    """Replace a source's data (not its presence) in ``rows`` [B] (default: all) by other random values;
    float data also gets NaN (only meaningful where the source is absent)."""
    g = torch.Generator().manual_seed(seed)
    out = dict(batch)
    for key in SOURCE_KEYS[src]:
        v = batch[key]
        if v.dtype == torch.uint8:
            new = torch.randint(0, 256, v.shape, generator=g, dtype=torch.uint8)
        elif v.dtype == torch.bool:
            new = torch.rand(v.shape, generator=g) > 0.5
        elif v.is_floating_point():
            new = torch.randn(v.shape, generator=g) * 20
            new[..., 0, :] = float("nan")
        else:
            new = torch.randint(0, 3, v.shape, generator=g)
        keep = torch.ones(v.shape[0], dtype=torch.bool) if rows is None else rows
        out[key] = torch.where(keep.view(-1, *([1] * (v.dim() - 1))), new, v)
    return out


def test_do_no_harm_at_init_raster_input_is_ignored(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
    all_subsets: Callable[[], torch.Tensor],
) -> None:
    model = build_model(small_config, trained=False)
    model.set_alpha(0.6)  # even at the schedule's top, W = 0 keeps rasters out
    present = all_subsets()
    batch = make_batch(small_config, present, seed=1)
    x = bev_tokens(small_config, 16)
    with torch.no_grad():
        ref = model(x, batch).x
        other = _scramble(_scramble(batch, "satellite"), "sd_raster")
        other["present"] = present.clone()
        other["present"][:, 2:] = ~present[:, 2:]  # toggling raster presence changes nothing either
        got = model(x, other).x
    torch.testing.assert_close(got, ref, rtol=0, atol=0)


@pytest.mark.parametrize("trained", [False, True])
def test_every_prior_absent_gives_layernorm_of_x(
    small_config: UMPEConfig,
    trained: bool,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    model = build_model(small_config, trained=trained)
    batch = make_batch(small_config, torch.zeros(3, 4, dtype=torch.bool))
    x = bev_tokens(small_config, 3)
    with torch.no_grad():
        out = model(x, batch)
        expected = model.fusion.norm_y(x)
    torch.testing.assert_close(out.x, expected, rtol=0, atol=0)
    if not trained:
        torch.testing.assert_close(out.x, torch.nn.functional.layer_norm(x, (small_config.channels,)))
    assert float(out.aux_loss) == 0.0


@pytest.mark.parametrize("src", SOURCES)
def test_absent_source_contributes_nothing_whatever_its_data(
    small_config: UMPEConfig,
    src: str,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    model = build_model(small_config)
    present = torch.ones(4, 4, dtype=torch.bool)
    present[:, SOURCES.index(src)] = torch.tensor([False, True, False, False])
    present[2, :] = False  # one frame with nothing at all
    present[2, SOURCES.index(src)] = False
    batch = make_batch(small_config, present, seed=2)
    x = bev_tokens(small_config, 4)
    with torch.no_grad():
        ref = model(x, batch).x
        absent = ~present[:, SOURCES.index(src)]
        got = model(x, _scramble(batch, src, rows=absent)).x
        changed = model(x, _scramble(batch, src, rows=~absent)).x
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, ref, rtol=0, atol=0)
    # The sample that has the source does change with it (the test would be vacuous otherwise).
    assert not torch.allclose(changed[1], ref[1])


@pytest.mark.parametrize("src", ["hd", "sd"])
def test_present_source_with_zero_polylines_equals_absent(
    small_config: UMPEConfig,
    src: str,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    model = build_model(small_config)
    i = SOURCES.index(src)
    present = torch.ones(3, 4, dtype=torch.bool)
    batch = make_batch(small_config, present, seed=3)
    batch[f"{src}_mask"] = batch[f"{src}_mask"].clone()
    batch[f"{src}_mask"][0] = False  # present, zero polylines
    absent = dict(batch, present=present.clone())
    absent["present"][0, i] = False
    x = bev_tokens(small_config, 3)
    with torch.no_grad():
        zero_lines = model(x, batch)
        no_source = model(x, absent)
        scrambled = model(x, _scramble(batch, src, rows=torch.tensor([True, False, False]))
                          | {f"{src}_mask": batch[f"{src}_mask"]})
    torch.testing.assert_close(zero_lines.x[0], no_source.x[0], rtol=0, atol=0)
    assert torch.isfinite(zero_lines.x).all()
    assert not bool(zero_lines.effective_present[0, i])
    torch.testing.assert_close(scrambled.x[0], zero_lines.x[0], rtol=0, atol=0)


def test_empty_polyline_dimension_and_missing_keys(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    """N = 0 for the whole batch, and a batch without the keys of sources absent everywhere."""
    model = build_model(small_config)
    present = torch.tensor([[True, True, True, False], [True, True, False, False]])
    batch = make_batch(small_config, present, seed=4)
    p = small_config.points_per_polyline
    batch["sd_points"] = torch.zeros(2, 0, p, 2)
    batch["sd_class"] = torch.zeros(2, 0, dtype=torch.long)
    batch["sd_mask"] = torch.zeros(2, 0, dtype=torch.bool)
    del batch["sd_raster"]
    x = bev_tokens(small_config, 2)
    with torch.no_grad():
        out = model(x, batch)
        ref = model(x, dict(batch, present=present & torch.tensor([True, False, True, False])))
    assert torch.isfinite(out.x).all()
    torch.testing.assert_close(out.x, ref.x, rtol=0, atol=0)


def test_sixteen_subsets_in_one_mixed_batch_match_single_frames(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
    all_subsets: Callable[[], torch.Tensor],
) -> None:
    model = build_model(small_config)
    present = all_subsets()
    batch = make_batch(small_config, present, seed=5)
    x = bev_tokens(small_config, 16)
    with torch.no_grad():
        out = model(x, batch)
    assert out.x.shape == x.shape
    assert torch.isfinite(out.x).all() and torch.isfinite(out.aux_loss)
    torch.testing.assert_close(out.effective_present, present)
    for k in (0, 5, 10, 15):  # batch independence (eval mode): a frame's output is its own
        single = {key: v[k:k + 1] for key, v in batch.items()}
        with torch.no_grad():
            alone = model(x[k:k + 1], single).x
        torch.testing.assert_close(alone[0], out.x[k], rtol=1e-4, atol=1e-5)


def test_no_nan_in_outputs_or_gradients_training_mode(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
    all_subsets: Callable[[], torch.Tensor],
) -> None:
    model = build_model(small_config).train()
    present = all_subsets()
    n_valid = [0 if k % 3 == 0 else 3 for k in range(16)]  # zero-polyline frames mixed in
    batch = make_batch(small_config, present, seed=6, n_valid=n_valid)
    x = bev_tokens(small_config, 16).requires_grad_(True)
    out = model(x, batch)
    (out.x.square().mean() + out.aux_loss).backward()
    assert torch.isfinite(out.x).all()
    assert torch.isfinite(x.grad).all()
    for name, param in model.named_parameters():
        assert param.grad is None or torch.isfinite(param.grad).all(), name


def test_gradients_reach_every_parameter(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    model = build_model(small_config).train()
    present = torch.ones(4, 4, dtype=torch.bool)
    batch = make_batch(small_config, present, seed=8)
    x = bev_tokens(small_config, 4)
    out = model(x, batch)
    (out.x.square().mean() + out.x.mean() + out.aux_loss).backward()
    dead = [name for name, p in model.named_parameters()
            if p.grad is None or not torch.isfinite(p.grad).all() or torch.count_nonzero(p.grad) == 0]
    assert dead == []


def test_permutation_invariance_over_polylines(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    model = build_model(small_config)
    present = torch.ones(2, 4, dtype=torch.bool)
    batch = make_batch(small_config, present, n_polylines=7, seed=9, n_valid=[7, 4])
    x = bev_tokens(small_config, 2)
    perm = torch.tensor([3, 6, 0, 5, 1, 2, 4])
    permuted = dict(batch)
    for src in ("hd", "sd"):
        for key in ("points", "class", "mask"):
            permuted[f"{src}_{key}"] = batch[f"{src}_{key}"][:, perm]
    with torch.no_grad():
        a, b = model(x, batch), model(x, permuted)
    torch.testing.assert_close(a.x, b.x, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a.se2["hd"], b.se2["hd"], rtol=1e-4, atol=1e-6)


def test_polyline_with_eps_confidence_gets_negligible_attention() -> None:
    torch.manual_seed(0)
    eps = 1e-4
    attn = DualCrossAttention(channels=32, heads=4, eps=eps)
    x = torch.randn(1, 50, 32)
    tokens = torch.randn(1, 5, 32)
    tokens[0, 4] = tokens[0, 0]  # polyline 4 is polyline 0's twin...
    conf = torch.tensor([[1.0, 0.9, 0.8, 0.7, 1e-9]])  # ...with confidence below eps (clamped to eps)
    mask = torch.ones(1, 5, dtype=torch.bool)
    with torch.no_grad():
        for layer in attn.v_proj.values():  # V is zero at initialisation; give it values to compare outputs
            layer.weight.normal_(0, 0.2)
        _, weights = attn.attend(attn.project_queries(x), tokens, conf, mask, source="hd", return_weights=True)
    assert weights is not None
    ratio = weights[..., 4] / weights[..., 0]
    torch.testing.assert_close(ratio, torch.full_like(ratio, eps), rtol=1e-3, atol=0)
    assert float(weights[..., 4].max()) <= eps
    # The fast path (scaled_dot_product_attention) gives the same output as the explicit one.
    with torch.no_grad():
        y_fast, _ = attn.attend(attn.project_queries(x), tokens, conf, mask, source="hd")
        y_slow, _ = attn.attend(attn.project_queries(x), tokens, conf, mask, source="hd", return_weights=True)
    assert float(y_fast.abs().max()) > 0.1
    torch.testing.assert_close(y_fast, y_slow, rtol=1e-4, atol=1e-5)


def test_padded_polylines_get_no_attention() -> None:
    torch.manual_seed(0)
    attn = DualCrossAttention(channels=16, heads=2, eps=1e-4)
    mask = torch.tensor([[True, True, False, False], [False, False, False, False]])
    with torch.no_grad():
        _, w = attn.attend(attn.project_queries(torch.randn(2, 9, 16)), torch.randn(2, 4, 16),
                           torch.rand(2, 4), mask, source="sd", return_weights=True)
    assert w is not None and torch.isfinite(w).all()
    assert float(w[0, ..., 2:].abs().max()) == 0.0


def test_alpha_is_a_scheduled_buffer(small_config: UMPEConfig) -> None:
    model = UMPE(small_config)
    assert model.alpha == 0.0
    assert "fusion.alpha" in dict(model.named_buffers())
    assert all("alpha" not in name for name, _ in model.named_parameters())
    assert model.set_alpha_for_step(50, stage1_steps=100, stage2_steps=100) == pytest.approx(0.1)
    assert model.set_alpha_for_step(150, stage1_steps=100, stage2_steps=100) == pytest.approx(0.4)
    assert model.set_alpha_for_step(500, stage1_steps=100, stage2_steps=100) == pytest.approx(0.6)
    assert model.alpha == pytest.approx(0.6)
    with pytest.raises(ValueError):
        model.set_alpha(1.5)


def test_bad_inputs_raise_value_error(
    small_config: UMPEConfig,
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    model = UMPE(small_config).eval()
    batch = make_batch(small_config, torch.ones(2, 4, dtype=torch.bool))
    x = bev_tokens(small_config, 2)
    with pytest.raises(ValueError, match="BEV tokens"):
        model(x[:, :-1], batch)
    with pytest.raises(ValueError, match="present"):
        model(x, dict(batch, present=batch["present"].int()))
    with pytest.raises(ValueError, match="hd_points"):
        model(x, dict(batch, hd_points=batch["hd_points"][..., :5, :]))
    with pytest.raises(ValueError, match="sd_class"):
        model(x, dict(batch, sd_class=torch.full_like(batch["sd_class"], 8)))
    with pytest.raises(ValueError, match="missing"):
        model(x, {k: v for k, v in batch.items() if k != "hd_mask"})
    with pytest.raises(ValueError):
        UMPEConfig(channels=30, heads=4)


def test_model_accepts_any_grid_size(
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    cfg = UMPEConfig.small(channels=16, height=12, width=7, heads=2, encoder_layers=1)
    model = UMPE(cfg).eval()
    batch = make_batch(cfg, torch.ones(2, 4, dtype=torch.bool), image_hw=(48, 28))
    with torch.no_grad():
        out = model(bev_tokens(cfg, 2), batch)
    assert out.x.shape == (2, 12 * 7, 16)


def test_parameter_counts_match_the_paper_within_5_percent() -> None:
    with torch.device("meta"):
        model = UMPE(UMPEConfig())  # C = 256, the paper's setting; meta: no memory, no forward
    counts = model.parameter_counts()
    for group in ("vector", "raster", "total"):
        measured = counts[group] / 1e6
        assert abs(measured - PAPER_PARAMS_M[group]) <= 0.05 * PAPER_PARAMS_M[group], (group, measured)
    assert counts["total"] == counts["vector"] + counts["raster"]
    # The paper's vector-encoder ablation: dual attention costs 0.1 M over single attention = one more K / V pair (C x C + C each).
    attn = sum(p.numel() for p in model.cross_attention.parameters())
    assert attn == 5 * (256 * 256 + 256)
    for norm in ("group", "frozen_bn"):
        with torch.device("meta"):
            other = UMPE(UMPEConfig(raster_norm=norm)).parameter_counts()
        assert other == counts


def test_se2_corrections_are_the_identity_at_initialisation(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    model = build_model(small_config, trained=False)
    batch = make_batch(small_config, torch.ones(3, 4, dtype=torch.bool), seed=11)
    with torch.no_grad():
        out = model(bev_tokens(small_config, 3), batch)
        enc = model.vector_encoder(batch["hd_points"], batch["hd_class"], batch["hd_mask"], "hd")
    for src in SOURCES:
        torch.testing.assert_close(out.se2[src], torch.zeros(3, 3), rtol=0, atol=0)
    m = batch["hd_mask"]
    torch.testing.assert_close(enc.points[m], batch["hd_points"][m], rtol=0, atol=0)
    assert float(out.aux_loss) == 0.0


# ------------------------------------------------------------------------------------ issue 14
def test_do_no_harm_at_init_for_every_subset(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
    all_subsets: Callable[[], torch.Tensor],
) -> None:
    """At initialisation X_UMPE = LN(X) exactly, whatever is present: the vector path (zero W_V) and the
    raster path (zero W) both add exactly nothing, even with alpha at the schedule's top."""
    model = build_model(small_config, trained=False)
    model.set_alpha(0.6)
    present = all_subsets()
    batch = make_batch(small_config, present, seed=21)
    x = bev_tokens(small_config, 16, seed=3)
    with torch.no_grad():
        out = model(x, batch)
        ln = model.fusion.norm_y(x)
    assert bool(out.effective_present[:, :2].any())  # vector sources really are present in some frames
    torch.testing.assert_close(out.x, ln, rtol=0, atol=0)
    torch.testing.assert_close(out.x, torch.nn.functional.layer_norm(x, (small_config.channels,)))
    # Other polylines change nothing either: no prior can move a fresh model.
    g = torch.Generator().manual_seed(9)
    moved = dict(batch)
    for src in ("hd", "sd"):
        pts = batch[f"{src}_points"]
        moved[f"{src}_points"] = torch.where(batch[f"{src}_mask"][:, :, None, None],
                                             torch.randn(pts.shape, generator=g) * 10, pts)
    with torch.no_grad():
        other = model(x, moved).x
    torch.testing.assert_close(other, ln, rtol=0, atol=0)


def test_vector_path_learns_from_the_first_step(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    """Do-no-harm is not a dead path: W_V gets a gradient at step 0 and, after one step, a frame with HD
    polylines is moved away from LN(X) while a frame without priors stays exactly LN(X)."""
    model = build_model(small_config, trained=False).train()
    present = torch.tensor([[True, False, False, False], [False, False, False, False]])
    batch = make_batch(small_config, present, seed=22)
    x = bev_tokens(small_config, 2, seed=4)
    target = torch.randn_like(x)
    loss = (model(x, batch).x - target).square().mean()
    loss.backward()
    assert float(model.cross_attention.v_proj["hd"].weight.grad.abs().max()) > 0
    assert model.cross_attention.v_proj["sd"].weight.grad is None or float(
        model.cross_attention.v_proj["sd"].weight.grad.abs().max()) == 0  # no SD in the batch
    torch.optim.SGD(model.parameters(), lr=1.0).step()
    with torch.no_grad():
        out = model.eval()(x, batch).x
        ln = model.fusion.norm_y(x)
    assert float((out[0] - ln[0]).norm() / ln[0].norm()) > 1e-3
    torch.testing.assert_close(out[1], ln[1], rtol=0, atol=0)


def test_kv_projections_are_per_source(
    small_config: UMPEConfig,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    """Changing SD's K / V changes frames with SD polylines and leaves HD-only frames untouched."""
    model = build_model(small_config)
    present = torch.tensor([[True, False, False, False], [False, True, False, False]])
    batch = make_batch(small_config, present, seed=23)
    x = bev_tokens(small_config, 2, seed=5)
    with torch.no_grad():
        ref = model(x, batch).x
        model.cross_attention.k_proj["sd"].weight.mul_(-1.5)
        model.cross_attention.v_proj["sd"].weight.mul_(2.0)
        got = model(x, batch).x
    torch.testing.assert_close(got[0], ref[0], rtol=0, atol=0)
    assert not torch.allclose(got[1], ref[1])


def _independence_error(model: UMPE, x: torch.Tensor, batch: dict) -> float:
    """max_i |f(batch)_i - f(frame i alone)| in the model's current mode."""
    with torch.no_grad():
        together = model(x, batch).x
        worst = 0.0
        for i in range(x.shape[0]):
            alone = model(x[i:i + 1], {k: v[i:i + 1] for k, v in batch.items()}).x[0]
            worst = max(worst, float((alone - together[i]).abs().max()))
    return worst


@pytest.mark.parametrize("norm", ["group", "frozen_bn"])
def test_frames_are_independent_in_train_mode(
    norm: str,
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
    all_subsets: Callable[[], torch.Tensor],
) -> None:
    """In train mode a frame's output is its own: no batch statistics anywhere (dropout 0, the only
    randomness), whatever the other frames hold and whichever rasters share the backbone's batch."""
    cfg = UMPEConfig.small(raster_norm=norm)
    model = build_model(cfg).train()
    present = all_subsets()
    n_valid = [0 if k % 5 == 0 else 1 + k % 6 for k in range(16)]  # zero-polyline frames mixed in
    batch = make_batch(cfg, present, seed=24, n_valid=n_valid)
    x = bev_tokens(cfg, 16, seed=6)
    assert _independence_error(model, x, batch) < 1e-5
    # Deterministic given its inputs (SourceDropout lives in the data path, not in forward).
    with torch.no_grad():
        torch.testing.assert_close(model(x, batch).x, model(x, batch).x, rtol=0, atol=0)


def test_batch_statistics_would_couple_frames(
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    """The independence check catches coupling: the same model with plain BatchNorm2d fails it."""
    cfg = UMPEConfig.small()
    model = build_model(cfg).train()
    backbone = model.raster_encoder.backbone
    for name, module in list(backbone.named_modules()):
        for child_name, child in list(module.named_children()):
            if isinstance(child, torch.nn.GroupNorm):
                setattr(module, child_name, torch.nn.BatchNorm2d(child.num_channels))
    present = torch.ones(4, 4, dtype=torch.bool)
    batch = make_batch(cfg, present, seed=25)
    x = bev_tokens(cfg, 4, seed=7)
    assert _independence_error(model, x, batch) > 1e-3


def test_frozen_batch_norm_keeps_its_statistics(
    build_model: Callable[..., UMPE],
    bev_tokens: Callable[..., torch.Tensor],
    make_batch: Callable[..., dict],
) -> None:
    from priorkit.model.resnet import FrozenBatchNorm2d

    cfg = UMPEConfig.small(raster_norm="frozen_bn")
    model = build_model(cfg).train()
    norms = [m for m in model.modules() if isinstance(m, FrozenBatchNorm2d)]
    assert len(norms) == 20  # stem + 4 stages x 2 blocks x 2 + 3 downsample projections
    before = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    out = model(bev_tokens(cfg, 2), make_batch(cfg, torch.ones(2, 4, dtype=torch.bool), seed=26))
    out.x.mean().backward()
    after = {k: v for k, v in model.state_dict().items() if "running" in k}
    assert before.keys() == after.keys() and len(before) == 40
    for key in before:
        torch.testing.assert_close(after[key], before[key], rtol=0, atol=0)
    assert all(m.weight.grad is not None for m in norms)
    with pytest.raises(ValueError, match="raster_norm"):
        UMPEConfig(raster_norm="batch")
