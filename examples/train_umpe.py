"""Train UMPE on priorkit shards without cameras, with the paper's curriculum, and score every prior subset
in the paper's metric (vectorised mAP).

Learned BEV queries stand in for a sensor BEV; UMPE fuses the frame's priors into them; two heads read the
result: a small MapTR-style vector decoder (:mod:`priorkit.model.map_head`: instance x point queries,
Hungarian matching, point-order-invariant loss) that outputs map elements, and a dense auxiliary head
predicting the divider / ped_crossing / boundary raster (MapTRv2's auxiliary BEV segmentation). With
``--proposals dense`` the decoder is two-stage: its instances start at the dense head's peaks (default
``learned``: MapTR's learned starting points).

    priorkit extract examples/pittsburgh/lanes.toml --out out/lanes --workers 0   # frames along the lanes
    python examples/train_umpe.py out/lanes --threads 1 --out runs/umpe            # train, then score
    python examples/train_umpe.py out/lanes --eval-only runs/umpe/umpe.safetensors
    priorkit eval runs/umpe/predictions.parquet out/lanes --split val --by-subset  # the same table

Curriculum (the paper's "Implementation Details"): two parameter groups, the prior branches (UMPE) at
``--lr-prior`` and the host (BEV queries, map decoder, dense head) at the lower ``--lr-host``; stage 1
(``--stage1-fraction`` of the steps) ramps alpha linearly 0 -> ``--stage1-alpha`` (0.2); stage 2 multiplies
both learning rates by ``--stage2-lr-scale`` and ramps alpha on to ``--stage2-alpha`` (0.6); the fusion's W
and the vector path's W_V start at zero (do-no-harm). SourceDropout (``priorkit.torch``, p = 0.3) drops one
present source per encoder and frame, in the data path.

HD perturbation: unperturbed, the HD prior *is* the ground-truth boundary. The shards' definition is the
only one (``[hd.perturb]``, :class:`priorkit.config.HdPerturbation`, drawn by
``priorkit.priors.hd_vector.perturbation_rng(seed, log_id, frame_index)``): with ``--hd-perturb auto``
(default) the example perturbs on the fly, with that definition and the ``--hd-sigma-*`` settings, only
when the shards' metadata says their HD prior is not perturbed already; ``on`` / ``off`` force it.

Split: the shards' ``split`` ("train" / "val") when they have both; otherwise two contiguous blocks (first
80 % train, last 20 % val).

Outputs in ``--out``: ``umpe.safetensors`` (+ ``.json`` sidecar with the settings; never a pickle),
``predictions.parquet`` in the ``priorkit eval`` format (one row per val frame and subset), and the
powerset table printed in AP (%, mean over 0.5 / 1.0 / 1.5 m), one row per subset of {HD, SD, Sat, SDr},
all from the one model (subsets toggled at test time only).

Importable: :func:`train`, :func:`predict_subsets`, :func:`evaluate_subsets`, :func:`render_gt_raster`,
:func:`fixed_batch_from_shards`, :func:`synthetic_batch`, :func:`perturb_hd`, :func:`param_groups`.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from priorkit.config import HdPerturbation
from priorkit.model import MAP_CLASSES, PRIOR_ORDER, BevGrid, UMPE, UMPEConfig, alpha_schedule
from priorkit.model.config import PRIORKIT_CANVAS
from priorkit.model.map_head import MapElementHead, MapElementOutput, dense_proposals, map_element_loss
from priorkit.priors.hd_vector import perturbation_offset, perturbation_rng

Batch = dict[str, object]

#: Short names of the priors for the table.
PRIOR_LABELS: tuple[str, ...] = ("HD", "SD", "Sat", "SDr")
CHECKPOINT_FORMAT = "priorkit-umpe-example/2"


# ------------------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class TrainConfig:
    """Settings of the example (every one is a command-line flag; saved beside each checkpoint)."""

    channels: int = 64
    bev_downsample: int = 2
    steps: int = 800
    batch_size: int = 4
    lr_prior: float = 1e-3
    lr_host: float = 5e-4
    stage1_fraction: float = 0.5
    stage2_lr_scale: float = 0.2
    stage1_alpha: float = 0.2
    stage2_alpha: float = 0.6
    warmup_steps: int = 20
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    seed: int = 0
    source_dropout_p: float = 0.3
    hd_perturb: str = "auto"
    hd_sigma_m: float = 1.0
    hd_sigma_rad: float = 0.02
    hd_dropout: float = 0.1
    hd_seed: int = 0
    line_width_m: float = 0.9
    seg_weight: float = 1.0
    num_queries: int = 30
    num_points: int = 20
    decoder_layers: int = 2
    proposals: str = "learned"
    log_every: int = 20
    max_polylines: int = 128
    raster_output_stride: int = 16
    encoder_layers: int = 2

    def __post_init__(self) -> None:
        if self.proposals not in ("dense", "learned"):
            raise ValueError(f"proposals must be dense or learned, got {self.proposals!r}")
        if self.hd_perturb not in ("auto", "on", "off"):
            raise ValueError(f"hd_perturb must be auto, on or off, got {self.hd_perturb!r}")
        if not 0 < self.stage1_fraction <= 1:
            raise ValueError(f"stage1_fraction must be in (0, 1], got {self.stage1_fraction}")

    def hd_perturbation(self) -> HdPerturbation:
        """The shards' perturbation definition with this example's settings."""
        return HdPerturbation(sigma_x_m=self.hd_sigma_m, sigma_y_m=self.hd_sigma_m,
                              sigma_theta_rad=self.hd_sigma_rad, dropout=self.hd_dropout, seed=self.hd_seed)


# ------------------------------------------------------------------------------------------------ data
def make_dataset(shard_dir: str | Path, max_polylines: int = 128, gt_points: int = 20):  # -> PriorDataset
    """A PriorDataset over the shards in ``shard_dir`` with all four priors, decoded images, and the ground
    truth resampled to ``gt_points`` points."""
    try:
        from priorkit.torch import PriorDataset
    except ImportError as exc:  # the dataset module is part of priorkit's torch extra
        raise SystemExit(f"priorkit.torch.PriorDataset is not available ({exc}); "
                         "install priorkit with the torch extra") from exc
    return PriorDataset(shard_dir, priors=PRIOR_ORDER, max_polylines=max_polylines, decode_images=True,
                        gt_points=gt_points)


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
                            max_polylines: int = 64, gt_points: int = 20) -> Batch:
    """One fixed, seeded batch of real frames from the shards (used by the overfit test)."""
    from priorkit.torch import collate_priors

    dataset = make_dataset(shard_dir, max_polylines=max_polylines, gt_points=gt_points)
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
    batch["timestamp_ns"] = torch.arange(b, dtype=torch.int64) * 100_000_000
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


# ----------------------------------------------------------------------------------- HD perturbation
def shards_hd_perturbation(shard_dir: str | Path) -> dict[str, object] | None:
    """The HD perturbation the shards were extracted with (their metadata's ``sources.hd.perturbation``),
    None when their HD prior is not perturbed."""
    import pyarrow.parquet as pq

    from priorkit.eval.io import parquet_shards

    _, paths = parquet_shards(shard_dir)
    raw = pq.read_schema(paths[0]).metadata or {}
    meta = json.loads(raw.get(b"priorkit", b"{}"))
    hd = (meta.get("sources") or {}).get("hd") or {}
    return hd.get("perturbation")


def resolve_hd_perturbation(cfg: TrainConfig, shard_dir: str | Path | None) -> HdPerturbation | None:
    """What the example applies on the fly: ``on`` -> the settings; ``off`` -> None; ``auto`` -> the settings
    unless the shards' HD prior is perturbed already (or there are no shards to ask)."""
    if cfg.hd_perturb == "off":
        return None
    if cfg.hd_perturb == "auto" and (shard_dir is None or shards_hd_perturbation(shard_dir) is not None):
        return None
    return cfg.hd_perturbation()


def hd_offset(perturb: HdPerturbation, log_id: str, frame_index: int) -> tuple[np.random.Generator, np.ndarray]:
    """The shards' draw for one frame: (its generator, offset (dx m, dy m, dtheta rad)).

    The one definition the shards use (``priorkit.priors.hd_vector``: ``perturbation_rng`` then
    ``perturbation_offset``); the generator then draws the polyline dropout.
    """
    rng = perturbation_rng(perturb.seed, log_id, frame_index)
    return rng, np.asarray(perturbation_offset(rng, perturb))


def perturb_hd(batch: Batch, perturb: HdPerturbation | None) -> Batch:
    """A copy of ``batch`` whose HD polylines are perturbed as the shards would be (:func:`hd_offset`): per
    frame ``p' = R(dtheta) p + (dx, dy)`` in the ego frame, then each real polyline dropped with probability
    ``perturb.dropout``. Unlike the shards, the motion is applied after clipping (the window's edge moves
    with the prior) and the dropout draws one number per polyline of the unperturbed clip."""
    if perturb is None or not isinstance(batch.get("hd_points"), Tensor):
        return batch
    pts: Tensor = batch["hd_points"]  # type: ignore[assignment]
    mask: Tensor = batch["hd_mask"]  # type: ignore[assignment]
    b, n = mask.shape
    logs = list(batch["log_id"])  # type: ignore[arg-type]
    frames = [int(f) for f in batch["frame_index"]]  # type: ignore[union-attr]
    offsets = np.zeros((b, 3))
    keep = np.ones((b, n), bool)
    real = mask.cpu().numpy()
    for i in range(b):
        rng, offsets[i] = hd_offset(perturb, logs[i], frames[i])
        if perturb.dropout > 0 and real[i].any():
            draws = rng.random(int(real[i].sum()))
            keep[i, np.nonzero(real[i])[0]] = draws >= perturb.dropout
    off = torch.as_tensor(offsets, dtype=pts.dtype)
    c, s = torch.cos(off[:, 2]), torch.sin(off[:, 2])
    r = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    moved = torch.einsum("bij,bnpj->bnpi", r, pts) + off[:, None, None, :2]
    return dict(batch, hd_points=moved, hd_mask=mask & torch.from_numpy(keep))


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
class MapperOutput:
    """Dense logits [B, 3, H, W], the vector head's output, UMPE's auxiliary loss (scalar)."""

    seg_logits: Tensor
    elements: MapElementOutput
    aux_loss: Tensor


class PriorOnlyMapper(nn.Module):
    """Learned BEV queries (no cameras) -> UMPE -> a MapTR-style vector head and a dense auxiliary head."""

    def __init__(self, config: UMPEConfig, train_cfg: TrainConfig | None = None) -> None:
        super().__init__()
        t = train_cfg or TrainConfig(channels=config.channels)
        g, c = config.grid, config.channels
        self.config = config
        self.queries = nn.Parameter(torch.randn(1, c, g.height, g.width) * 0.02)
        self.umpe = UMPE(config)
        self.seg_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.GELU(), nn.Conv2d(c, len(MAP_CLASSES), 1))
        heads = 4 if c % 4 == 0 else 1
        self.map_head = MapElementHead(c, g, num_queries=t.num_queries, num_points=t.num_points,
                                       num_classes=len(MAP_CLASSES), layers=t.decoder_layers, heads=heads)
        self.proposals = t.proposals

    def forward(self, batch: Mapping[str, object]) -> MapperOutput:
        """batch -> :class:`MapperOutput`."""
        g, c = self.config.grid, self.config.channels
        b = batch["present"].shape[0]  # type: ignore[union-attr]
        x = self.queries.expand(b, -1, -1, -1).flatten(2).transpose(1, 2)
        out = self.umpe(x, batch)  # type: ignore[arg-type]
        feats = out.x.transpose(1, 2).reshape(b, c, g.height, g.width)
        seg = self.seg_head(feats)
        proposals = None
        if self.proposals == "dense":  # two-stage: instances start at the dense head's peaks
            proposals = dense_proposals(seg.amax(1), self.map_head.num_queries)
        return MapperOutput(seg_logits=seg, elements=self.map_head(out.x, proposals), aux_loss=out.aux_loss)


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


