"""Presence-normalised channel-wise gated fusion of two streams (paper Eq. 3-4 and Eq. 6).

Used twice: HD / SD after the dual cross-attention, satellite / SD raster after the micro-alignment.
The two streams [B, L, C] are mean-pooled over tokens, concatenated along channels ([B, 2C]) and mapped by a
small MLP to logits L [B, 2C], split into L_a, L_b [B, C]; the gates are
``softmax([L_a + log(pi_a + eps), L_b + log(pi_b + eps)])`` across the two sources, per channel and per
sample (a batch may mix frames with and without a source).

The softmax alone never zeroes a source: with both absent it gives 0.5 / 0.5, and an absent source keeps a
weight of about eps. So the fused output is also masked hard: ``g_a ⊙ pi_a ⊙ Y_a + g_b ⊙ pi_b ⊙ Y_b``, and
a source that is absent (or present with nothing in it) contributes exactly zero (docs/model.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class GateOutput:
    """Fused stream [B, L, C] and the gates [B, 2, C] (before hard masking)."""

    fused: Tensor
    gates: Tensor


class PresenceGate(nn.Module):
    """Presence-normalised, channel-wise softmax gates over two sources."""

    def __init__(self, channels: int, hidden: int, eps: float) -> None:
        super().__init__()
        self.channels = channels
        self.eps = eps
        self.mlp = nn.Sequential(nn.Linear(2 * channels, hidden), nn.GELU(), nn.Linear(hidden, 2 * channels))

    def forward(self, y_a: Tensor, y_b: Tensor, present: Tensor) -> GateOutput:
        """Gate two streams.

        Args:
            y_a, y_b: [B, L, C]; a stream must already be zero where its source is absent.
            present: pi [B, 2] bool (source a, source b) per sample.
        """
        if y_a.shape != y_b.shape or present.shape != (y_a.shape[0], 2):
            raise ValueError(f"PresenceGate wants two [B,L,C] streams and present [B,2], got "
                             f"{tuple(y_a.shape)}, {tuple(y_b.shape)}, {tuple(present.shape)}")
        b = y_a.shape[0]
        pi = present.to(y_a.dtype)  # [B,2]
        pooled = torch.cat([y_a.mean(1), y_b.mean(1)], dim=-1)  # [B,2C]
        logits = self.mlp(pooled).view(b, 2, self.channels) + torch.log(pi + self.eps)[:, :, None]
        gates = torch.softmax(logits, dim=1)  # [B,2,C]
        hard = gates * pi[:, :, None]
        fused = torch.addcmul(hard[:, None, 1, :] * y_b, hard[:, None, 0, :], y_a)
        return GateOutput(fused=fused, gates=gates)
