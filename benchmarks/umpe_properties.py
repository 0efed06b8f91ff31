"""UMPE's measurable properties against the paper: parameter counts, do-no-harm at initialisation, and
per-sample independence in train mode.

    python benchmarks/umpe_properties.py            # C = 256 on the 200 x 100 canvas, the paper's setting
    python benchmarks/umpe_properties.py --small    # C = 32 on a 20 x 10 grid (seconds)

Prints, on random inputs (seeded; 40 HD and 60 SD polylines per frame, P = 11, both rasters):

- ``parameter_counts()`` per branch against the paper's +3.2 / +11.5 / +14.5 M over MapTRv2 (the nuScenes mapping table);
- do-no-harm: ``||X_UMPE - LN(X)|| / ||LN(X)||`` of a freshly initialised model with alpha at the
  schedule's top (0.6), for each of the 16 presence subsets (one frame per subset, one batch);
- independence: in train mode (dropout 0, the polyline transformer's only randomness), the largest
  ``|f(batch)_i - f(frame i alone)|`` over the batch's frames, relative to the largest |f(batch)|, with
  the zero-initialised layers given small random values so that every path is live.

Not a test (tests/model pins each property); it reports the figures quoted in docs/model.md.
"""

from __future__ import annotations

import argparse
import time

import torch

from priorkit.model import PAPER_PARAMS_M, UMPE, UMPEConfig


def random_batch(config: UMPEConfig, present: torch.Tensor, n_hd: int, n_sd: int, seed: int = 0,
                 image_hw: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
    """A batch in the batch contract: ``present`` [B, 4]; a random number (1..n) of real polylines per
    frame inside the grid's extent; uint8 rasters of ``image_hw`` (default: the grid's size)."""
    g = torch.Generator().manual_seed(seed)
    b = present.shape[0]
    grid, p = config.grid, config.points_per_polyline
    half = torch.tensor(grid.half_extent_m)
    batch: dict[str, torch.Tensor] = {"present": present}
    for i, (src, n, n_cls) in enumerate((("hd", n_hd, config.num_map_classes), ("sd", n_sd, config.num_sd_classes))):
        start = (torch.rand(b, n, 1, 2, generator=g) * 2 - 1) * half
        pts = start + torch.randn(b, n, 1, 2, generator=g) * torch.linspace(0, 8, p).view(1, 1, p, 1)
        counts = torch.randint(1, n + 1, (b,), generator=g)
        mask = (torch.arange(n)[None] < counts[:, None]) & present[:, i, None]
        batch[f"{src}_points"] = pts.float()
        batch[f"{src}_class"] = torch.randint(0, n_cls, (b, n), generator=g)
        batch[f"{src}_mask"] = mask
    h, w = image_hw or (grid.height, grid.width)
    for src in ("satellite", "sd_raster"):
        batch[src] = torch.randint(0, 256, (b, 3, h, w), generator=g, dtype=torch.uint8)
    return batch


def all_subsets() -> torch.Tensor:
    """The 16 presence subsets [16, 4] bool (bit i = prior i of hd, sd, satellite, sd_raster)."""
    idx = torch.arange(16)
    return torch.stack([(idx >> i) & 1 for i in range(4)], 1).bool()


def liven(model: UMPE, scale: float = 0.05, seed: int = 1) -> None:
    """Give every all-zero parameter small random values (a model after some training)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in model.parameters():
            if torch.count_nonzero(param) == 0:
                param.copy_(torch.randn(param.shape, generator=g) * scale)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--small", action="store_true", help="C = 32 on a 20 x 10 grid instead of the paper's")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    with torch.device("meta"):
        counts = UMPE(UMPEConfig()).parameter_counts()
    print("parameter counts at C = 256 (M): measured / paper (difference)")
    for group in ("vector", "raster", "total"):
        m, ref = counts[group] / 1e6, PAPER_PARAMS_M[group]
        print(f"  {group:7s} {m:6.3f} / {ref:5.1f}  ({100 * (m - ref) / ref:+.1f} %)")

    cfg = UMPEConfig.small() if args.small else UMPEConfig(dropout=0.0)
    n_hd, n_sd = (6, 6) if args.small else (40, 60)
    hw = (64, 32) if args.small else None
    present = all_subsets()
    batch = random_batch(cfg, present, n_hd, n_sd, seed=1, image_hw=hw)
    x = torch.randn(16, cfg.grid.num_tokens, cfg.channels, generator=torch.Generator().manual_seed(0))

    start = time.perf_counter()
    torch.manual_seed(0)
    model = UMPE(cfg).eval()
    model.set_alpha(0.6)
    with torch.no_grad():
        out = model(x, batch).x
        ln = torch.nn.functional.layer_norm(x, (cfg.channels,))
    rel = ((out - ln).flatten(1).norm(dim=1) / ln.flatten(1).norm(dim=1)).tolist()
    names = ("hd", "sd", "sat", "sdr")
    print(f"\ndo-no-harm at init (alpha 0.6), ||X_UMPE - LN(X)|| / ||LN(X)|| per subset "
          f"(C = {cfg.channels}, {cfg.grid.height} x {cfg.grid.width}):")
    for k in range(16):
        label = "+".join(n for n, on in zip(names, present[k].tolist()) if on) or "none"
        print(f"  {label:16s} {rel[k]:.3e}")
    print(f"  max over the 16 subsets: {max(rel):.3e}")

    liven(model)
    model.train()
    full = torch.ones(4, 4, dtype=torch.bool)
    full[1, 2] = False  # a frame without satellite changes which images share the backbone's batch
    full[2, 0] = False
    b4 = random_batch(cfg, full, n_hd, n_sd, seed=2, image_hw=hw)
    x4 = x[:4]
    with torch.no_grad():
        together = model(x4, b4).x
        worst = 0.0
        for i in range(4):
            alone = model(x4[i:i + 1], {k: v[i:i + 1] for k, v in b4.items()}).x[0]
            worst = max(worst, float((alone - together[i]).abs().max()))
    scale = float(together.abs().max())
    print(f"\nindependence in train mode: max |f(batch)_i - f(frame i)| = {worst:.3e} "
          f"({worst / scale:.3e} of max |f|), batch of 4")
    print(f"\n({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
