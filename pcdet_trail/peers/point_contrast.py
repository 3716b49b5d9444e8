"""PointContrast's pretext: the features of the same point in two views pulled together, the hardest other
point of the other view pushed beyond a margin (the hardest-contrastive loss).

Follows facebookresearch/PointContrast, `pretrain/pointcontrast/lib/ddp_trainer.py`
(`HardestContrastiveLossTrainer.contrastive_hardest_negative_loss`) and `config/defaults.yaml`
(`trainer.pos_thresh 0.1`, `trainer.neg_thresh 1.4`, `num_pos_per_batch 1024`, `num_hn_samples_per_batch 256`,
`net.normalize_feature True`, `model_n_out 32`):

* positives: up to NUM_POS matched pairs drawn without replacement; pos = mean relu(‖f0 − f1‖² − POS_MARGIN)
  (a hinge on the squared distance);
* hard negatives: NUM_NEGATIVES candidates drawn from each view; for each positive, the candidate of the *other*
  view nearest to its anchor in feature space (both directions); a candidate that is the anchor's own match is left
  out afterwards (the release hashes index pairs against its correspondence list); neg = mean relu(NEG_MARGIN − d)²
  per direction, averaged over the two;
* loss = pos + neg, features L2-normalised.

Where this departs from the release, and why:

* **Correspondences from the views, not a radius search.** The release matches points of two ScanNet frames within
  1.5 voxels after the known transform (many-to-many). The views here are two augmentations of one sweep
  (`DATA_CONFIG.TRAIL_VIEWS`, `pcdet_trail/trail/views.py`) that know each point's index in the sweep, so a match is
  the same LiDAR point in both views (one-to-one).
* **Per-point features from the detector's backbone.** The release's network is a sparse U-Net with a 32-channel
  output per voxel; here the fine-tuning detector's own backbone is pre-trained, its features F sampled at each point
  (bilinear on `spatial_features_2d`, or 3-NN of the point features) and projected to OUT_CHANNELS by one linear
  layer (the release's last 1×1 conv), then L2-normalised.
* **Sampling per scene.** The release draws positives and candidates over the whole concatenated batch (NUM × the
  per-GPU batch); here NUM_POS and NUM_NEGATIVES are per scene, and the loss is the mean over the scenes.
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch


def matched_rows(index0: torch.Tensor, index1: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """index0 (M0,), index1 (M1,) each point's index in the sweep (unique within a view) -> rows (P,), (P,) of the
    points present in both views, paired."""
    order1 = torch.argsort(index1)
    sorted1 = index1[order1]
    pos = torch.searchsorted(sorted1, index0).clamp_max(max(len(sorted1) - 1, 0))
    found = (sorted1[pos] == index0) if len(sorted1) else torch.zeros_like(index0, dtype=torch.bool)
    rows0 = torch.nonzero(found, as_tuple=False)[:, 0]
    return rows0, order1[pos[rows0]]


def _draw(count: int, num: int, generator: torch.Generator) -> torch.Tensor:
    return torch.randperm(count, generator=generator)[:num]


def sample_rows(index0: torch.Tensor, index1: torch.Tensor, num_pos: int, num_negatives: int,
                generator: torch.Generator) -> Dict[str, torch.Tensor]:
    """One scene's draw: 'anchor0' / 'anchor1' (S,) rows of up to `num_pos` matched pairs, 'cand0' / 'cand1' (H,)
    rows of up to `num_negatives` candidates per view (all without replacement)."""
    rows0, rows1 = matched_rows(index0, index1)
    if len(rows0) == 0:
        raise ValueError("PointContrast: the two views of a scene share no point")
    pick = _draw(len(rows0), int(num_pos), generator).to(rows0.device)
    return {"anchor0": rows0[pick], "anchor1": rows1[pick],
            "cand0": _draw(len(index0), int(num_negatives), generator).to(index0.device),
            "cand1": _draw(len(index1), int(num_negatives), generator).to(index1.device)}


def hardest_contrastive_loss(anchor0: torch.Tensor, anchor1: torch.Tensor, cand0: torch.Tensor, cand1: torch.Tensor,
                             anchor_id: torch.Tensor, cand0_id: torch.Tensor, cand1_id: torch.Tensor,
                             pos_margin: float, neg_margin: float
                             ) -> Tuple[torch.Tensor, torch.Tensor, Dict[str, float]]:
    """One scene. anchor0 / anchor1 (S, E): L2-normalised features of the matched pairs in view 0 / 1, cand0 (H0, E)
    / cand1 (H1, E) of the candidates; *_id the points' indices in the sweep (a candidate with the anchor's id is its
    own match, never a negative) -> (pos loss, neg loss, scalars): `pc_pos_dist` / `pc_neg_dist` (mean feature
    distance of the positives and of their hardest negatives), `pc_match_acc` (% of anchors whose match is nearer
    than the hardest negative, both directions)."""
    pos_d2 = (anchor0 - anchor1).pow(2).sum(-1)  # (S,)
    pos_loss = torch.relu(pos_d2 - float(pos_margin)).mean()
    min01, arg01 = _distances(anchor0, cand1).min(dim=1)  # (S,): the hardest view-1 candidate of each view-0 anchor
    min10, arg10 = _distances(anchor1, cand0).min(dim=1)
    keep01 = cand1_id[arg01] != anchor_id  # taken first, then dropped if it is the match (the release's order)
    keep10 = cand0_id[arg10] != anchor_id
    neg01 = torch.relu(float(neg_margin) - min01[keep01]).pow(2)
    neg10 = torch.relu(float(neg_margin) - min10[keep10]).pow(2)
    neg_loss = (_mean(neg01) + _mean(neg10)) / 2
    with torch.no_grad():
        pos_d = pos_d2.clamp_min(0).sqrt()
        hard = torch.cat([min01[keep01], min10[keep10]])
        wins = torch.cat([pos_d[keep01] < min01[keep01], pos_d[keep10] < min10[keep10]]).float()
        scalars = {"pc_pos_dist": float(pos_d.mean()), "pc_neg_dist": float(hard.mean()) if len(hard) else 0.0,
                   "pc_match_acc": float(wins.mean() * 100.0) if len(wins) else 100.0}
    return pos_loss, neg_loss, scalars


def _distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(S, E), (H, E) -> (S, H) Euclidean, sqrt(Σ d² + 1e-7) as the release's `pdist`."""
    d2 = (a[:, None, :] - b[None, :, :]).pow(2).sum(-1)
    return torch.sqrt(d2 + 1e-7)


def _mean(x: torch.Tensor) -> torch.Tensor:
    return x.mean() if x.numel() else x.sum()
