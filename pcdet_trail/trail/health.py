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
(`EMB_STD_FLOOR`, `RANK_FLOOR`, and `RANK_DROP` of the rank's first value) for `patience` steps in a row.

The shortcut measure (every `MODEL.TRAIL.HEALTH.INTERVAL` training steps, `ShortcutMonitor`): the IPD accuracy
again, without gradients, once with view 2's geometry (its TraIL rows, neighbour offsets and masks) permuted over
the proposals and once with its backbone features permuted, logged as `ipd_acc_geometry_permuted` and
`ipd_acc_features_permuted` beside `ipd_acc_chance` (100 / (2N - 1), one positive among 2N - 1 rows). An input
whose permutation leaves the accuracy where it was is an input the pretext does not use. It warns when

* the pretext is solved by one input alone: `ipd_acc` >= SOLVED_ACC and one permuted accuracy within
  USED_MARGIN points of it (e.g. the backbone alone solves it and the TraIL is ignored, BENCHMARKS.md
  diagnostic 6);
* it is still at chance after `WARMUP` steps: `ipd_acc` < CHANCE_FACTOR x chance.

`pretext_health(records, total_steps)` is the after-the-run check of the shipped cfgs (docs/trail_method.md,
"Health"): the descriptor and the backbone each measurably used, the pretext not solved in the first 10 % of the
steps.
"""
from __future__ import annotations

import logging
import math
from typing import Callable, Dict, Iterable, List, Optional

import torch

EMB_STD_FLOOR = 0.1  # health_emb_std below this: the embedding has (nearly) collapsed to a point
RANK_FLOOR = 2.0  # health_rank below this: the centre features live on a line
# health_rank below this share of its first value: the backbone's features have collapsed into a few directions
# (dimensional collapse; the shipped TraIL-Det cfg falls from ~131 to ~25 within 50 steps, and the probe's
# effective rank of its backbone_3d BEV map is 8.5 against ~37 for random and supervised backbones, BENCHMARKS.md)
RANK_DROP = 0.25
SOLVED_ACC = 90.0  # ipd_acc (%) from which the pretext counts as solved
USED_MARGIN = 5.0  # points an input's permutation must cost for the input to count as used
CHANCE_FACTOR = 5.0  # ipd_acc below this many times chance after the warm-up: still at chance
EARLY_FRACTION = 0.1  # the pretext must not be solved within this share of the steps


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
        self.first_rank: Optional[float] = None  # health_rank of the first step: the random backbone's

    def update(self, scalars: Dict[str, float]) -> Optional[str]:
        """Feed one step's scalars; returns the warning text when one is logged, else None."""
        reasons = []
        if scalars.get("health_emb_std", 1.0) < EMB_STD_FLOOR:
            reasons.append(f"instance-embedding std {scalars['health_emb_std']:.3f} (x sqrt(E)) < {EMB_STD_FLOOR}")
        rank = scalars.get("health_rank")
        if rank is not None and rank == rank and self.first_rank is None:
            self.first_rank = float(rank)
        if rank is not None and rank < RANK_FLOOR:
            reasons.append(f"effective rank of the centre features {rank:.2f} < {RANK_FLOOR}")
        elif rank is not None and self.first_rank and rank < RANK_DROP * self.first_rank:
            reasons.append(f"effective rank of the centre features fell to {rank:.1f} from {self.first_rank:.1f} "
                           f"at the start (< {RANK_DROP:.0%}: the features use few directions)")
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


# ----------------------------------------------------------------------------------------------- shortcut
def permute_view2(tensor: torch.Tensor, perms: torch.Tensor) -> torch.Tensor:
    """tensor (B, N, ...) with b = 2 * scene + view: the rows of every view-2 frame reordered by perms (B, N)."""
    out = tensor.clone()
    out[1::2] = torch.stack([tensor[b][perms[b]] for b in range(1, tensor.shape[0], 2)])
    return out


def view2_permutations(batch: int, num: int, seed: int, device: torch.device) -> torch.Tensor:
    """(B, N) long: a seeded random permutation of the proposals per frame (only view 2's are used)."""
    generator = torch.Generator().manual_seed(int(seed))
    return torch.stack([torch.randperm(num, generator=generator) for _ in range(batch)]).to(device)


def shortcut_accuracies(ipd_accuracy: Callable[[Dict[str, torch.Tensor]], float], geometry: Dict[str, torch.Tensor],
                        features: Dict[str, torch.Tensor], perms: torch.Tensor) -> Dict[str, float]:
    """IPD accuracy with view 2's `geometry` tensors, then its `features` tensors, permuted over the proposals.

    geometry / features: name -> tensor (B, N, ...); `ipd_accuracy(inputs)` runs the pretext's encoder and head
    on the union of both dicts (some permuted) and returns its IPD accuracy (%).
    """
    with torch.no_grad():
        geo = {k: permute_view2(v, perms) for k, v in geometry.items()}
        feat = {k: permute_view2(v, perms) for k, v in features.items()}
        return {"ipd_acc_geometry_permuted": float(ipd_accuracy({**geo, **features})),
                "ipd_acc_features_permuted": float(ipd_accuracy({**geometry, **feat}))}


def shortcut_verdict(scalars: Dict[str, float]) -> Optional[str]:
    """'backbone' / 'geometry' when that input alone solves the pretext (the other's permutation costs under
    USED_MARGIN points at ipd_acc >= SOLVED_ACC), else None."""
    acc = scalars.get("ipd_acc")
    if acc is None or acc < SOLVED_ACC:
        return None
    if "ipd_acc_geometry_permuted" in scalars and acc - scalars["ipd_acc_geometry_permuted"] < USED_MARGIN:
        return "backbone"
    if "ipd_acc_features_permuted" in scalars and acc - scalars["ipd_acc_features_permuted"] < USED_MARGIN:
        return "geometry"
    return None


class ShortcutMonitor:
    """Counts training steps; `due()` every `interval` steps; `update(scalars)` logs one warning line when the
    pretext is solved by one input alone, or still at chance after `warmup` steps (module docstring)."""

    def __init__(self, interval: int = 50, warmup: int = 100, logger: Optional[logging.Logger] = None):
        self.interval, self.warmup = int(interval), int(warmup)
        self.logger = logger or logging.getLogger("pcdet_trail")
        self.step = 0
        self.warnings: List[str] = []

    def due(self) -> bool:
        """Advance one training step; True when this step gets the shortcut measure."""
        self.step += 1
        return self.interval > 0 and (self.step == 1 or self.step % self.interval == 0)

    def update(self, scalars: Dict[str, float]) -> Optional[str]:
        message = None
        alone = shortcut_verdict(scalars)
        chance = scalars.get("ipd_acc_chance", 0.0)
        if alone is not None:
            other = "TraIL / geometry" if alone == "backbone" else "backbone features"
            message = (f"TraIL-Det pretext solved by the {alone} alone at step {self.step}: ipd_acc "
                       f"{scalars['ipd_acc']:.1f} %, {scalars.get('ipd_acc_geometry_permuted', float('nan')):.1f} % "
                       f"with view 2's geometry permuted, {scalars.get('ipd_acc_features_permuted', float('nan')):.1f} "
                       f"% with its features permuted: the {other} are not used (docs/trail_method.md, 'Health')")
        elif self.step >= self.warmup and scalars.get("ipd_acc", 100.0) < CHANCE_FACTOR * chance:
            message = (f"TraIL-Det pretext still at chance after {self.step} steps: ipd_acc {scalars['ipd_acc']:.2f} % "
                       f"(chance {chance:.2f} %): the views may be too hard (docs/trail_method.md, 'Health')")
        if message is not None:
            self.logger.warning(message)
            self.warnings.append(message)
        return message


def pretext_health(records: Iterable[Dict[str, float]], total_steps: int) -> Dict[str, object]:
    """The after-the-run health check from the logged scalars (dicts with 'step' and the shortcut measures).

    descriptor_used: over the measures of the last half of the run, ipd_acc exceeds ipd_acc_geometry_permuted by
    >= USED_MARGIN points on average; backbone_used: the same for ipd_acc_features_permuted (a pretext the descriptor
    alone solves teaches the backbone nothing: BENCHMARKS.md, `paper_scene_shared_bn`, probe below a random init);
    not_solved_early: every measure in the first EARLY_FRACTION of the steps has ipd_acc < SOLVED_ACC. Returns the
    three, the numbers behind them, and 'passed' (all three).
    """
    measured = [r for r in records if "ipd_acc_geometry_permuted" in r and "step" in r]
    if not measured:
        raise ValueError("pretext_health: no shortcut measures in the scalars (MODEL.TRAIL.HEALTH.INTERVAL 0?)")
    late = [r for r in measured if r["step"] > total_steps / 2] or measured[-1:]
    early = [r for r in measured if r["step"] <= EARLY_FRACTION * total_steps]
    gap = sum(r["ipd_acc"] - r["ipd_acc_geometry_permuted"] for r in late) / len(late)
    feature_gap = sum(r["ipd_acc"] - r["ipd_acc_features_permuted"] for r in late) / len(late)
    early_max = max((r["ipd_acc"] for r in early), default=float("nan"))
    out = {"descriptor_used": gap >= USED_MARGIN, "backbone_used": feature_gap >= USED_MARGIN, "geometry_gap": gap,
           "features_gap": feature_gap,
           "not_solved_early": not early or early_max < SOLVED_ACC, "early_max_ipd_acc": early_max,
           "final_ipd_acc": late[-1]["ipd_acc"], "measures": len(measured)}
    out["passed"] = bool(out["descriptor_used"] and out["backbone_used"] and out["not_solved_early"])
    return out
