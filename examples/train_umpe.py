"""Train UMPE on priorkit shards without cameras, then evaluate every prior subset.

Learned BEV queries stand in for a sensor BEV; UMPE fuses the frame's priors into them; a small head
predicts the ground-truth map raster (divider, ped_crossing, boundary) rendered from ``gt_points`` /
``gt_class`` / ``gt_mask``. SourceDropout drops sources during training so one model serves every subset.

    priorkit extract examples/pittsburgh/lanes.toml --out out/lanes --workers 0   # frames along the lanes,
    python examples/train_umpe.py out/lanes --hd-perturb-m 0 --out runs/umpe      # area split, HD perturbed
    python examples/train_umpe.py out/lanes --eval-only runs/umpe/umpe.safetensors

It logs loss and per-class IoU, saves and loads checkpoints (the state_dict in safetensors, plus a JSON
sidecar with the configuration; never a pickled object), and prints a table shaped like the paper's
"effect of combining four map priors": one row per subset of {HD, SD, satellite, SD raster}, one column
per class IoU and their mean, all from the one trained model.

HD perturbation: unperturbed, the HD prior *is* the ground-truth boundary and the boundary score says
nothing. Extract the shards with the HD perturbation on; on top of that, ``--hd-perturb-m`` (default 1.0 m,
with 0.02 rad) perturbs each frame's HD polylines rigidly on the fly, in training and evaluation alike
(pass 0 to disable when the shards are already perturbed).

Split: when samples carry a ``split`` key ("train" / "val"), it is used; otherwise the dataset is split in
two contiguous blocks (first 80 % train, last 20 % val: a rough area split along the drive, since
neighbouring frames of one log are near duplicates).

Importable: :func:`train` (data from ``shard_dir`` or from an iterable of batches), :func:`evaluate_subsets`,
:func:`render_gt_raster`, :func:`fixed_batch_from_shards`, :func:`synthetic_batch`.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from priorkit.model import MAP_CLASSES, PRIOR_ORDER, BevGrid, UMPE, UMPEConfig
from priorkit.model.config import PRIORKIT_CANVAS

Batch = dict[str, object]

#: Short names of the priors for the table.
PRIOR_LABELS: tuple[str, ...] = ("HD", "SD", "Sat", "SDr")


# ------------------------------------------------------------------------------------------------ data
def make_dataset(shard_dir: str | Path, max_polylines: int = 128):  # -> priorkit.torch.PriorDataset
    """A PriorDataset over the shards in ``shard_dir`` with all four priors and decoded images."""
    try:
        from priorkit.torch import PriorDataset
    except ImportError as exc:  # the dataset module is part of priorkit's torch extra
        raise SystemExit(f"priorkit.torch.PriorDataset is not available ({exc}); "
                         "install priorkit with the torch extra") from exc
    return PriorDataset(shard_dir, priors=PRIOR_ORDER, max_polylines=max_polylines, decode_images=True)


def split_indices(dataset: Sequence[Mapping[str, object]], val_fraction: float = 0.2) -> tuple[list[int], list[int]]:
    """(train, val) indices: by the dataset's per-sample ``splits`` ("train" vs "val" / "test") when it has
    both, else two contiguous blocks (the last ``val_fraction`` of the frames for validation)."""
    n = len(dataset)
    splits = list(getattr(dataset, "splits", None) or [])
    if len(splits) == n:
        train = [i for i, s in enumerate(splits) if s == "train"]
        val = [i for i, s in enumerate(splits) if s in ("val", "validation", "test")]
        if train and val:
            return train, val
    n_val = max(1, int(round(n * val_fraction))) if n > 1 else 0
    return list(range(n - n_val)), list(range(n - n_val, n))


def make_loader(dataset, indices: Sequence[int], batch_size: int, shuffle: bool, seed: int,
                num_workers: int = 0) -> torch.utils.data.DataLoader:
    """DataLoader over ``indices`` of ``dataset`` collated with ``priorkit.torch.collate_priors``."""
    from priorkit.torch import collate_priors

    subset = torch.utils.data.Subset(dataset, list(indices))
    gen = torch.Generator().manual_seed(seed)
    return torch.utils.data.DataLoader(subset, batch_size=batch_size, shuffle=shuffle, generator=gen,
                                       collate_fn=collate_priors, num_workers=num_workers, drop_last=False)


def fixed_batch_from_shards(shard_dir: str | Path, batch_size: int = 2, seed: int = 0,
                            max_polylines: int = 64) -> Batch:
    """One fixed, seeded batch of real frames from the shards (used by the overfit test)."""
    from priorkit.torch import collate_priors

    dataset = make_dataset(shard_dir, max_polylines=max_polylines)
    if len(dataset) == 0:
        raise ValueError(f"no frames in {shard_dir}")
    rng = np.random.default_rng(seed)
    picks = sorted(rng.choice(len(dataset), size=min(batch_size, len(dataset)), replace=False).tolist())
    return collate_priors([dataset[i] for i in picks])


def synthetic_batch(batch_size: int = 2, seed: int = 0, n_polylines: int = 8, points_per_polyline: int = 11,
                    gt_points: int = 20, canvas: BevGrid = PRIORKIT_CANVAS) -> Batch:
    """A batch in the batch contract made of random straight-ish roads: the ground truth's boundaries and
    dividers, an HD prior equal to its boundaries, SD centre lines, and rasters drawn from them. For tests
    and for trying the example without shards."""
    rng = np.random.default_rng(seed)
    b, p, q = batch_size, points_per_polyline, gt_points
    half_x, half_y = 0.5 * canvas.height * canvas.resolution_m, 0.5 * canvas.width * canvas.resolution_m
    gt_pts = np.zeros((b, n_polylines, q, 2), np.float32)
    gt_cls = np.zeros((b, n_polylines), np.int64)
    sd_pts = np.zeros((b, n_polylines, p, 2), np.float32)
    sd_cls = rng.integers(0, 8, (b, n_polylines))
    for i in range(b):
        for j in range(n_polylines):
            y0 = rng.uniform(-half_y * 0.8, half_y * 0.8)
            slope = rng.uniform(-0.15, 0.15)
            xs = np.linspace(-half_x, half_x, q)
            gt_pts[i, j] = np.stack([xs, y0 + slope * xs], -1)
            gt_cls[i, j] = rng.integers(0, 3)
            xs_p = np.linspace(-half_x, half_x, p)
            sd_pts[i, j] = np.stack([xs_p, y0 + 1.5 + slope * xs_p], -1)
    gt_mask = np.ones((b, n_polylines), bool)
    idx = np.linspace(0, q - 1, p).round().astype(int)
    hd_pts = gt_pts[:, :, idx]
    hd_mask = gt_cls == 2
    batch: Batch = {
        "hd_points": torch.from_numpy(hd_pts), "hd_class": torch.from_numpy(gt_cls.copy()),
        "hd_mask": torch.from_numpy(hd_mask),
        "sd_points": torch.from_numpy(sd_pts), "sd_class": torch.from_numpy(sd_cls),
        "sd_mask": torch.ones(b, n_polylines, dtype=torch.bool),
        "gt_points": torch.from_numpy(gt_pts), "gt_class": torch.from_numpy(gt_cls),
        "gt_mask": torch.from_numpy(gt_mask), "gt_present": torch.ones(b, dtype=torch.bool),
        "present": torch.ones(b, 4, dtype=torch.bool),
    }
    gt = render_gt_raster(batch, canvas, line_width_m=1.2)  # [B,3,H,W]
    sat = (gt.amax(1, keepdim=True) * 180 + torch.from_numpy(rng.integers(0, 60, (b, 1, canvas.height,
                                                                                  canvas.width)))).clamp(0, 255)
    batch["satellite"] = sat.expand(-1, 3, -1, -1).to(torch.uint8).contiguous()
    batch["sd_raster"] = (gt.roll(shifts=5, dims=-1) * 255).to(torch.uint8)
    batch["log_id"] = ["synthetic"] * b
    batch["frame_index"] = torch.arange(b)
    return batch


def cycle(batches: Iterable[Batch]) -> Iterator[Batch]:
    """Repeat an iterable of batches forever (re-iterating it: a shuffling DataLoader reshuffles)."""
    while True:
        empty = True
        for batch in batches:
            empty = False
            yield batch
        if empty:
            raise ValueError("no training batches")


# ----------------------------------------------------------------------------------------- targets
def render_gt_raster(batch: Mapping[str, object], grid: BevGrid, line_width_m: float = 0.9) -> Tensor:
    """Ground-truth map raster [B, 3, H, W] float {0, 1} (divider, ped_crossing, boundary) on ``grid``,
    drawn with cv2.polylines from ``gt_points`` [B, M, Q, 2] (m), ``gt_class`` [B, M], ``gt_mask`` [B, M].
    Frames without ground truth (``gt_present`` false) are all zero."""
    pts = batch["gt_points"].detach().cpu().numpy().astype(np.float64)  # type: ignore[union-attr]
    cls = batch["gt_class"].detach().cpu().numpy()  # type: ignore[union-attr]
    mask = batch["gt_mask"].detach().cpu().numpy().astype(bool)  # type: ignore[union-attr]
    gt_present = batch.get("gt_present")
    present = np.ones(pts.shape[0], bool) if gt_present is None else np.asarray(gt_present.cpu(), bool)
    b = pts.shape[0]
    out = np.zeros((b, len(MAP_CLASSES), grid.height, grid.width), np.uint8)
    thickness = max(1, int(round(line_width_m / grid.resolution_m)))
    shift = 4
    for i in range(b):
        if not present[i]:
            continue
        for j in np.nonzero(mask[i])[0]:
            line = pts[i, j]
            line = line[np.isfinite(line).all(-1)]
            if len(line) < 2:
                continue
            rows, cols = _metric_to_cells(grid, line)
            poly = np.stack([cols, rows], -1) * (1 << shift)  # cv2: (x = column, y = row), centres at ints
            canvas = np.ascontiguousarray(out[i, int(cls[i, j])])
            cv2.polylines(canvas, [np.round(poly).astype(np.int32)], False, 1, thickness, cv2.LINE_8, shift)
            out[i, int(cls[i, j])] = canvas
    return torch.from_numpy(out).float()


def _metric_to_cells(grid: BevGrid, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rel = pts - np.asarray(grid.center_m)
    along_row = rel @ np.asarray(grid.row_axis)
    along_col = rel @ np.asarray(grid.col_axis)
    return (along_row / grid.resolution_m + 0.5 * grid.height - 0.5,
            along_col / grid.resolution_m + 0.5 * grid.width - 0.5)


def perturb_hd(batch: Batch, max_shift_m: float, max_rot_rad: float, generator: torch.Generator) -> Batch:
    """A copy of ``batch`` whose HD polylines are moved by a random rigid motion per frame."""
    if (max_shift_m <= 0 and max_rot_rad <= 0) or not isinstance(batch.get("hd_points"), Tensor):
        return batch
    pts = batch["hd_points"]
    b = pts.shape[0]  # type: ignore[union-attr]
    shift = (torch.rand(b, 2, generator=generator) * 2 - 1) * max_shift_m
    rot = (torch.rand(b, generator=generator) * 2 - 1) * max_rot_rad
    c, s = torch.cos(rot), torch.sin(rot)
    r = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    moved = torch.einsum("bij,bnpj->bnpi", r, pts) + shift[:, None, None, :]  # type: ignore[arg-type]
    return dict(batch, hd_points=moved)


def downsample_rasters(batch: Batch, factor: int) -> Batch:
    """A copy of ``batch`` with its rasters shrunk by ``factor`` (area average for the satellite, nearest
    for the SD raster so its palette stays exact): the example's coarser BEV grid, at a quarter of the
    backbone's cost per halving."""
    if factor <= 1:
        return batch
    out = dict(batch)
    for key, mode in (("satellite", "area"), ("sd_raster", "nearest")):
        img = batch.get(key)
        if isinstance(img, Tensor):
            size = (img.shape[-2] // factor, img.shape[-1] // factor)
            small = F.interpolate(img.float(), size=size, mode=mode)
            out[key] = small.round().clamp(0, 255).to(torch.uint8)
    return out


def mask_priors(batch: Batch, subset: Sequence[bool]) -> Batch:
    """A copy of ``batch`` with only the priors in ``subset`` (hd, sd, satellite, sd_raster) present."""
    keep = torch.tensor(subset, dtype=torch.bool)
    return dict(batch, present=batch["present"] & keep)  # type: ignore[operator]


# --------------------------------------------------------------------------------------------- model
@dataclass(frozen=True)
class TrainConfig:
    """Settings of the example (saved beside each checkpoint)."""

    channels: int = 64
    bev_downsample: int = 2
    steps: int = 200
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    source_dropout_p: float = 0.3
    hd_perturb_m: float = 1.0
    hd_perturb_rad: float = 0.02
    line_width_m: float = 0.9
    stage1_fraction: float = 0.5
    log_every: int = 10
    max_polylines: int = 128
    raster_output_stride: int = 16
    encoder_layers: int = 2


class PriorOnlyMapper(nn.Module):
    """Learned BEV queries (no cameras) -> UMPE -> a small head predicting the 3-class map raster."""

    def __init__(self, config: UMPEConfig) -> None:
        super().__init__()
        g, c = config.grid, config.channels
        self.config = config
        self.queries = nn.Parameter(torch.randn(1, c, g.height, g.width) * 0.02)
        self.umpe = UMPE(config)
        self.head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.GELU(), nn.Conv2d(c, len(MAP_CLASSES), 1))

    def forward(self, batch: Mapping[str, object]) -> tuple[Tensor, Tensor]:
        """batch -> (logits [B, 3, H, W], UMPE's auxiliary loss)."""
        g, c = self.config.grid, self.config.channels
        b = batch["present"].shape[0]  # type: ignore[union-attr]
        x = self.queries.expand(b, -1, -1, -1).flatten(2).transpose(1, 2)
        out = self.umpe(x, batch)  # type: ignore[arg-type]
        feats = out.x.transpose(1, 2).reshape(b, c, g.height, g.width)
        return self.head(feats), out.aux_loss


