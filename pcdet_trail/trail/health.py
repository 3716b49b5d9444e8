"""Pre-training health: the numbers that tell a learning contrastive pretext from a collapsing or trivial one.

Logged every step by `TrailPretrain` (console line, TensorBoard / `scalars.jsonl`, hence the loss-curve PNG):

* `health_emb_std`: per-dimension std of the L2-normalised instance embedding z (N, E), averaged over the E
  dimensions and multiplied by √E, so 1.0 is an embedding spread evenly over the sphere and 0 a collapsed one
  (every proposal mapped to the same point; the measure of SimSiam, Chen & He 2021, §4.1);
* `health_rank`: effective rank of the backbone features at the proposal centres (N, C), exp of the entropy of
  the normalised singular values (Roy & Vetterli 2007): how many directions the features really use;
* `health_proto_entropy`: entropy of the prototype usage (arg-max prototype per proposal) over log P: 1.0 when
  every prototype is used equally often, 0 when one prototype takes every proposal;
* `health_on_plane`: share of the centres on the RANSAC road plane (ground makes a poor proposal: flat discs look
  alike, so a pretext made of them teaches little);
* `ipd_acc` (from `DSLoss`): % of rows whose positive beats the hardest negative.

`CollapseMonitor` turns the first two into a warning line when they fall below documented floors
(`EMB_STD_FLOOR`, `RANK_FLOOR`) for `patience` steps in a row.
"""
from __future__ import annotations

import logging
import math
from typing import Dict, Optional

import torch

EMB_STD_FLOOR = 0.1  # health_emb_std below this: the embedding has (nearly) collapsed to a point
RANK_FLOOR = 2.0  # health_rank below this: the centre features live on a line


def embedding_std(z: torch.Tensor) -> float:
    """z (N, E) -> mean over dimensions of the std over rows of z / ||z||, times √E (1 ≈ spread, 0 = collapsed)."""
    if z.shape[0] < 2:
        return float("nan")
    unit = torch.nn.functional.normalize(z.detach().float(), dim=1)
    return float(unit.std(dim=0).mean() * math.sqrt(z.shape[1]))


def effective_rank(x: torch.Tensor) -> float:
    """x (N, C) -> exp(H(p)) with p the singular values of the centred x over their sum (1 .. min(N, C))."""
    if x.shape[0] < 2:
        return float("nan")
    centred = x.detach().float() - x.detach().float().mean(dim=0, keepdim=True)
    singular = torch.linalg.svdvals(centred)
    total = singular.sum()
    if total <= 0:
        return 0.0
    p = singular / total
    p = p[p > 0]
    return float(torch.exp(-(p * p.log()).sum()))


def prototype_entropy(scores: torch.Tensor) -> float:
    """scores (N, P) prototype scores -> entropy of the arg-max histogram / log P (1 = uniform usage)."""
    num_prototypes = scores.shape[1]
    if num_prototypes < 2 or scores.shape[0] == 0:
        return float("nan")
    counts = torch.bincount(scores.detach().argmax(dim=1), minlength=num_prototypes).float()
    p = counts / counts.sum()
    p = p[p > 0]
    return float(-(p * p.log()).sum() / math.log(num_prototypes))


def health_scalars(z: torch.Tensor, scores: torch.Tensor, centre_features: torch.Tensor,
                   on_plane: Optional[torch.Tensor] = None) -> Dict[str, float]:
    """The `health_*` scalars of one step (see the module docstring); z (N, E), scores (N, P), centre_features
    (N, C), on_plane (N,) 0/1 or None (then not logged)."""
    out = {"health_emb_std": embedding_std(z), "health_rank": effective_rank(centre_features),
           "health_proto_entropy": prototype_entropy(scores)}
    if on_plane is not None and on_plane.numel():
        out["health_on_plane"] = float(on_plane.float().mean())
    return out


class CollapseMonitor:
    """Warns (one log line) when `health_emb_std` < EMB_STD_FLOOR or `health_rank` < RANK_FLOOR has held for
    `patience` consecutive steps, then again every `repeat` steps while it lasts."""

    def __init__(self, patience: int = 20, repeat: int = 200, logger: Optional[logging.Logger] = None):
        self.patience, self.repeat = int(patience), int(repeat)
        self.logger = logger or logging.getLogger("pcdet_trail")
        self.bad_steps = 0
        self.warnings = 0

    def update(self, scalars: Dict[str, float]) -> Optional[str]:
        """Feed one step's scalars; returns the warning text when one is logged, else None."""
        reasons = []
        if scalars.get("health_emb_std", 1.0) < EMB_STD_FLOOR:
            reasons.append(f"instance-embedding std {scalars['health_emb_std']:.3f} (x sqrt(E)) < {EMB_STD_FLOOR}")
        if scalars.get("health_rank", RANK_FLOOR) < RANK_FLOOR:
            reasons.append(f"effective rank of the centre features {scalars['health_rank']:.2f} < {RANK_FLOOR}")
        self.bad_steps = self.bad_steps + 1 if reasons else 0
        due = self.bad_steps == self.patience or (self.bad_steps > self.patience
                                                  and (self.bad_steps - self.patience) % self.repeat == 0)
        if not due:
            return None
        message = (f"TraIL-Det pre-training is collapsing ({self.bad_steps} steps in a row): " + "; ".join(reasons)
                   + " — check the LR, the view augmentation and TEMPERATURE (docs/trail_method.md, 'Health')")
        self.logger.warning(message)
        self.warnings += 1
        return message
