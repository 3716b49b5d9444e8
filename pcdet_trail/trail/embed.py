"""How the TraIL enters P* = F ⊕ TraIL (`MODEL.TRAIL.DESCRIPTOR.EMBED`), a choice the paper leaves open.

The raw TraIL entries are distances between neighbouring LiDAR points, a few centimetres to a few decimetres, and
proposals differ in them by less still, while the backbone features F beside them are O(1) over 64-256 channels.
Pre-training with the raw rows concatenated ignores them even when they alone identify every proposal across the
views (BENCHMARKS.md, pretext screen: `paper_scene_shared`). So:

* `none`: the rows as they are (the paper's concatenation; the behaviour before this key);
* `bn`: each of the W_t columns standardised over the batch's rows (BatchNorm1d without affine parameters), so
  differences between proposals are O(1) like F's;
* `mlp`: a PointNet-style embedding, Linear(W_t, E) -> BatchNorm1d -> ReLU -> Linear(E, E), E =
  `DESCRIPTOR.EMBED_CHANNELS`; P* then holds E TraIL channels instead of W_t.
"""
from __future__ import annotations

import torch
import torch.nn as nn

EMBED_MODES = ("none", "bn", "mlp")


class TrailEmbed(nn.Module):
    """(..., W_t) TraIL rows -> (..., out_channels), the same module for the neighbour rows and the centre row."""

    def __init__(self, mode: str, width: int, channels: int = 32):
        super().__init__()
        if mode not in EMBED_MODES:
            raise ValueError(f"TrailEmbed: mode must be one of {EMBED_MODES}, got {mode!r}")
        self.mode = mode
        self.out_channels = int(channels) if mode == "mlp" else int(width)
        if mode == "bn":
            self.net = nn.BatchNorm1d(width, affine=False, eps=1e-5, momentum=0.01)
        elif mode == "mlp":
            self.net = nn.Sequential(nn.Linear(width, channels), nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01),
                                     nn.ReLU(), nn.Linear(channels, channels))
        else:
            self.net = nn.Identity()

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        if self.mode == "none":
            return rows
        flat = rows.reshape(-1, rows.shape[-1])  # (R, W_t): every row of the batch, one sample each
        return self.net(flat).reshape(*rows.shape[:-1], self.out_channels)