def umpe_config_for(train_cfg: TrainConfig) -> UMPEConfig:
    """UMPE on the priorkit canvas, coarsened by ``bev_downsample``, at the example's C."""
    d = train_cfg.bev_downsample
    if PRIORKIT_CANVAS.height % d or PRIORKIT_CANVAS.width % d:
        raise ValueError(f"bev_downsample must divide {PRIORKIT_CANVAS.height} and {PRIORKIT_CANVAS.width}")
    grid = replace(PRIORKIT_CANVAS, height=PRIORKIT_CANVAS.height // d, width=PRIORKIT_CANVAS.width // d,
                   resolution_m=PRIORKIT_CANVAS.resolution_m * d)
    heads = 4 if train_cfg.channels % 4 == 0 else 1
    return UMPEConfig(channels=train_cfg.channels, grid=grid, heads=heads, encoder_layers=train_cfg.encoder_layers,
                      dropout=0.0, raster_output_stride=train_cfg.raster_output_stride)


def map_loss(logits: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """BCE + soft Dice over the three classes, on frames with ground truth (``valid`` [B] bool)."""
    if not bool(valid.any()):
        return logits.sum() * 0.0
    logits, target = logits[valid], target[valid]
    bce = F.binary_cross_entropy_with_logits(logits, target)
    prob = torch.sigmoid(logits)
    inter = (prob * target).sum((0, 2, 3))
    dice = 1 - (2 * inter + 1) / (prob.sum((0, 2, 3)) + target.sum((0, 2, 3)) + 1)
    return bce + dice.mean()


@dataclass
class IoUMeter:
    """Accumulates per-class intersection and union over frames with ground truth."""

    inter: np.ndarray = field(default_factory=lambda: np.zeros(len(MAP_CLASSES)))
    union: np.ndarray = field(default_factory=lambda: np.zeros(len(MAP_CLASSES)))

    def update(self, logits: Tensor, target: Tensor, valid: Tensor) -> None:
        pred = (logits[valid] > 0).bool()
        tgt = target[valid].bool()
        self.inter += (pred & tgt).sum((0, 2, 3)).cpu().numpy()
        self.union += (pred | tgt).sum((0, 2, 3)).cpu().numpy()

    def iou(self) -> dict[str, float]:
        """Per-class IoU (nan where the class never occurs nor is predicted)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            values = self.inter / self.union
        return {name: float(v) for name, v in zip(MAP_CLASSES, values)}


# --------------------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | Path, model: PriorOnlyMapper, train_cfg: TrainConfig, step: int) -> Path:
    """Weights in safetensors, configuration in a JSON sidecar (``<path>.json``)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(state, str(path))
    meta = {"train": asdict(train_cfg), "step": step, "format": "priorkit-umpe-example/1"}
    path.with_suffix(path.suffix + ".json").write_text(json.dumps(meta, indent=2))
    return path


def load_checkpoint(path: str | Path) -> tuple[PriorOnlyMapper, TrainConfig, int]:
    """Rebuild the model from the JSON sidecar and load the safetensors weights."""
    from safetensors.torch import load_file

    path = Path(path)
    meta = json.loads(path.with_suffix(path.suffix + ".json").read_text())
    train_cfg = TrainConfig(**meta["train"])
    model = PriorOnlyMapper(umpe_config_for(train_cfg))
    model.load_state_dict(load_file(str(path)))
    return model, train_cfg, int(meta["step"])


# ------------------------------------------------------------------------------------------ training
@dataclass
class TrainResult:
    """What :func:`train` returns."""

    model: PriorOnlyMapper
    losses: list[float]
    train_iou: dict[str, float]
    checkpoint: Path | None
    seconds: float


def default_source_dropout(p: float, seed: int) -> Callable[[Batch], Batch] | None:
    """``priorkit.torch.SourceDropout(p, seed)`` (None when p == 0)."""
    if p <= 0:
        return None
    from priorkit.torch import SourceDropout

    return SourceDropout(p=p, seed=seed)


def train(
    shard_dir: str | Path | None,
    steps: int,
    C: int = 64,  # noqa: N803 - the paper's name
    *,
    batches: Iterable[Batch] | None = None,
    train_cfg: TrainConfig | None = None,
    source_dropout: Callable[[Batch], Batch] | None | str = "default",
    out_dir: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> TrainResult:
    """Train the example model.

    Args:
        shard_dir: priorkit shards (a directory or manifest); ignored when ``batches`` is given.
        steps: optimisation steps.
        C: BEV channels.
        batches: an iterable of collated batches to use instead of the shards (cycled), e.g. one fixed batch.
        train_cfg: the remaining settings (its ``channels`` and ``steps`` are replaced by ``C`` and ``steps``).
        source_dropout: a callable applied to each training batch; "default" builds
            ``priorkit.torch.SourceDropout(p=train_cfg.source_dropout_p)``; None disables it.
        out_dir: where to write ``umpe.safetensors`` (+ ``.json``) at the end; None: no checkpoint.
        log: where log lines go.
    """
    cfg = replace(train_cfg or TrainConfig(), channels=C, steps=steps)
    torch.manual_seed(cfg.seed)
    if batches is None:
        if shard_dir is None:
            raise ValueError("give shard_dir or batches")
        dataset = make_dataset(shard_dir, cfg.max_polylines)
        train_idx, _ = split_indices(dataset)
        batches = make_loader(dataset, train_idx, cfg.batch_size, shuffle=True, seed=cfg.seed)
    dropout = default_source_dropout(cfg.source_dropout_p, cfg.seed) if source_dropout == "default" else source_dropout
    model = PriorOnlyMapper(umpe_config_for(cfg))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    stage1 = max(1, int(steps * cfg.stage1_fraction))
    losses: list[float] = []
    frames_with_gt = 0
    meter = IoUMeter()
    start = time.perf_counter()
    model.train()
    for step, batch in zip(range(steps), cycle(batches)):
        alpha = model.umpe.set_alpha_for_step(step, stage1, steps - stage1)
        batch = perturb_hd(batch, cfg.hd_perturb_m, cfg.hd_perturb_rad, gen)
        if dropout is not None:
            batch = dropout(batch)  # type: ignore[operator]
        batch = downsample_rasters(batch, cfg.bev_downsample)
        target = render_gt_raster(batch, model.config.grid, cfg.line_width_m)
        valid = batch["gt_present"].bool()  # type: ignore[union-attr]
        frames_with_gt += int(valid.sum())
        logits, aux = model(batch)
        loss = map_loss(logits, target, valid) + aux
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        meter.update(logits.detach(), target, valid)
        if cfg.log_every and (step % cfg.log_every == 0 or step == steps - 1):
            ious = meter.iou()
            log(f"step {step:5d}  loss {losses[-1]:.4f}  alpha {alpha:.2f}  "
                + "  ".join(f"{k} {v:.3f}" for k, v in ious.items()))
            meter = IoUMeter()
    if frames_with_gt == 0:
        log("warning: no training frame had ground truth (gt_present); only the SE(2) regulariser was "
            "trained. Extract the shards with the [hd] section configured.")
    train_iou = meter.iou()
    ckpt = save_checkpoint(Path(out_dir) / "umpe.safetensors", model, cfg, steps) if out_dir else None
    return TrainResult(model=model, losses=losses, train_iou=train_iou, checkpoint=ckpt,
                       seconds=time.perf_counter() - start)


# -------------------------------------------------------------------------------------------- eval
def all_subsets() -> list[tuple[bool, bool, bool, bool]]:
    """The 16 subsets of (hd, sd, satellite, sd_raster), the empty set first, growing."""
    subsets = list(itertools.product((False, True), repeat=4))
    return sorted(subsets, key=lambda s: (sum(s), [not v for v in s]))


@torch.no_grad()
def evaluate_subsets(
    model: PriorOnlyMapper,
    batches: Iterable[Batch],
    train_cfg: TrainConfig,
    subsets: Sequence[Sequence[bool]] | None = None,
) -> list[tuple[tuple[bool, ...], dict[str, float]]]:
    """Per-class IoU of the one trained model with each subset of priors present (no retraining)."""
    model.eval()
    subsets = [tuple(s) for s in (subsets or all_subsets())]
    meters = {s: IoUMeter() for s in subsets}
    for i, batch in enumerate(batches):
        batch = perturb_hd(batch, train_cfg.hd_perturb_m, train_cfg.hd_perturb_rad,
                           torch.Generator().manual_seed(10_000 + i))
        batch = downsample_rasters(batch, train_cfg.bev_downsample)
        target = render_gt_raster(batch, model.config.grid, train_cfg.line_width_m)
        valid = batch["gt_present"].bool()  # type: ignore[union-attr]
        for s in subsets:
            logits, _ = model(mask_priors(batch, s))
            meters[s].update(logits, target, valid)
    return [(s, meters[s].iou()) for s in subsets]


def format_subset_table(rows: Sequence[tuple[tuple[bool, ...], dict[str, float]]]) -> str:
    """A text table shaped like the paper's "effect of combining four map priors"."""
    head = " | ".join(f"{p:^3}" for p in PRIOR_LABELS) + " | " + " | ".join(f"{c:>12}" for c in MAP_CLASSES)
    lines = [head + " |         mIoU", "-" * (len(head) + 15)]
    for subset, ious in rows:
        marks = " | ".join(f"{'x' if on else ' ':^3}" for on in subset)
        vals = [ious[c] for c in MAP_CLASSES]
        miou = float(np.nanmean(vals)) if not all(math.isnan(v) for v in vals) else float("nan")
        lines.append(marks + " | " + " | ".join(f"{100 * v:12.1f}" for v in vals) + f" | {100 * miou:12.1f}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("shards", help="directory (or manifest) of priorkit shards")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--channels", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--bev-downsample", type=int, default=2, help="coarsen the 200 x 100 BEV by this")
    parser.add_argument("--hd-perturb-m", type=float, default=1.0)
    parser.add_argument("--source-dropout", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/umpe", help="checkpoint directory")
    parser.add_argument("--eval-only", metavar="CKPT", help="skip training, evaluate this checkpoint")
    args = parser.parse_args(argv)

    if args.eval_only:
        model, cfg, step = load_checkpoint(args.eval_only)
        print(f"loaded {args.eval_only} (step {step})")
    else:
        cfg = TrainConfig(batch_size=args.batch_size, lr=args.lr, bev_downsample=args.bev_downsample,
                          hd_perturb_m=args.hd_perturb_m, source_dropout_p=args.source_dropout, seed=args.seed)
        result = train(args.shards, args.steps, args.channels, train_cfg=cfg, out_dir=args.out)
        print(f"trained {args.steps} steps in {result.seconds:.0f} s; checkpoint {result.checkpoint}")
        model, cfg, _ = load_checkpoint(result.checkpoint)  # type: ignore[arg-type]  # round trip
    dataset = make_dataset(args.shards, cfg.max_polylines)
    _, val_idx = split_indices(dataset)
    loader = make_loader(dataset, val_idx, cfg.batch_size, shuffle=False, seed=cfg.seed)
    rows = evaluate_subsets(model, loader, cfg)
    print(f"\nEffect of combining four map priors (IoU %, {len(val_idx)} val frames, one model):")
    print(format_subset_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