def param_groups(model: PriorOnlyMapper, cfg: TrainConfig) -> list[dict[str, object]]:
    """The paper's two parameter groups: ``prior`` (UMPE: vector and raster branches) at ``lr_prior``, and
    ``host`` (the BEV queries standing in for the BEV encoder, the map decoder and the dense head) at the
    lower ``lr_host``. Each group keeps its base rate in ``base_lr`` for the stage schedule."""
    prior = list(model.umpe.parameters())
    ids = {id(p) for p in prior}
    host = [p for p in model.parameters() if id(p) not in ids]
    return [
        {"name": "prior", "params": prior, "lr": cfg.lr_prior, "base_lr": cfg.lr_prior},
        {"name": "host", "params": host, "lr": cfg.lr_host, "base_lr": cfg.lr_host},
    ]


def stage_lr_scale(step: int, stage1_steps: int, cfg: TrainConfig) -> float:
    """Learning-rate multiplier at ``step``: linear warm-up over ``warmup_steps``, 1 in stage 1,
    ``stage2_lr_scale`` in stage 2."""
    warm = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps > 0 else 1.0
    return warm * (1.0 if step < stage1_steps else cfg.stage2_lr_scale)


def seg_loss(logits: Tensor, target: Tensor, valid: Tensor) -> Tensor:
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
    """Accumulates per-class intersection and union of the dense head over frames with ground truth."""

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
    meta = {"train": asdict(train_cfg), "step": step, "format": CHECKPOINT_FORMAT}
    path.with_suffix(path.suffix + ".json").write_text(json.dumps(meta, indent=2))
    return path


