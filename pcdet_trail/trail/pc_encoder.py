"""ProposalContrast's proposal encoder: one vector-attention layer with a relative-position term.

The module its released cfgs build (`ProposalEncodingLayerV2` in yinjunbo/ProposalContrast,
`det3d/models/necks/proposal_econding_module.py`, Point-Transformer style), written from its description: with
C the feature width and d = `attn_channels` (ProposalContrast: C / 4),

    q = W_q x_c,  k_j = W_k x_j,  v_j = W_v x_j                      (bias-free C -> d)
    pe_j = MLP_pos(p_c - p_j)                                       (Linear(3, 64), ReLU, Linear(64, d))
    a_j = softmax_j(MLP_attn(q - k_j + pe_j))  per channel           (Linear(d, 4d), ReLU, Linear(4d, d))
    y = x_c + W_o sum_j a_j * (v_j + pe_j)                          (bias-free d -> C)

No heads, no LayerNorm, no FFN. Selected by `MODEL.TRAIL.ENCODER: proposalcontrast` (with
`DESCRIPTOR.ENABLED False` this is ProposalContrast's own pre-training, the baseline TraIL-Det is compared with);
the default `mae` is the TraIL MAE of `mae.py`. Padded neighbours (mask False) get zero weight in every channel;
a proposal without a valid neighbour keeps y = x_c.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn

POS_HIDDEN = 64  # ProposalContrast's position MLP: Linear(3, 64), ReLU, Linear(64, d)


class ProposalContrastEncoder(nn.Module):
    """forward(x_c (N, C), x_n (N, K, C), rel_pos (N, K, 3) = p_c - p_j, mask (N, K) bool | None) -> (N, C)."""

    def __init__(self, channels: int, attn_channels: Optional[int] = None):
        super().__init__()
        if isinstance(channels, bool) or not isinstance(channels, int) or channels < 1:
            raise ValueError(f"channels: expected a positive int, got {channels!r}")
        width = max(1, channels // 4) if attn_channels is None else int(attn_channels)
        if width < 1:
            raise ValueError(f"attn_channels: expected a positive int, got {attn_channels!r}")
        self.channels = channels
        self.query = nn.Linear(channels, width, bias=False)
        self.key = nn.Linear(channels, width, bias=False)
        self.value = nn.Linear(channels, width, bias=False)
        self.pos_mlp = nn.Sequential(nn.Linear(3, POS_HIDDEN), nn.ReLU(inplace=True), nn.Linear(POS_HIDDEN, width))
        self.attn_mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.ReLU(inplace=True),
                                      nn.Linear(4 * width, width))
        self.out_proj = nn.Linear(width, channels, bias=False)

    def forward(self, x_c: torch.Tensor, x_n: torch.Tensor, rel_pos: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        if x_c.ndim != 2 or x_c.shape[1] != self.channels:
            raise ValueError(f"x_c: expected shape (N, {self.channels}), got {tuple(x_c.shape)}")
        if x_n.ndim != 3 or x_n.shape[0] != x_c.shape[0] or x_n.shape[2] != self.channels:
            raise ValueError(f"x_n: expected shape ({x_c.shape[0]}, K, {self.channels}), got {tuple(x_n.shape)}")
        if tuple(rel_pos.shape) != (*x_n.shape[:2], 3):
            raise ValueError(f"rel_pos: expected shape {(*x_n.shape[:2], 3)}, got {tuple(rel_pos.shape)}")
        if mask is not None:
            mask = mask.to(torch.bool)
            x_n = x_n.masked_fill(~mask[..., None], 0.0)  # padding never enters the arithmetic
            rel_pos = rel_pos.masked_fill(~mask[..., None], 0.0)
        pe = self.pos_mlp(rel_pos)  # (N, K, d)
        logits = self.attn_mlp(self.query(x_c)[:, None, :] - self.key(x_n) + pe)  # (N, K, d)
        if mask is not None:
            logits = logits.masked_fill(~mask[..., None], float("-inf"))
            has_any = mask.any(dim=1)[:, None, None]  # (N, 1, 1)
            logits = logits.masked_fill(~has_any, 0.0)
            weights = torch.softmax(logits, dim=1) * has_any.to(logits.dtype)
        else:
            weights = torch.softmax(logits, dim=1)  # over the K neighbours, per channel
        aggregated = (weights * (self.value(x_n) + pe)).sum(dim=1)  # (N, d)
        return x_c + self.out_proj(aggregated)
