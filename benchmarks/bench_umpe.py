"""Forward time per frame of UMPE alone at C = 256 on a 200 x 100 BEV, against named baselines.

    python benchmarks/bench_umpe.py                  # CPU, batch 1 and 8
    python benchmarks/bench_umpe.py --device cuda    # the same on a GPU, if there is one

Baselines, measured in the same run on the same inputs:

- ``layernorm``: LN(X), what UMPE returns with every prior absent (the host's do-nothing pass);
- ``raster-encoder``: UMPE's raster encoder alone (shared FiLM ResNet-18 on both rasters, projection,
  resize, micro-alignment, gating), the dominant cost;
- ``umpe-no-priors``: the whole UMPE with every prior absent (its masking overhead).

Each figure is the median of ``--repeats`` timed forwards after ``--warmup`` untimed ones, divided by the
batch size; ratios are against ``raster-encoder`` and ``layernorm``. Frames carry 40 HD and 60 SD polylines
(P = 11) and both rasters, all present. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from priorkit.model import UMPE, UMPEConfig


def make_inputs(config: UMPEConfig, batch: int, n_hd: int, n_sd: int, device: torch.device,
                seed: int = 0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """BEV tokens [B, H·W, C] and a full batch (all four priors present) on ``device``."""
    g = torch.Generator().manual_seed(seed)
    grid, p = config.grid, config.points_per_polyline
    half = torch.tensor(grid.half_extent_m)

    def lines(n: int) -> torch.Tensor:
        start = (torch.rand(batch, n, 1, 2, generator=g) * 2 - 1) * half
        return start + torch.randn(batch, n, 1, 2, generator=g) * torch.linspace(0, 8, p).view(1, 1, p, 1)

    b = {
        "hd_points": lines(n_hd), "hd_class": torch.randint(0, 3, (batch, n_hd), generator=g),
        "hd_mask": torch.ones(batch, n_hd, dtype=torch.bool),
        "sd_points": lines(n_sd), "sd_class": torch.randint(0, 8, (batch, n_sd), generator=g),
        "sd_mask": torch.ones(batch, n_sd, dtype=torch.bool),
        "satellite": torch.randint(0, 256, (batch, 3, grid.height, grid.width), generator=g, dtype=torch.uint8),
        "sd_raster": torch.randint(0, 256, (batch, 3, grid.height, grid.width), generator=g, dtype=torch.uint8),
        "present": torch.ones(batch, 4, dtype=torch.bool),
    }
    x = torch.randn(batch, grid.num_tokens, config.channels, generator=g)
    return x.to(device), {k: v.to(device) for k, v in b.items()}


def time_ms(fn: Callable[[], object], device: torch.device, warmup: int, repeats: int) -> float:
    """Median wall time of ``fn`` in milliseconds."""
    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--channels", type=int, default=256)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    config = UMPEConfig(channels=args.channels, dropout=0.0)
    torch.manual_seed(0)
    model = UMPE(config).to(device).eval()
    model.set_alpha(0.6)
    counts = model.parameter_counts()
    print(f"UMPE C={config.channels} on {config.grid.height}x{config.grid.width}, device {device}, "
          f"threads {torch.get_num_threads()}, params: vector {counts['vector'] / 1e6:.2f} M, "
          f"raster {counts['raster'] / 1e6:.2f} M, total {counts['total'] / 1e6:.2f} M")
    norm = torch.nn.LayerNorm(config.channels).to(device)
    print(f"{'batch':>5} | {'layernorm':>10} | {'raster-enc':>10} | {'umpe-no-priors':>14} | {'umpe':>10} | "
          f"{'umpe / raster-enc':>17} | {'umpe / layernorm':>16}   (ms per frame)")
    for batch in args.batches:
        x, b = make_inputs(config, batch, 40, 60, device)
        empty = dict(b, present=torch.zeros_like(b["present"]))
        with torch.inference_mode():
            t_ln = time_ms(lambda: norm(x), device, args.warmup, args.repeats) / batch
            t_ras = time_ms(lambda: model.raster_encoder(x, b["satellite"], b["sd_raster"], b["present"][:, 2:]),
                            device, args.warmup, args.repeats) / batch
            t_none = time_ms(lambda: model(x, empty), device, args.warmup, args.repeats) / batch
            t_umpe = time_ms(lambda: model(x, b), device, args.warmup, args.repeats) / batch
        print(f"{batch:5d} | {t_ln:10.2f} | {t_ras:10.2f} | {t_none:14.2f} | {t_umpe:10.2f} | "
              f"{t_umpe / t_ras:17.2f} | {t_umpe / t_ln:16.1f}")


if __name__ == "__main__":
    main()