def load_checkpoint(path: str | Path) -> tuple[PriorOnlyMapper, TrainConfig, int]:
    """Rebuild the model from the JSON sidecar and load the safetensors weights."""
    from safetensors.torch import load_file

    path = Path(path)
    meta = json.loads(path.with_suffix(path.suffix + ".json").read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise SystemExit(f"{path}: checkpoint format {meta.get('format')!r}, this example reads {CHECKPOINT_FORMAT}")
    train_cfg = TrainConfig(**meta["train"])
    model = PriorOnlyMapper(umpe_config_for(train_cfg), train_cfg)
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
    hd_perturbation: HdPerturbation | None


def default_source_dropout(p: float, seed: int) -> Callable[[Batch], Batch] | None:
    """``priorkit.torch.SourceDropout(p, seed)`` (None when p == 0)."""
    if p <= 0:
        return None
    from priorkit.torch import SourceDropout

    return SourceDropout(p=p, seed=seed)


def training_loss(model: PriorOnlyMapper, batch: Batch, cfg: TrainConfig) -> tuple[Tensor, MapperOutput, Tensor]:
    """(loss, model output, dense target) for one prepared batch: vector head (Hungarian) + seg_weight x
    dense head + UMPE's SE(2) regularisers."""
    target = render_gt_raster(batch, model.config.grid, cfg.line_width_m)
    valid = batch["gt_present"].bool()  # type: ignore[union-attr]
    out = model(batch)
    vec = map_element_loss(model.map_head, out.elements, batch["gt_points"], batch["gt_class"],  # type: ignore[arg-type]
                           batch["gt_mask"], valid)  # type: ignore[arg-type]
    loss = vec + cfg.seg_weight * seg_loss(out.seg_logits, target, valid) + out.aux_loss
    return loss, out, target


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
    """Train the example model with the paper's two-stage curriculum.

    Args:
        shard_dir: priorkit shards (a directory or manifest); ignored for data when ``batches`` is given
            (still asked whether its HD prior is perturbed, when not None).
        steps: optimisation steps (stage 1: ``stage1_fraction`` of them).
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
    perturb = resolve_hd_perturbation(cfg, shard_dir)
    if batches is None:
        if shard_dir is None:
            raise ValueError("give shard_dir or batches")
        dataset = make_dataset(shard_dir, cfg.max_polylines, cfg.num_points)
        train_idx, _ = split_indices(dataset)
        batches = make_loader(dataset, train_idx, cfg.batch_size, shuffle=True, seed=cfg.seed)
    dropout = default_source_dropout(cfg.source_dropout_p, cfg.seed) if source_dropout == "default" else source_dropout
    model = PriorOnlyMapper(umpe_config_for(cfg), cfg)
    opt = torch.optim.AdamW(param_groups(model, cfg), weight_decay=cfg.weight_decay)
    stage1 = max(1, int(round(steps * cfg.stage1_fraction)))
    stage2 = max(0, steps - stage1)
    losses: list[float] = []
    frames_with_gt = 0
    meter = IoUMeter()
    start = time.perf_counter()
    model.train()
    log(f"HD perturbation on the fly: {perturb if perturb else 'none'}; stage 1: {stage1} steps, "
        f"stage 2: {stage2} steps")
    for step, batch in zip(range(steps), cycle(batches)):
        alpha = alpha_schedule(step, stage1, stage2, cfg.stage1_alpha, cfg.stage2_alpha)
        model.umpe.set_alpha(alpha)
        scale = stage_lr_scale(step, stage1, cfg)
        for group in opt.param_groups:
            group["lr"] = group["base_lr"] * scale
        batch = perturb_hd(batch, perturb)
        if dropout is not None:
            batch = dropout(batch)  # type: ignore[operator]
        batch = downsample_rasters(batch, cfg.bev_downsample)
        valid = batch["gt_present"].bool()  # type: ignore[union-attr]
        frames_with_gt += int(valid.sum())
        loss, out, target = training_loss(model, batch, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        losses.append(float(loss.detach()))
        meter.update(out.seg_logits.detach(), target, valid)
        if cfg.log_every and (step % cfg.log_every == 0 or step == steps - 1):
            ious = meter.iou()
            log(f"step {step:5d}  loss {losses[-1]:.4f}  alpha {alpha:.2f}  lr x{scale:.2f}  dense IoU "
                + "  ".join(f"{k} {v:.3f}" for k, v in ious.items()))
            meter = IoUMeter()
    if frames_with_gt == 0:
        log("warning: no training frame had ground truth (gt_present); only the SE(2) regulariser was "
            "trained. Extract the shards with the [hd] section configured.")
    train_iou = meter.iou()
    ckpt = save_checkpoint(Path(out_dir) / "umpe.safetensors", model, cfg, steps) if out_dir else None
    return TrainResult(model=model, losses=losses, train_iou=train_iou, checkpoint=ckpt,
                       seconds=time.perf_counter() - start, hd_perturbation=perturb)


# -------------------------------------------------------------------------------------------- eval
def all_subsets() -> list[tuple[bool, bool, bool, bool]]:
    """The 16 subsets of (hd, sd, satellite, sd_raster), the empty set first, growing."""
    subsets = list(itertools.product((False, True), repeat=4))
    return sorted(subsets, key=lambda s: (sum(s), [not v for v in s]))


@torch.no_grad()
def predict_subsets(
    model: PriorOnlyMapper,
    batches: Iterable[Batch],
    train_cfg: TrainConfig,
    subsets: Sequence[Sequence[bool]] | None = None,
    hd_perturbation: HdPerturbation | None = None,
) -> tuple[list[dict[str, object]], dict[tuple[bool, ...], IoUMeter], dict[str, int]]:
    """Run the one trained model with each subset of priors present (no retraining).

    Returns (rows, meters, prior_frames): the prediction rows in the ``priorkit eval`` format (one per frame
    and subset: ``log_id``, ``timestamp_ns``, ``pred_points`` (m), ``pred_class``, ``pred_score``,
    ``subset``), the dense head's IoU per subset, and the frames in which each prior is present in the
    data (before any subset is applied). A subset whose effective presence equals one already run for the batch (a prior absent
    in every frame) reuses that output: eval mode is deterministic, so this is exact.
    """
    from priorkit.eval import subset_key

    model.eval()
    subsets = [tuple(bool(v) for v in s) for s in (subsets or all_subsets())]
    meters = {s: IoUMeter() for s in subsets}
    rows: list[dict[str, object]] = []
    present_frames = np.zeros(len(PRIOR_ORDER), np.int64)
    for batch in batches:
        present_frames += batch["present"].numpy().sum(0)  # type: ignore[union-attr]
        batch = perturb_hd(batch, hd_perturbation)
        batch = downsample_rasters(batch, train_cfg.bev_downsample)
        target = render_gt_raster(batch, model.config.grid, train_cfg.line_width_m)
        valid = batch["gt_present"].bool()  # type: ignore[union-attr]
        done: dict[bytes, MapperOutput] = {}
        logs = list(batch["log_id"])  # type: ignore[arg-type]
        stamps = [int(t) for t in batch["timestamp_ns"]]  # type: ignore[union-attr]
        for s in subsets:
            masked = mask_priors(batch, s)
            key = masked["present"].numpy().tobytes()  # type: ignore[union-attr]
            if key not in done:
                done[key] = model(masked)
            out = done[key]
            meters[s].update(out.seg_logits, target, valid)
            for i, (pts, cls, score) in enumerate(model.map_head.decode(out.elements)):
                rows.append({"log_id": logs[i], "timestamp_ns": stamps[i], "pred_points": list(pts),
                             "pred_class": cls.tolist(), "pred_score": score.tolist(), "subset": subset_key(s)})
    return rows, meters, {name: int(n) for name, n in zip(PRIOR_ORDER, present_frames)}


def evaluate_subsets(
    model: PriorOnlyMapper,
    batches: Iterable[Batch],
    train_cfg: TrainConfig,
    shard_dir: str | Path,
    out_path: str | Path,
    subsets: Sequence[Sequence[bool]] | None = None,
    hd_perturbation: HdPerturbation | None = None,
) -> dict[str, object]:
    """Predict every subset, write ``out_path`` (the ``priorkit eval`` format) and score it against the
    shards' ground truth of the predicted frames; returns :func:`priorkit.eval.evaluate_files`'s dict, with
    the dense head's IoU per subset under ``"dense_iou"``."""
    from priorkit.eval import evaluate_files, subset_key, write_predictions

    rows, meters, prior_frames = predict_subsets(model, batches, train_cfg, subsets, hd_perturbation)
    path = write_predictions(out_path, rows)
    frames = {(str(r["log_id"]), int(r["timestamp_ns"])) for r in rows}  # type: ignore[arg-type]
    result = evaluate_files(path, shard_dir, by_subset=True, frames=frames)
    result["dense_iou"] = {subset_key(s): m.iou() for s, m in meters.items()}
    result["prior_frames"] = prior_frames
    return result


# --------------------------------------------------------------------------------------------- CLI
def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def build_parser() -> argparse.ArgumentParser:
    """Every :class:`TrainConfig` field as a flag (``--lr-prior``, ``--stage2-alpha``, ...)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("shards", help="directory (or manifest) of priorkit shards")
    parser.add_argument("--out", default="runs/umpe", help="checkpoint and predictions directory")
    parser.add_argument("--eval-only", metavar="CKPT", help="skip training, evaluate this checkpoint")
    parser.add_argument("--max-val-frames", type=int, default=0,
                        help="score at most this many val frames, evenly spaced (0: all)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        value = getattr(defaults, f.name)
        kind = type(value)
        choices = {"hd_perturb": ("auto", "on", "off"), "proposals": ("dense", "learned")}.get(f.name)
        parser.add_argument(_flag(f.name), type=kind, default=value, choices=choices, dest=f.name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    out_dir = Path(args.out)
    if args.eval_only:
        model, cfg, step = load_checkpoint(args.eval_only)
        print(f"loaded {args.eval_only} (step {step})")
        perturb = resolve_hd_perturbation(cfg, args.shards)
    else:
        cfg = TrainConfig(**{f.name: getattr(args, f.name) for f in fields(TrainConfig)})
        result = train(args.shards, cfg.steps, cfg.channels, train_cfg=cfg, out_dir=out_dir)
        print(f"trained {cfg.steps} steps in {result.seconds:.0f} s; checkpoint {result.checkpoint}")
        model, cfg, _ = load_checkpoint(result.checkpoint)  # type: ignore[arg-type]  # round trip
        perturb = result.hd_perturbation
    dataset = make_dataset(args.shards, cfg.max_polylines, cfg.num_points)
    _, val_idx = split_indices(dataset)
    if args.max_val_frames and len(val_idx) > args.max_val_frames:
        picks = np.linspace(0, len(val_idx) - 1, args.max_val_frames).round().astype(int)
        val_idx = [val_idx[i] for i in sorted(set(picks.tolist()))]
    loader = make_loader(dataset, val_idx, cfg.batch_size, shuffle=False, seed=cfg.seed)
    start = time.perf_counter()
    res = evaluate_subsets(model, loader, cfg, args.shards, out_dir / "predictions.parquet", hd_perturbation=perturb)
    from priorkit.eval import format_subset_table

    print(f"\nEffect of combining four map priors (AP %, mean over 0.5 / 1.0 / 1.5 m; {len(val_idx)} val frames, "
          f"one model, {time.perf_counter() - start:.0f} s to predict and score):")
    print(format_subset_table(res))
    counts = res["prior_frames"]  # type: ignore[index]
    for label, name in zip(PRIOR_LABELS, PRIOR_ORDER):
        if counts[name] == 0:  # type: ignore[index]
            print(f"note: {label} is absent in every val frame: the rows with {label} equal those without")
    print(f"predictions: {out_dir / 'predictions.parquet'} (`priorkit eval` format)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
