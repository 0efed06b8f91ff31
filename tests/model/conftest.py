"""Synthetic, valid batches in priorkit's batch contract for the UMPE tests (small grids, small C)."""

from __future__ import annotations

from collections.abc import Callable

import pytest

import torch

from priorkit.model import UMPE, UMPEConfig  # noqa: E402

Batch = dict[str, torch.Tensor]


def _make_batch(
    config: UMPEConfig,
    present: torch.Tensor | list[list[bool]],
    n_polylines: int = 6,
    seed: int = 0,
    image_hw: tuple[int, int] = (64, 32),
    n_valid: list[int] | None = None,
) -> Batch:
    """A random batch: polylines inside the grid's extent, valid classes, padded masks, uint8 rasters.

    ``present`` [B, 4] (hd, sd, satellite, sd_raster). ``n_valid`` [B]: real polylines per sample (default:
    random in 1..n_polylines); padding is filled with NaN, which the model must never read. Absent sources
    get NaN points, masks all false, and random images.
    """
    g = torch.Generator().manual_seed(seed)
    present = torch.as_tensor(present, dtype=torch.bool)
    b = present.shape[0]
    p = config.points_per_polyline
    half_r, half_c = config.grid.half_extent_m
    batch: Batch = {"present": present}
    for i, (src, n_cls) in enumerate((("hd", config.num_map_classes), ("sd", config.num_sd_classes))):
        start = (torch.rand(b, n_polylines, 1, 2, generator=g) * 2 - 1) * torch.tensor([half_r, half_c])
        step = torch.randn(b, n_polylines, 1, 2, generator=g)
        pts = start + step * torch.linspace(0, 1, p).view(1, 1, p, 1) * 5.0
        if n_valid is None:
            counts = torch.randint(1, n_polylines + 1, (b,), generator=g)
        else:
            counts = torch.as_tensor(n_valid)
        mask = torch.arange(n_polylines)[None, :] < counts[:, None]
        mask &= present[:, i, None]
        pts = torch.where(mask[:, :, None, None], pts, torch.full_like(pts, float("nan")))
        batch[f"{src}_points"] = pts.float()
        batch[f"{src}_class"] = torch.randint(0, n_cls, (b, n_polylines), generator=g)
        batch[f"{src}_mask"] = mask
    h, w = image_hw
    for src in ("satellite", "sd_raster"):
        batch[src] = torch.randint(0, 256, (b, 3, h, w), generator=g, dtype=torch.uint8)
    return batch


def _all_subsets() -> torch.Tensor:
    """The 16 presence subsets as a [16, 4] bool tensor (bit i = prior i)."""
    idx = torch.arange(16)
    return torch.stack([(idx >> i) & 1 for i in range(4)], 1).bool()


def _perturb_zero_inits(model: UMPE, scale: float = 0.05, seed: int = 1) -> None:
    """Give the zero-initialised layers (fusion W, SE(2) last layers) small random values, so that every
    path of the model is live (a trained model, as far as the tests are concerned)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in model.parameters():
            if torch.count_nonzero(param) == 0:
                param.copy_(torch.randn(param.shape, generator=g) * scale)


def _build_model(config: UMPEConfig, trained: bool = True, seed: int = 0) -> UMPE:
    """A UMPE in eval mode; ``trained``: zero-initialised layers perturbed and alpha = 0.6."""
    torch.manual_seed(seed)
    model = UMPE(config)
    if trained:
        _perturb_zero_inits(model)
        model.set_alpha(0.6)
    return model.eval()


def _bev_tokens(config: UMPEConfig, b: int, seed: int = 0) -> torch.Tensor:
    """Random BEV tokens X [b, H*W, C]."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, config.grid.num_tokens, config.channels, generator=g)


@pytest.fixture
def small_config() -> UMPEConfig:
    """C = 32 on a 20 x 10 grid, 2 encoder layers, no dropout."""
    return UMPEConfig.small()


@pytest.fixture
def make_batch() -> Callable[..., Batch]:
    return _make_batch


@pytest.fixture
def all_subsets() -> Callable[[], torch.Tensor]:
    return _all_subsets


@pytest.fixture
def perturb_zero_inits() -> Callable[..., None]:
    return _perturb_zero_inits


@pytest.fixture
def build_model() -> Callable[..., UMPE]:
    return _build_model


@pytest.fixture
def bev_tokens() -> Callable[..., torch.Tensor]:
    return _bev_tokens
