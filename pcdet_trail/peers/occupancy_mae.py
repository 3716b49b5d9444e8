"""Occupancy-MAE's pretext: mask voxels, encode the rest with the sparse 3D backbone, predict the occupancy of the
whole voxel grid with a light dense 3D decoder (binary cross-entropy).

Follows chaytonmin/Occupancy-MAE, `pcdet/models/backbones_3d/voxel_mae.py` (`Voxel_MAE`: masking, decoder, `get_loss`)
and `tools/cfgs/kitti_models/voxel_mae_kitti.yaml` (`MASKED_RATIO: 0.5`). Where this departs from the release, and why:

* **Range-aware masking in metres.** The release buckets voxels by sqrt(y_idx² + x_idx²), a distance in voxel-index
  units from the grid's corner (not from the sensor), at 30 and 50, masking `MASKED_RATIO` of the first bucket and
  `MASKED_RATIO − 0.2` of the other two; on KITTI and Waymo grids nearly every voxel is then in the far bucket. Here
  the distance is the voxel centre's BEV distance to the sensor in metres (`DISTANCE: metres`, the method's stated
  intent: dense near range, sparse far range), with the release's thresholds and offsets as cfg keys;
  `DISTANCE: voxel_index` reproduces the release's buckets.
* **A uniform random subset per bucket.** The release's `random.shuffle` of torch tensors repeats indices (its kept
  set holds duplicates); here each bucket keeps an exact `round(keep · n)` of its voxels without replacement, per
  frame (the release draws over the whole batch).
* **The decoder reaches the grid by its strides, then crops.** The release's strides (2, (4, 2, 2), (3, 2, 2)) are
  fitted to KITTI's 41 × 1600 × 1408 grid; here each ConvTranspose3d (kernel 3, padding 1, output = input × stride)
  doubles x / y, z gets the strides that first cover the grid's depth, and the logits are cropped to the grid.

The loss is the release's: `BCEWithLogitsLoss` (mean) over every cell of the dense grid, the target 1 for every voxel
of the unmasked input (visible and masked) and 0 elsewhere.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from pcdet_trail.utils.errors import ConfigError

DISTANCE_MODES = ("metres", "voxel_index")


@dataclass
class MaskConfig:
    ratio: float = 0.5  # MASKED_RATIO of the nearest bucket
    bands: Tuple[float, ...] = (30.0, 50.0)  # bucket edges (distance <= edge)
    offsets: Tuple[float, ...] = (0.0, -0.2, -0.2)  # masked ratio of bucket i = ratio + offsets[i]
    distance: str = "metres"

    @classmethod
    def from_cfg(cls, block: dict, where: str) -> "MaskConfig":
        known = {"RATIO", "DISTANCE_BANDS", "RATIO_OFFSETS", "DISTANCE"}
        unknown = sorted(set(block) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {', '.join(sorted(known))}")
        out = cls(ratio=float(block.get("RATIO", 0.5)),
                  bands=tuple(float(b) for b in block.get("DISTANCE_BANDS", (30.0, 50.0))),
                  offsets=tuple(float(o) for o in block.get("RATIO_OFFSETS", (0.0, -0.2, -0.2))),
                  distance=str(block.get("DISTANCE", "metres")))
        if out.distance not in DISTANCE_MODES:
            raise ConfigError(f"{where}.DISTANCE: expected one of {list(DISTANCE_MODES)}, got {out.distance!r}")
        if len(out.offsets) != len(out.bands) + 1 or list(out.bands) != sorted(out.bands):
            raise ConfigError(f"{where}: expected ascending DISTANCE_BANDS and one RATIO_OFFSETS entry more than "
                              f"bands, got {list(out.bands)} and {list(out.offsets)}")
        ratios = out.masked_ratios()
        if min(ratios) < 0.0 or max(ratios) >= 1.0:
            raise ConfigError(f"{where}: masked ratio per bucket (RATIO + RATIO_OFFSETS) must lie in [0, 1), got "
                              f"{ratios}")
        return out

    def masked_ratios(self) -> List[float]:
        return [self.ratio + o for o in self.offsets]


def voxel_distances(voxel_coords: torch.Tensor, voxel_size: Sequence[float], point_cloud_range: Sequence[float],
                    mode: str) -> torch.Tensor:
    """voxel_coords (V, 4) [b, z, y, x] -> (V,) BEV distance: of the voxel centre to the sensor (metres), or the
    release's sqrt(y_idx² + x_idx²) (voxel_index)."""
    y, x = voxel_coords[:, 2].double(), voxel_coords[:, 3].double()
    if mode == "voxel_index":
        return torch.sqrt(y * y + x * x)
    cx = float(point_cloud_range[0]) + (x + 0.5) * float(voxel_size[0])
    cy = float(point_cloud_range[1]) + (y + 0.5) * float(voxel_size[1])
    return torch.sqrt(cx * cx + cy * cy)


def range_aware_keep(distances: torch.Tensor, batch_idx: torch.Tensor, cfg: MaskConfig,
                     generator: torch.Generator) -> torch.Tensor:
    """(V,) bool: the voxels the encoder sees. In each frame and distance bucket, an exact round((1 − masked) · n)
    of the bucket's n voxels, drawn without replacement."""
    bucket = torch.bucketize(distances, torch.tensor(cfg.bands, dtype=distances.dtype), right=False)  # (V,)
    ratios = cfg.masked_ratios()
    keep = torch.zeros(distances.shape[0], dtype=torch.bool)
    for b in torch.unique(batch_idx).tolist():
        for i, masked in enumerate(ratios):
            members = torch.nonzero((batch_idx == b) & (bucket == i), as_tuple=False)[:, 0]
            num_keep = int(round((1.0 - masked) * members.numel()))
            if num_keep:
                keep[members[torch.randperm(members.numel(), generator=generator)[:num_keep]]] = True
    return keep.to(distances.device)


