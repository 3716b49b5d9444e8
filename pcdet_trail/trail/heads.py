"""D&S projection heads of ProposalContrast (yinjunbo/ProposalContrast, `det3d/models/necks/rpn.py::SelfSupNeck`).

From the proposal representations Y (M, C):

* shared: bias-free Linear(C -> hidden), BatchNorm1d(eps 1e-3, momentum 0.01), ReLU -> h
* instance branch: bias-free Linear(hidden -> embed), BatchNorm1d -> z, L2-normalised (IPD embeddings)
* cluster branch: bias-free Linear(hidden -> embed) -> u, L2-normalised
* prototypes: bias-free Linear(embed -> num_prototypes) whose weight rows are L2-renormalised in place
  (no grad) before every forward, so s = W_p u are cosine similarities in [-1, 1] (ICS scores).

BatchNorm statistics in ProposalContrast are taken over the rows of both views together; `forward_views`
does that (concatenate, run, split).
"""
from __future__ import annotations

from typing import Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

_NORM_EPS = 1e-10


class DSHead(nn.Module):
    """forward(y (M, C)) -> (z (M, embed) unit rows, s (M, num_prototypes) cosine scores)."""

    def __init__(self, in_channels: int, hidden: int = 256, embed: int = 128, num_prototypes: int = 128,
                 bn_eps: float = 1e-3, bn_momentum: float = 0.01):
        super().__init__()
        for name, value in (("in_channels", in_channels), ("hidden", hidden), ("embed", embed),
                            ("num_prototypes", num_prototypes)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        self.in_channels = in_channels
        self.shared = nn.Sequential(nn.Linear(in_channels, hidden, bias=False),
                                    nn.BatchNorm1d(hidden, eps=bn_eps, momentum=bn_momentum), nn.ReLU(inplace=True))
        self.instance = nn.Sequential(nn.Linear(hidden, embed, bias=False),
                                      nn.BatchNorm1d(embed, eps=bn_eps, momentum=bn_momentum))
        self.cluster = nn.Linear(hidden, embed, bias=False)
        self.prototypes = nn.Linear(embed, num_prototypes, bias=False)

    @torch.no_grad()
    def normalize_prototypes(self) -> None:
        """L2-renormalise the prototype rows in place (ProposalContrast does it before every forward)."""
        weight = self.prototypes.weight  # (P, embed)
        weight.copy_(F.normalize(weight, dim=1, eps=_NORM_EPS))

    def forward(self, y: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        if y.ndim != 2 or y.shape[1] != self.in_channels:
            raise ValueError(f"y: expected shape (M, {self.in_channels}), got {tuple(y.shape)}")
        self.normalize_prototypes()
        hidden = self.shared(y)  # (M, hidden)
        z = F.normalize(self.instance(hidden), dim=1, eps=_NORM_EPS)  # (M, embed)
        u = F.normalize(self.cluster(hidden), dim=1, eps=_NORM_EPS)  # (M, embed)
        return z, self.prototypes(u)  # (M, embed), (M, P)

    def forward_views(self, y1: torch.Tensor, y2: torch.Tensor
                      ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Both views in one pass (shared BatchNorm statistics): y_v (N, C) -> (z1, z2, s1, s2)."""
        if y1.shape != y2.shape:
            raise ValueError(f"y1, y2: expected the same shape, got {tuple(y1.shape)} and {tuple(y2.shape)}")
        z, s = self.forward(torch.cat([y1, y2], dim=0))
        num = y1.shape[0]
        return z[:num], z[num:], s[:num], s[num:]
