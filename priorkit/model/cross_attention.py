"""Dual cross-attention with confidence bias (paper Sec. 3.2, Eq. 2).

BEV tokens X [B, L, C] (L = H·W) are the queries; each source's polyline tokens are keys and values,
attended *separately* (one softmax per source, so a source with many polylines does not crowd out one with
few):

    Y^src = softmax(Q (K^src)^T / sqrt(d) + log clamp(U^src, eps, 1)) V^src,   Q = X W_Q,
    K^src = T^src W_K^src,   V^src = T^src W_V^src.

W_Q is shared (one set of queries, computed once); W_K and W_V are one pair *per source*: the paper's
vector-encoder ablation table adds 0.1 M parameters going from single to dual attention, which is one more C x C pair of K / V
projections (2 x 65,792 at C = 256) and nothing else (docs/model.md, "Departures"). As in Eq. 2 there is
no output projection: the heads' outputs are concatenated into Y^src [B, L, C].

W_V^src (weight and bias) is initialised to zero, so at initialisation every Y^src is exactly zero and the
vector path adds nothing to the BEV tokens (do-no-harm, like the raster path's zero-initialised W); W_V
still gets a gradient at the first step (the attention weights and the tokens are not zero), the rest of
the vector path from the second on.

The logits get log(clamp(U, eps, 1)) added, broadcast over queries and heads, and padded polylines are
masked out. A frame with no polyline in a source gets exactly zero from it (never a softmax over an
all-masked row, which is NaN).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F


#: The vector sources, each with its own K / V projections.
VECTOR_SOURCES: tuple[str, str] = ("hd", "sd")


class DualCrossAttention(nn.Module):
    """Multi-head cross-attention from BEV queries to each source's polyline tokens, with a confidence bias.

    Parameters: ``q_proj`` (shared), ``k_proj[src]`` and ``v_proj[src]`` per source (``v_proj`` zero at
    initialisation). At C = 256: 3 x 65,792 + 2 x 65,792 = 328,960.
    """

    def __init__(self, channels: int, heads: int, eps: float, sources: tuple[str, ...] = VECTOR_SOURCES) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels ({channels}) must be a multiple of heads ({heads})")
        self.channels = channels
        self.heads = heads
        self.eps = eps
        self.sources = tuple(sources)
        self.q_proj = nn.Linear(channels, channels)
        self.k_proj = nn.ModuleDict({src: nn.Linear(channels, channels) for src in self.sources})
        self.v_proj = nn.ModuleDict({src: nn.Linear(channels, channels) for src in self.sources})
        for layer in self.v_proj.values():
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def project_queries(self, x: Tensor) -> Tensor:
        """Q = X W_Q for BEV tokens x [B, L, C] -> [B, heads, L, d]."""
        b, l, _ = x.shape
        return self.q_proj(x).view(b, l, self.heads, -1).transpose(1, 2)

    def bias(self, confidence: Tensor, mask: Tensor) -> Tensor:
        """Additive logit bias [B, 1, 1, N]: log(clamp(U, eps, 1)) on real polylines, -inf on padding.

        A frame with no real polyline gets a zero bias everywhere (finite); its output is zeroed later."""
        log_u = torch.log(confidence.clamp(self.eps, 1.0))
        has_any = mask.any(1, keepdim=True)
        keep = mask | ~has_any
        neg_inf = torch.full_like(log_u, float("-inf"))
        return torch.where(keep, torch.where(mask, log_u, torch.zeros_like(log_u)), neg_inf)[:, None, None, :]

    def attend(self, queries: Tensor, tokens: Tensor, confidence: Tensor, mask: Tensor, *, source: str,
               return_weights: bool = False) -> tuple[Tensor, Tensor | None]:
        """One source's Y^src.

        Args:
            queries: from :meth:`project_queries`, [B, heads, L, d].
            tokens: polyline tokens T_vec [B, N, C].
            confidence: U [B, N] in (0, 1).
            mask: [B, N] bool, true = real polyline of a present source.
            source: "hd" or "sd": whose K / V projections to use.
            return_weights: also return the attention weights [B, heads, L, N] (for tests; memory heavy).

        Returns:
            Y [B, L, C], exactly zero for frames without a real polyline; and the weights or None.
        """
        b, h, l, d = queries.shape
        n = tokens.shape[1]
        if n == 0:
            zeros = queries.new_zeros(b, l, self.channels)
            return zeros, (queries.new_zeros(b, h, l, 0) if return_weights else None)
        if source not in self.k_proj:
            raise ValueError(f"unknown vector source {source!r}; expected one of {self.sources}")
        k = self.k_proj[source](tokens).view(b, n, h, d).transpose(1, 2)
        v = self.v_proj[source](tokens).view(b, n, h, d).transpose(1, 2)
        bias = self.bias(confidence, mask).to(queries.dtype)
        weights = None
        if return_weights:
            logits = queries @ k.transpose(-1, -2) / math.sqrt(d) + bias
            weights = torch.softmax(logits, dim=-1)
            out = weights @ v
        else:
            out = F.scaled_dot_product_attention(queries, k, v, attn_mask=bias)
        y = out.transpose(1, 2).reshape(b, l, self.channels)
        has_any = mask.any(1)
        if bool(has_any.all()):  # the common case: skip a full-size multiply by ones
            return y, weights
        return y * has_any.to(y.dtype)[:, None, None], weights
