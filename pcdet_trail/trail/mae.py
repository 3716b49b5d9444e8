"""TraIL MAE: the multi-head self-attention encoding of a proposal (TraIL-Det eq. 3-5).

For a proposal with centre feature x_c (C,) and neighbour features x_n (K, C) (backbone features
concatenated with the resized TraIL rows), one encoding layer computes

    Q = delta(x_c),   K = theta(x_n - x_c),   V = gamma(x_n - x_c)          (eq. 3)
    A = softmax_j(Q_h K_h^T / sqrt(D')) V_h,  heads h = 1..H, D' = D / H     (eq. 4)
    x_c <- LN(x_c + W_o A);  x_c <- LN(x_c + FFN(x_c)),  FFN = Linear-ReLU-Linear   (eq. 5)

and `num_layers` such layers are stacked (3 in the paper). Choices where the paper is silent:

* **Which differences feed keys and values.** With `relative_to='input'` (default) every layer projects
  the *input* differences x_n - x_c^(0) with its own theta/gamma and only the query x_c is updated
  layer after layer (the neighbours are never updated, so this is the decoder-style reading);
  `relative_to='layer'` uses x_n - x_c^(l), the current query state, instead.
* **Width.** Q/K/V have D = `attn_channels` channels (default: `channels` rounded up to a multiple of
  `num_heads`, so C* = C + TraIL width need not be divisible), and an output projection W_o maps the
  heads back to C, as in `torch.nn.MultiheadAttention`. The FFN hidden width defaults to 2 C.
* **Masking.** Padded neighbours (mask False) get zero attention weight; a proposal without a valid
  neighbour gets a zero attention output (then the residual keeps x_c), never NaN. Attention is a
  masked softmax, so the output does not depend on the order or the padding of the neighbours.

`num_heads=1` is the paper's "multi-head off" ablation. ProposalContrast's encoder (one vector-attention
layer) lives in `det3d/models/necks/proposal_econding_module.py` of yinjunbo/ProposalContrast; this
module follows the TraIL-Det text instead.
"""
from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn as nn

RELATIVE_MODES = ("input", "layer")


def masked_attention(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                     mask: Optional[torch.Tensor], dropout: nn.Module) -> torch.Tensor:
    """Scaled dot-product attention of one query per proposal over its neighbours.

    query (N, H, D'), key/value (N, H, K, D'), mask (N, K) bool or None -> (N, H, D').
    Masked neighbours get weight 0; rows without any valid neighbour give 0.
    """
    logits = torch.einsum("nhd,nhkd->nhk", query, key) / math.sqrt(query.shape[-1])  # (N, H, K)
    if mask is not None:
        keep = mask[:, None, :]  # (N, 1, K)
        logits = logits.masked_fill(~keep, float("-inf"))
        has_any = mask.any(dim=1)[:, None, None]  # (N, 1, 1)
        logits = logits.masked_fill(~has_any, 0.0)  # no -inf-only rows: softmax stays finite
        weights = torch.softmax(logits, dim=-1) * has_any.to(logits.dtype)
    else:
        weights = torch.softmax(logits, dim=-1)
    weights = dropout(weights)
    return torch.einsum("nhk,nhkd->nhd", weights, value)


class TrailMAELayer(nn.Module):
    """One encoding layer: masked multi-head attention of x_c over (x_n - x_c), add & LN, FFN, add & LN."""

    def __init__(self, channels: int, num_heads: int, attn_channels: int, ffn_channels: int, dropout: float):
        super().__init__()
        self.num_heads = num_heads
        self.query = nn.Linear(channels, attn_channels)  # delta
        self.key = nn.Linear(channels, attn_channels)  # theta
        self.value = nn.Linear(channels, attn_channels)  # gamma
        self.out_proj = nn.Linear(attn_channels, channels)
        self.norm1 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, ffn_channels), nn.ReLU(inplace=True),
                                 nn.Linear(ffn_channels, channels))
        self.norm2 = nn.LayerNorm(channels)
        self.attn_dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, x_c: torch.Tensor, diff: torch.Tensor, mask: Optional[torch.Tensor]) -> torch.Tensor:
        """x_c (N, C), diff = x_n - x_c (N, K, C), mask (N, K) -> updated x_c (N, C)."""
        num, num_nb = diff.shape[:2]
        heads = self.num_heads
        width = self.query.out_features // heads  # D'
        q = self.query(x_c).view(num, heads, width)  # (N, H, D')
        k = self.key(diff).view(num, num_nb, heads, width).transpose(1, 2)  # (N, H, K, D')
        v = self.value(diff).view(num, num_nb, heads, width).transpose(1, 2)  # (N, H, K, D')
        attn = masked_attention(q, k, v, mask, self.attn_dropout).reshape(num, heads * width)  # (N, D)
        x_c = self.norm1(x_c + self.dropout1(self.out_proj(attn)))
        return self.norm2(x_c + self.dropout2(self.ffn(x_c)))


class TrailMAE(nn.Module):
    """Stack of `num_layers` TrailMAELayer: forward(x_c (N, C), x_n (N, K, C), mask (N, K) bool | None) -> (N, C)."""

    def __init__(self, channels: int, num_layers: int = 3, num_heads: int = 4, ffn_channels: Optional[int] = None,
                 dropout: float = 0.0, attn_channels: Optional[int] = None, relative_to: str = "input"):
        super().__init__()
        for name, value in (("channels", channels), ("num_layers", num_layers), ("num_heads", num_heads)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        if relative_to not in RELATIVE_MODES:
            raise ValueError(f"relative_to: expected one of {RELATIVE_MODES}, got {relative_to!r}")
        if not 0.0 <= float(dropout) < 1.0:
            raise ValueError(f"dropout: expected a probability in [0, 1), got {dropout!r}")
        if attn_channels is None:
            attn_channels = num_heads * math.ceil(channels / num_heads)
        if attn_channels % num_heads != 0:
            raise ValueError(f"attn_channels: expected a multiple of num_heads={num_heads}, got {attn_channels}")
        ffn_channels = 2 * channels if ffn_channels is None else int(ffn_channels)
        self.channels = channels
        self.relative_to = relative_to
        self.layers = nn.ModuleList(
            TrailMAELayer(channels, num_heads, attn_channels, ffn_channels, float(dropout)) for _ in range(num_layers))

    def forward(self, x_c: torch.Tensor, x_n: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        if x_c.ndim != 2 or x_c.shape[1] != self.channels:
            raise ValueError(f"x_c: expected shape (N, {self.channels}), got {tuple(x_c.shape)}")
        if x_n.ndim != 3 or x_n.shape[0] != x_c.shape[0] or x_n.shape[2] != self.channels:
            raise ValueError(f"x_n: expected shape ({x_c.shape[0]}, K, {self.channels}), got {tuple(x_n.shape)}")
        if mask is not None:
            if tuple(mask.shape) != tuple(x_n.shape[:2]):
                raise ValueError(f"mask: expected shape {tuple(x_n.shape[:2])}, got {tuple(mask.shape)}")
            mask = mask.to(torch.bool)
        if mask is not None:  # padded neighbours never enter the arithmetic (even NaN padding)
            x_n = x_n.masked_fill(~mask[..., None], 0.0)
        diff = x_n - x_c[:, None, :]  # (N, K, C) asymmetric geometric features of the input
        for layer in self.layers:
            if self.relative_to == "layer":
                diff = x_n - x_c[:, None, :]
            x_c = layer(x_c, diff, mask)
        return x_c
