"""A small MapTR-style vector decoder for map elements (not part of UMPE: the training example's head).

Hierarchical queries as in MapTR: ``num_queries`` instance queries x ``num_points`` point queries, the
query of point j of instance i being ``e_inst[i] + e_pt[j]``. Each decoder layer runs self-attention over
all Nq·Np queries, a single-level deformable attention into the BEV features (per head, ``sampling_points``
bilinear samples around the query's reference point, at learned offsets with learned weights; MapTR's
``MSDeformableAttention`` on one level), and a feed-forward block; then every point query refines its
reference point (in inverse-sigmoid space, as Deformable DETR does; detached between layers). The class of
an instance comes from the mean of its point queries, with one extra "no element" class (DETR). Where the
instances start is learned (MapTR) or, two-stage as in Deformable DETR, given per frame as proposals (the
example takes the peaks of its dense head, :func:`dense_proposals`): then each instance's points start on
a short learned line through its proposal, whose BEV feature joins the instance's queries.

Points are predicted as (u, v) in [0, 1]^2 over the BEV grid (u along columns, v along rows, 0 and 1 the
grid's outer edges) and returned in metres in the grid's metric frame (the ego frame on the priorkit
canvas).

Training (:func:`map_element_loss`): per frame, Hungarian matching (``scipy.optimize.linear_sum_assignment``)
of queries to ground-truth elements on ``w_cls · (-p(class)) + w_pts · L1``, where the point cost is the
smallest mean L1 over the element's equivalent point orders (both directions of a polyline; for a closed
ring also every starting vertex: MapTR's permutation-equivalent modelling), then cross-entropy over all
queries (the "no element" class weighted ``eos_weight``) and the L1 of the matched points in their best
order, averaged over the decoder layers (deep supervision).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .config import BevGrid


def _inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


def _sine_features(uv: Tensor, num_frequencies: int = 8) -> Tensor:
    """uv [..., 2] in [0, 1] -> [..., 4K] sin / cos features at wavelengths 2 ... 2 / 2^(K-1) grid widths."""
    freqs = math.pi * (2.0 ** torch.arange(num_frequencies, device=uv.device, dtype=uv.dtype))
    a = uv[..., :, None] * freqs  # [..., 2, K]
    return torch.cat([a.sin(), a.cos()], -1).flatten(-2)


class DeformableSampling(nn.Module):
    """Single-level deformable attention: per head, ``points`` bilinear samples of the value map around a
    reference point, at offsets (in cells) and with softmax weights predicted from the query."""

    def __init__(self, channels: int, heads: int, points: int) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels ({channels}) must be a multiple of heads ({heads})")
        self.heads, self.points = heads, points
        self.offsets = nn.Linear(channels, heads * points * 2)
        self.weights = nn.Linear(channels, heads * points)
        self.value = nn.Linear(channels, channels)
        self.out = nn.Linear(channels, channels)
        nn.init.zeros_(self.offsets.weight)
        angles = torch.arange(heads, dtype=torch.float32) * (2 * math.pi / heads)
        ring = torch.stack([angles.cos(), angles.sin()], -1)[:, None, :]  # [heads, 1, 2]
        ring = ring * torch.arange(1, points + 1, dtype=torch.float32)[None, :, None]  # radius 1..points cells
        with torch.no_grad():
            self.offsets.bias.copy_(ring.flatten())
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, query: Tensor, reference: Tensor, value_map: Tensor) -> Tensor:
        """query [B, L, C], reference [B, L, 2] (u, v) in [0, 1], value_map [B, C, H, W] -> [B, L, C]."""
        b, l, c = query.shape
        h, w = value_map.shape[-2:]
        nh, m = self.heads, self.points
        value = self.value(value_map.flatten(2).transpose(1, 2))  # [B, HW, C]
        value = value.transpose(1, 2).reshape(b * nh, c // nh, h, w)
        scale = query.new_tensor([1.0 / w, 1.0 / h])
        loc = reference[:, :, None, None, :] + self.offsets(query).view(b, l, nh, m, 2) * scale  # [B,L,nh,m,2]
        grid = (2 * loc - 1).permute(0, 2, 1, 3, 4).reshape(b * nh, l, m, 2)
        sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        weights = torch.softmax(self.weights(query).view(b, l, nh, m), -1)  # [B,L,nh,m]
        weights = weights.permute(0, 2, 1, 3).reshape(b * nh, 1, l, m)
        out = (sampled * weights).sum(-1)  # [B*nh, d, L]
        return self.out(out.view(b, c, l).transpose(1, 2))


class DecoderLayer(nn.Module):
    """Self-attention over all point queries, deformable sampling of the BEV, feed-forward (post-norm)."""

    def __init__(self, channels: int, heads: int, points: int, ffn_dim: int) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(channels, heads, batch_first=True)
        self.cross = DeformableSampling(channels, heads, points)
        self.ffn = nn.Sequential(nn.Linear(channels, ffn_dim), nn.GELU(), nn.Linear(ffn_dim, channels))
        self.norms = nn.ModuleList([nn.LayerNorm(channels) for _ in range(3)])

    def forward(self, q: Tensor, pos: Tensor, reference: Tensor, value_map: Tensor) -> Tensor:
        """q, pos [B, L, C]; reference [B, L, 2]; value_map [B, C, H, W] -> [B, L, C]."""
        k = q + pos
        q = self.norms[0](q + self.self_attn(k, k, q, need_weights=False)[0])
        q = self.norms[1](q + self.cross(q + pos, reference, value_map))
        return self.norms[2](q + self.ffn(q))


@dataclass(frozen=True)
class MapElementOutput:
    """The head's predictions, per decoder layer (the last is the answer).

    Attributes:
        points_uv: per layer [B, Nq, Np, 2], (u, v) in [0, 1] over the grid.
        logits: per layer [B, Nq, num_classes + 1], the last class is "no element".
    """

    points_uv: list[Tensor]
    logits: list[Tensor]


class MapElementHead(nn.Module):
    """MapTR-style decoder: BEV tokens [B, H·W, C] -> map elements (see the module doc)."""

    def __init__(self, channels: int, grid: BevGrid, num_queries: int = 30, num_points: int = 20,
                 num_classes: int = 3, layers: int = 2, heads: int = 4, sampling_points: int = 4,
                 ffn_dim: int | None = None) -> None:
        super().__init__()
        self.grid, self.channels = grid, channels
        self.num_queries, self.num_points, self.num_classes = num_queries, num_points, num_classes
        self.instance_embed = nn.Embedding(num_queries, channels)
        self.point_embed = nn.Embedding(num_points, channels)
        self.reference = nn.Linear(channels, 2)
        # With proposals: point j starts at the proposal plus a learned offset (logit space), on a short
        # line at first; the proposal's BEV feature joins the content of its queries.
        line = torch.linspace(-0.3, 0.3, num_points)
        self.point_offsets = nn.Parameter(torch.stack([torch.zeros(num_points), line], -1))
        self.proposal_proj = nn.Linear(channels, channels)
        self.position = nn.Sequential(nn.Linear(4 * 8, channels), nn.GELU(), nn.Linear(channels, channels))
        self.layers = nn.ModuleList(
            [DecoderLayer(channels, heads, sampling_points, ffn_dim or 2 * channels) for _ in range(layers)])
        self.point_heads = nn.ModuleList([nn.Linear(channels, 2) for _ in range(layers)])
        self.class_heads = nn.ModuleList([nn.Linear(channels, num_classes + 1) for _ in range(layers)])
        for head in self.point_heads:
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        # References spread over the grid at start, not saturated at its edges: the query embeddings are
        # N(0, 2) per channel, so logits ~ N(0, 1.5^2) and the sigmoid covers about [0.05, 0.95].
        nn.init.normal_(self.reference.weight, std=1.5 / math.sqrt(2 * channels))
        nn.init.zeros_(self.reference.bias)

    def forward(self, bev: Tensor, proposals_uv: Tensor | None = None) -> MapElementOutput:
        """bev [B, H·W, C] (row-major over ``grid``) -> :class:`MapElementOutput`.

        ``proposals_uv`` [B, Nq, 2] (u, v) in [0, 1], optional: where each instance starts (two-stage, as in
        Deformable DETR: e.g. the peaks of a dense head, :func:`dense_proposals`); without it the starting
        points are learned, the same for every frame (MapTR).
        """
        g = self.grid
        b = bev.shape[0]
        if bev.shape[1:] != (g.num_tokens, self.channels):
            raise ValueError(f"MapElementHead wants [B, {g.num_tokens}, {self.channels}], got {tuple(bev.shape)}")
        value_map = bev.transpose(1, 2).reshape(b, self.channels, g.height, g.width)
        nq, np_ = self.num_queries, self.num_points
        q = (self.instance_embed.weight[:, None, :] + self.point_embed.weight[None, :, :]).reshape(1, nq * np_, -1)
        q = q.expand(b, -1, -1)
        if proposals_uv is None:
            ref = torch.sigmoid(self.reference(q))  # [B, L, 2]
        else:
            if proposals_uv.shape != (b, nq, 2):
                raise ValueError(f"proposals_uv must be [{b}, {nq}, 2], got {tuple(proposals_uv.shape)}")
            centre = proposals_uv.detach().clamp(1e-3, 1 - 1e-3)
            ref = torch.sigmoid(_inverse_sigmoid(centre)[:, :, None, :] + self.point_offsets[None, None])
            ref = ref.reshape(b, nq * np_, 2)
            feat = F.grid_sample(value_map, (2 * centre - 1)[:, :, None, :], mode="bilinear",
                                 align_corners=False)[..., 0].transpose(1, 2)  # [B, Nq, C]
            q = q + self.proposal_proj(feat).repeat_interleave(np_, dim=1)
        points, logits = [], []
        for layer, point_head, class_head in zip(self.layers, self.point_heads, self.class_heads):
            q = layer(q, self.position(_sine_features(ref)), ref, value_map)
            new_ref = torch.sigmoid(_inverse_sigmoid(ref) + point_head(q))
            points.append(new_ref.view(b, nq, np_, 2))
            logits.append(class_head(q.view(b, nq, np_, -1).mean(2)))
            ref = new_ref.detach()
        return MapElementOutput(points_uv=points, logits=logits)

    # ------------------------------------------------------------------------------------ geometry
    def uv_to_metric(self, uv: Tensor) -> Tensor:
        """(u, v) in [0, 1] over the grid [..., 2] -> metres in the grid's metric frame [..., 2]."""
        g = self.grid
        h_m, w_m = g.height * g.resolution_m, g.width * g.resolution_m
        row = uv.new_tensor(g.row_axis) * h_m
        col = uv.new_tensor(g.col_axis) * w_m
        return uv.new_tensor(g.center_m) + (uv[..., 1:2] - 0.5) * row + (uv[..., 0:1] - 0.5) * col

    def metric_to_uv(self, xy: Tensor) -> Tensor:
        """Metres in the grid's metric frame [..., 2] -> (u, v) over the grid [..., 2]."""
        g = self.grid
        h_m, w_m = g.height * g.resolution_m, g.width * g.resolution_m
        rel = xy - xy.new_tensor(g.center_m)
        v = rel @ xy.new_tensor(g.row_axis) / h_m + 0.5
        u = rel @ xy.new_tensor(g.col_axis) / w_m + 0.5
        return torch.stack([u, v], -1)

    @torch.no_grad()
    def decode(self, output: MapElementOutput) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per frame: points [Nq, Np, 2] (m), class [Nq] int (argmax over the real classes) and score [Nq]
        (its softmax probability), from the last layer."""
        probs = torch.softmax(output.logits[-1], -1)[..., : self.num_classes]  # [B, Nq, K]
        score, cls = probs.max(-1)
        pts = self.uv_to_metric(output.points_uv[-1])
        return [(pts[i].cpu().numpy(), cls[i].cpu().numpy(), score[i].cpu().numpy()) for i in range(pts.shape[0])]


def dense_proposals(score_map: Tensor, num: int) -> Tensor:
    """The ``num`` highest local maxima (3 x 3) of a score map [B, H, W] as (u, v) cell centres [B, num, 2]
    (detached; a map with fewer peaks fills up with its next best cells)."""
    b, h, w = score_map.shape
    s = score_map.detach()
    peaks = s == F.max_pool2d(s[:, None], 3, stride=1, padding=1)[:, 0]
    ranked = torch.where(peaks, s + 1.0, s).flatten(1)  # peaks first, then the rest by score
    idx = ranked.topk(min(num, h * w), dim=1).indices
    if idx.shape[1] < num:
        idx = torch.cat([idx, idx[:, :1].expand(-1, num - idx.shape[1])], 1)
    rows, cols = idx // w, idx % w
    return torch.stack([(cols.to(s.dtype) + 0.5) / w, (rows.to(s.dtype) + 0.5) / h], -1)


# ------------------------------------------------------------------------------------------ loss
def equivalent_orders(num_points: int) -> tuple[Tensor, Tensor]:
    """Point orders that describe the same element: (open [2, P], closed [2·(P-1), P]) index tensors.

    Open polyline: forward and reversed. Closed ring (first point == last): every starting vertex of the
    P - 1 distinct ones, in both directions, closed again at the end.
    """
    p = num_points
    fwd = torch.arange(p)
    open_orders = torch.stack([fwd, fwd.flip(0)])
    k = p - 1
    rows = []
    for s in range(k):
        ring = (torch.arange(k) + s) % k
        rows.append(torch.cat([ring, ring[:1]]))
        rev = ((s - torch.arange(k)) % k)
        rows.append(torch.cat([rev, rev[:1]]))
    return open_orders, torch.stack(rows)


def _ordered_targets(gt_uv: Tensor, closed: Tensor) -> Tensor:
    """gt_uv [M, P, 2], closed [M] bool -> every equivalent order [M, O, P, 2] (open elements repeat theirs)."""
    m, p, _ = gt_uv.shape
    open_o, closed_o = equivalent_orders(p)
    open_o = open_o.repeat(closed_o.shape[0] // 2, 1)  # same O for both kinds
    idx = torch.where(closed[:, None, None], closed_o.to(gt_uv.device)[None], open_o.to(gt_uv.device)[None])
    return torch.gather(gt_uv[:, None].expand(-1, idx.shape[1], -1, -1), 2,
                        idx[..., None].expand(-1, -1, -1, 2))


def map_element_loss(
    head: MapElementHead,
    output: MapElementOutput,
    gt_points: Tensor,
    gt_class: Tensor,
    gt_mask: Tensor,
    gt_present: Tensor,
    cls_weight: float = 2.0,
    pts_weight: float = 5.0,
    eos_weight: float = 0.1,
) -> Tensor:
    """Hungarian-matched loss of :class:`MapElementOutput` against the ground truth, averaged over layers.

    Args:
        gt_points: [B, M, P, 2] metres (P = the head's ``num_points``), gt_class [B, M] int, gt_mask [B, M]
            bool, gt_present [B] bool (frames without ground truth are left out).
    """
    from scipy.optimize import linear_sum_assignment

    if gt_points.shape[2] != head.num_points:
        raise ValueError(f"ground truth has {gt_points.shape[2]} points per element, the head {head.num_points}")
    b = gt_points.shape[0]
    frames = [i for i in range(b) if bool(gt_present[i])]
    if not frames:
        return sum(o.sum() * 0.0 for o in output.logits)  # type: ignore[return-value]
    weight = torch.ones(head.num_classes + 1, device=gt_points.device)
    weight[-1] = eos_weight
    gt_uv_all = head.metric_to_uv(gt_points.float())
    closed_all = (gt_points[:, :, 0] - gt_points[:, :, -1]).norm(dim=-1) < 1e-3
    total = gt_points.new_zeros(())
    for pts, logits in zip(output.points_uv, output.logits):
        cls_loss = pts.new_zeros(())
        pts_loss = pts.new_zeros(())
        n_gt = 0
        for i in frames:
            keep = gt_mask[i]
            target = torch.full((head.num_queries,), head.num_classes, dtype=torch.long, device=pts.device)
            m = int(keep.sum())
            if m:
                ordered = _ordered_targets(gt_uv_all[i][keep], closed_all[i][keep])  # [M, O, P, 2]
                l1 = (pts[i][:, None, None] - ordered[None]).abs().mean((-1, -2))  # [Nq, M, O]
                best, best_o = l1.min(-1)  # [Nq, M]
                prob = torch.softmax(logits[i], -1)[:, gt_class[i][keep]]  # [Nq, M]
                cost = (pts_weight * best - cls_weight * prob).detach().cpu().numpy()
                rows, cols = linear_sum_assignment(cost)
                rows_t = torch.as_tensor(rows, device=pts.device)
                cols_t = torch.as_tensor(cols, device=pts.device)
                target[rows_t] = gt_class[i][keep][cols_t].long()
                pts_loss = pts_loss + best[rows_t, cols_t].sum()
                n_gt += m
            cls_loss = cls_loss + F.cross_entropy(logits[i], target, weight=weight, reduction="sum") / weight[target].sum()
        total = total + cls_weight * cls_loss / len(frames) + pts_weight * pts_loss / max(n_gt, 1)
    return total / len(output.logits)