def z_strides(depth_in: int, depth_out: int, layers: int) -> List[int]:
    """Strides (each 1..4, non-increasing) along z for `layers` upsampling layers: the smallest product that covers
    depth_out / depth_in (the release's KITTI strides 2, 4, 3 cover 2 -> 41)."""
    need = int(np.ceil(depth_out / max(depth_in, 1)))
    options = [c for c in itertools.product(range(4, 0, -1), repeat=layers) if list(c) == sorted(c, reverse=True)]
    covering = [c for c in options if int(np.prod(c)) >= need]
    if not covering:
        raise ValueError(f"z_strides: {layers} layers of stride <= 4 cannot take depth {depth_in} to {depth_out}")
    return list(min(covering, key=lambda c: (int(np.prod(c)), c)))


XY_STRIDES = {1: (2, 2, 2), 2: (2, 2, 1), 4: (2, 1, 1)}  # TARGET_STRIDE -> the decoder's x / y strides


class OccupancyDecoder(nn.Module):
    """Dense 3D decoder: encoded (B, C, D', H', W') at the backbone's stride 8 -> occupancy logits (B, D, H, W) of
    the grid at `target_stride` (1: the voxel grid itself, as the release).

    Three ConvTranspose3d (kernel 3, padding 1, output = input × stride) of C -> 32 -> 8 -> 1 channels, BatchNorm3d
    + ReLU after the first two (the release's channels); x / y strides `XY_STRIDES`, z strides by `z_strides`; the
    logits are cropped to the grid."""

    def __init__(self, in_channels: int, depth_in: int, grid_dhw: Sequence[int], channels=(32, 8),
                 target_stride: int = 1):
        super().__init__()
        if target_stride not in XY_STRIDES:
            raise ConfigError(f"MODEL.OCCUPANCY_MAE.TARGET_STRIDE: expected one of {list(XY_STRIDES)}, got "
                              f"{target_stride}")
        self.grid_dhw = tuple(int(g) for g in grid_dhw)
        zs = z_strides(depth_in, self.grid_dhw[0], 3)
        widths = [in_channels, *channels, 1]
        layers = []
        for i, (sz, sxy) in enumerate(zip(zs, XY_STRIDES[target_stride])):
            stride = (sz, sxy, sxy)
            layers.append(nn.ConvTranspose3d(widths[i], widths[i + 1], 3, stride=stride, padding=1,
                                             output_padding=tuple(s - 1 for s in stride), bias=i == len(zs) - 1))
            if i < len(zs) - 1:
                layers += [nn.BatchNorm3d(widths[i + 1], eps=1e-3, momentum=0.01), nn.ReLU()]
        self.deconv = nn.Sequential(*layers)

    def forward(self, encoded: torch.Tensor) -> torch.Tensor:
        logits = self.deconv(encoded)[:, 0]  # (B, D'', H'', W'')
        d, h, w = self.grid_dhw
        if logits.shape[1] < d or logits.shape[2] < h or logits.shape[3] < w:  # odd grids: pad the far side
            logits = F.pad(logits, (0, max(0, w - logits.shape[3]), 0, max(0, h - logits.shape[2]),
                                    0, max(0, d - logits.shape[1])), value=-20.0)
        return logits[:, :d, :h, :w]


def occupancy_target(voxel_coords: torch.Tensor, batch_size: int, grid_dhw: Sequence[int],
                     stride: int = 1) -> torch.Tensor:
    """voxel_coords (V, 4) [b, z, y, x] of the unmasked input -> (B, D, H, W) float: 1 at every cell (of `stride`³
    voxels; `grid_dhw` is the strided grid) holding a voxel."""
    target = torch.zeros((batch_size, *[int(g) for g in grid_dhw]), device=voxel_coords.device)
    coords = cells(voxel_coords, stride)
    target[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]] = 1.0
    return target


def cells(voxel_coords: torch.Tensor, stride: int) -> torch.Tensor:
    """(V, 4) [b, z, y, x] voxel coords -> the coords of their cells at `stride` (long)."""
    coords = voxel_coords.long().clone()
    coords[:, 1:] = torch.div(coords[:, 1:], int(stride), rounding_mode="floor")
    return coords


def occupancy_loss(logits: torch.Tensor, target: torch.Tensor, masked_coords: torch.Tensor, pos_weight: float = 1.0
                   ) -> Tuple[torch.Tensor, Dict[str, float]]:
    """BCE-with-logits mean over the grid (occupied cells weighted by `pos_weight`; 1 = the release), and the
    health scalars: the share of masked / of all occupied voxels predicted occupied (logit > 0) and of the empty
    cells predicted empty."""
    weight = None if pos_weight == 1.0 else torch.tensor(float(pos_weight), device=logits.device)
    loss = F.binary_cross_entropy_with_logits(logits, target, pos_weight=weight)
    with torch.no_grad():
        occupied = logits > 0
        c = masked_coords.long()  # cells of the masked voxels
        masked_hit = occupied[c[:, 0], c[:, 1], c[:, 2], c[:, 3]].float().mean() if len(c) else logits.new_zeros(())
        full = target > 0.5
        scalars = {"occ_recall_masked": float(masked_hit) * 100.0,
                   "occ_recall": float(occupied[full].float().mean()) * 100.0,
                   "occ_empty_acc": float((~occupied[~full]).float().mean()) * 100.0,
                   "occ_positive_share": float(full.float().mean()) * 100.0}
    return loss, scalars
