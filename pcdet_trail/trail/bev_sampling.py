"""Backbone features at arbitrary points: bilinear BEV sampling and 3-NN interpolation of point features.

* `bev_bilinear_sample`: ProposalContrast's `interpolate_from_bev_features` (`det3d/models/detectors/
  single_stage.py`): continuous pixel u = (x - x_min) / voxel_x / stride, v likewise, the four integer
  neighbours clamped to the map; equal to `grid_sample(align_corners=True, padding_mode='border')` with
  g = 2u / (W - 1) - 1 (an integer u returns that pixel exactly; no half-pixel shift).
* `point_feature_interpolate`: for point backbones (PointNet++), PointNet++'s inverse-distance weighting
  of the 3 nearest backbone points of the same frame (`pointnet2_utils.three_nn` semantics).
Both use only batch_dict tensors, so they work with any backbone that honours the batch_dict contract.
"""
from __future__ import annotations

from typing import Sequence, Tuple

import torch

from pcdet_trail.ops import neighbors


def bev_stride(grid_size_x: int, bev_width: int) -> float:
    """The BEV map's stride in voxels: input grid width / BEV width (8 for SECOND's 1408 -> 176)."""
    return float(grid_size_x) / float(bev_width)


def _corners(coord: torch.Tensor, size: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Continuous pixel coordinate -> (low index, high index, fraction), clamped to the map (border)."""
    coord = coord.clamp(0.0, float(size - 1))
    low = coord.floor().clamp(max=max(size - 2, 0))
    frac = coord - low
    low = low.long()
    return low, (low + 1).clamp(max=size - 1), frac


def bev_bilinear_sample(features: torch.Tensor, xyz: torch.Tensor, point_cloud_range: Sequence[float],
                        voxel_size: Sequence[float], stride: float) -> torch.Tensor:
    """features (B, C, H, W), xyz (B, Q, 3) -> (B, Q, C); differentiable in `features`.

    Gathers the four corner rows of the channel-last map (4 x Q rows of C values): the values of
    `grid_sample(align_corners=True, padding_mode='border')` (without its round trip through [-1, 1]), with a
    backward ~1.8x faster than grid_sample's on the CPU for C = 512."""
    batch, channels, height, width = features.shape
    u = (xyz[..., 0] - float(point_cloud_range[0])) / float(voxel_size[0]) / stride  # (B, Q)
    v = (xyz[..., 1] - float(point_cloud_range[1])) / float(voxel_size[1]) / stride
    u0, u1, fu = _corners(u, width)
    v0, v1, fv = _corners(v, height)
    rows = features.permute(0, 2, 3, 1).reshape(-1, channels)  # (B*H*W, C): a view if channels_last, else a copy
    base = torch.arange(batch, device=features.device)[:, None] * (height * width)  # (B, 1)
    fu, fv = fu[..., None].to(features.dtype), fv[..., None].to(features.dtype)  # (B, Q, 1)
    cells = torch.stack([base + v0 * width + u0, base + v0 * width + u1,
                         base + v1 * width + u0, base + v1 * width + u1])  # (4, B, Q)
    # one gather of all four corners: its backward zero-fills and scatters into the map's rows once, not 4 times
    # (unbind, not indexing: its backward stacks the four gradients instead of zero-filling (4, B, Q, C) four times)
    c00, c01, c10, c11 = rows.index_select(0, cells.reshape(-1)).reshape(4, batch, -1, channels).unbind(0)
    out = c00 * ((1 - fu) * (1 - fv))  # (B, Q, C)
    out.addcmul_(c01, fu * (1 - fv))
    out.addcmul_(c10, (1 - fu) * fv)
    return out.addcmul_(c11, fu * fv)


def point_feature_interpolate(point_coords: torch.Tensor, point_features: torch.Tensor, xyz: torch.Tensor,
                              eps: float = 1e-8) -> torch.Tensor:
    """point_coords (M, 4) [b, x, y, z], point_features (M, C), xyz (B, Q, 3) -> (B, Q, C).

    Weights 1 / (d + eps) of the 3 nearest backbone points of the frame, normalised to sum 1 (a query that
    coincides with a backbone point gets that point's feature)."""
    batch_idx = point_coords[:, 0].long()
    out = []
    for b in range(xyz.shape[0]):  # loop over frames only
        rows = torch.nonzero(batch_idx == b, as_tuple=False)[:, 0]
        known = point_coords[rows, 1:4].contiguous()
        num_nn = min(3, rows.numel())
        if num_nn == 0:
            raise ValueError(f"point_feature_interpolate: frame {b} has no backbone points")
        d2, idx = neighbors.knn(known.detach(), xyz[b].detach().contiguous(), num_nn)  # (Q, 3)
        weight = 1.0 / (torch.sqrt(d2.clamp_min(0)) + eps)
        weight = weight / weight.sum(dim=1, keepdim=True)
        feats = point_features[rows][idx.long()]  # (Q, 3, C)
        out.append((feats * weight[..., None].to(feats.dtype)).sum(dim=1))
    return torch.stack(out)
