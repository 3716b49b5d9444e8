"""DepthContrast's pretext: instance discrimination of whole scenes (MoCo). The pooled feature of one augmented view
(the query) must pick the other view's pooled feature from a momentum encoder (the positive key) out of a queue of
earlier keys (the negatives).

Follows facebookresearch/DepthContrast, `criterions/nce_loss_moco.py` (`NCELossMoco`: InfoNCE over 1 positive and
the queue, τ = `NCE_LOSS.TEMPERATURE` 0.1, 128-d L2-normalised embeddings, the keys enqueued after the loss),
`models/base_ssl3d_model.py` (the key trunk a momentum copy of the query trunk, m = 0.999, updated before each key
forward), `models/trunks/spconv_unet.py` (a global max pool over the voxels, then `MLP [128, 128, 128]`) and
`configs/point_within_lidar_template.yaml` (within-format only: voxel query against voxel key; the LiDAR views of
`datasets/transforms/augment3d.py`: cuboid crop, cuboid drop, flip, ±π/4, ×[0.95, 1.05], which `TRAIL_VIEWS` makes
with `VIEW_AUG.CUBOID_CROP` / `CUBOID_DROP`).

Where this departs from the release, and why:

* **The pooled feature is the detector's BEV map.** The release max-pools the four decoder levels of its own
  sparse U-Net (128 channels); here the fine-tuning detector's backbone is pre-trained and `spatial_features_2d`
  (or the point features) is max-pooled over the frame, then the MLP (C -> HIDDEN -> EMBED).
* **Queue and momentum sized to the run.** The release's 65 536 keys and m = 0.999 fit 1000 epochs on 8 GPUs; a
  queue larger than the keys a run makes stays mostly its random initial vectors. `NUM_NEGATIVES` and `MOMENTUM`
  are cfg keys (the shipped CPU-size cfg says what it uses and why).
* **Both directions on request.** The release scores the query of one view against the key of the other;
  `SYMMETRIC True` also scores the second view's query against the first view's key (the backbone computes both
  queries anyway, since the two views share a batch).
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F


class ProjectionMLP(nn.Sequential):
    """The release's `MLP([in, hidden, out])`: Linear -> ReLU -> Linear, no BatchNorm, no last activation."""

    def __init__(self, in_channels: int, hidden: int = 128, out_channels: int = 128):
        super().__init__(nn.Linear(in_channels, hidden), nn.ReLU(), nn.Linear(hidden, out_channels))


def global_max_pool(batch_dict: dict) -> torch.Tensor:
    """(B, C): the max over the BEV map (`spatial_features_2d`, else `spatial_features`) or over each frame's point
    features."""
    for key in ("spatial_features_2d", "spatial_features"):
        if key in batch_dict:
            return batch_dict[key].amax(dim=(2, 3))
    feats, batch_idx = batch_dict["point_features"], batch_dict["point_coords"][:, 0].long()
    return torch.stack([feats[batch_idx == b].amax(dim=0) for b in range(int(batch_dict["batch_size"]))])


def info_nce(query: torch.Tensor, key: torch.Tensor, queue: torch.Tensor, temperature: float
             ) -> Tuple[torch.Tensor, Dict[str, float]]:
    """query (N, E), key (N, E) (positives, row by row), queue (K, E) negatives, all L2-normalised -> the mean
    cross-entropy with the positive at logit 0 (`NCELossMoco`), and `dc_instance_acc` (% of queries whose key beats
    every queue entry)."""
    positive = (query * key).sum(-1, keepdim=True)  # (N, 1)
    negative = query @ queue.t()  # (N, K)
    logits = torch.cat([positive, negative], dim=1) / float(temperature)
    loss = F.cross_entropy(logits, torch.zeros(len(query), dtype=torch.long, device=query.device))
    with torch.no_grad():
        acc = (logits.argmax(dim=1) == 0).float().mean() * 100.0
    return loss, {"dc_instance_acc": float(acc), "dc_positive_sim": float(positive.detach().mean())}


class KeyQueue(nn.Module):
    """A FIFO of the last K keys (K, E), initialised with random unit vectors (the release's randn, normalised)."""

    def __init__(self, size: int, dim: int):
        super().__init__()
        self.register_buffer("keys", F.normalize(torch.randn(size, dim), dim=1))
        self.register_buffer("ptr", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def push(self, keys: torch.Tensor) -> None:
        size = self.keys.shape[0]
        keys = keys.detach()[-size:]
        rows = (int(self.ptr) + torch.arange(len(keys), device=self.keys.device)) % size
        self.keys[rows] = keys.to(self.keys.dtype)
        self.ptr.fill_((int(self.ptr) + len(keys)) % size)


@torch.no_grad()
def momentum_update(key_module: nn.Module, query_module: nn.Module, momentum: float) -> None:
    """θ_k <- m θ_k + (1 - m) θ_q for every parameter (BatchNorm statistics are the key encoder's own)."""
    for k, q in zip(key_module.parameters(), query_module.parameters()):
        k.mul_(momentum).add_(q.detach(), alpha=1.0 - momentum)
