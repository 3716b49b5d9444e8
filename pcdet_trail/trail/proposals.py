"""Spherical proposals of TraIL-Det (paper §3.1.2): where centres may lie, the centres, and their balls.

* `ransac_ground_mask`: the road plane z = a·x + b·y + c fitted by RANSAC (vectorised numpy, seeded),
  points within `distance_threshold` of it are "ground";
* `ego_mask`: points of the ego vehicle, |x| < h and |y| < h;
* `bev_farthest_point_sample`: farthest point sampling with z set to 0 (pointnet2 semantics: squared
  distance, seeded at index 0), through `pcdet_trail.ops.pointnet2`;
* `group_proposals`: the K first points (storage order) with d² < r² around each centre, pointnet2's
  `ball_query`, plus a mask of the distinct, in-ball slots (the ball query pads with repeats);
* `ball_points`: every point of the view within r of each centre, the `cap` nearest when there are more
  (what the TraIL is computed over, `MODEL.TRAIL.DESCRIPTOR.POINTS cloud`): nearest-first is a property of the
  geometry, not of the storage order or of a random pool, so the same ball in two views gives the same points.

The ground and ego masks only restrict where centres may be sampled: ground points stay in the
backbone input and in the neighbour sets (as ProposalContrast, `det3d/datasets/pipelines/preprocess.py`).
"""
from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union

import numpy as np
import torch

from pcdet_trail.ops import neighbors
from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_utils

ArrayLike = Union[np.ndarray, torch.Tensor]


def ransac_ground_mask(xyz: np.ndarray, distance_threshold: float = 0.2, max_trials: int = 100,
                       fit_points: int = 20000, seed: int = 0) -> np.ndarray:
    """xyz (M, 3) -> (M,) bool, True for points within `distance_threshold` (vertical, metres) of the
    RANSAC road plane z = a·x + b·y + c.

    RANSAC on at most `fit_points` points (a seeded random subset): `max_trials` planes through 3 random
    points, all scored at once (inlier count); the best one is refitted by least squares on its inliers.
    The same input and seed give the same mask (the loop-free equivalent of scikit-learn's
    `RANSACRegressor(LinearRegression(), min_samples=3)`).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"ransac_ground_mask: expected points of shape (M, 3), got {xyz.shape}")
    num = xyz.shape[0]
    if num < 3:
        return np.zeros(num, dtype=bool)
    rng = np.random.default_rng(seed)
    fit = xyz[rng.choice(num, fit_points, replace=False)] if num > fit_points else xyz  # (F, 3)
    design = np.column_stack([fit[:, 0], fit[:, 1], np.ones(len(fit))])  # (F, 3)
    picks = np.stack([rng.choice(len(fit), 3, replace=False) for _ in range(max_trials)])  # (T, 3)
    systems = design[picks]  # (T, 3, 3)
    solvable = np.abs(np.linalg.det(systems)) > 1e-9
    if not solvable.any():
        return np.zeros(num, dtype=bool)
    planes = np.linalg.solve(systems[solvable], fit[picks[solvable], 2][..., None])[..., 0]  # (T', 3)
    inliers = np.abs(design @ planes.T - fit[:, 2:3]) < distance_threshold  # (F, T')
    best = inliers[:, int(np.argmax(inliers.sum(axis=0)))]  # first best trial
    plane = np.linalg.lstsq(design[best], fit[best, 2], rcond=None)[0]  # (3,)
    residual = np.abs(xyz[:, 0] * plane[0] + xyz[:, 1] * plane[1] + plane[2] - xyz[:, 2])  # (M,)
    return residual < distance_threshold


def ego_mask(xyz: np.ndarray, half_size: float = 3.0) -> np.ndarray:
    """xyz (M, 3) -> (M,) bool, True inside the ego box |x| < half_size and |y| < half_size."""
    xyz = np.asarray(xyz)
    return (np.abs(xyz[:, 0]) < half_size) & (np.abs(xyz[:, 1]) < half_size)


def bev_farthest_point_sample(xyz: ArrayLike, npoint: int) -> np.ndarray:
    """xyz (M, 3) -> (npoint,) int64 indices of BEV farthest point sampling (z ignored), seeded at index 0."""
    points = torch.as_tensor(np.asarray(xyz) if not isinstance(xyz, torch.Tensor) else xyz, dtype=torch.float32)
    if points.ndim != 2 or points.shape[1] < 2:
        raise ValueError(f"bev_farthest_point_sample: expected points of shape (M, 3), got {tuple(points.shape)}")
    if npoint > points.shape[0]:
        raise ValueError(f"bev_farthest_point_sample: {npoint} centres requested from {points.shape[0]} points")
    bev = torch.zeros((1, points.shape[0], 3), dtype=torch.float32, device=points.device)
    bev[0, :, :2] = points[:, :2]
    idx = pointnet2_utils.furthest_point_sample(bev.contiguous(), int(npoint))  # (1, npoint) int32
    return idx[0].long().cpu().numpy()


def group_proposals(pool_xyz: torch.Tensor, centers: torch.Tensor, radius: float,
                    nsample: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Ball query of the proposals.

    pool_xyz (B, P, 3), centers (B, N, 3) -> idx (B, N, K) long into the pool and valid (B, N, K) bool:
    a slot is valid when its point lies in the ball (d² < r²) and its coordinates differ from every
    earlier slot (the ball query pads with the first index; an empty ball returns index 0).
    """
    idx = pointnet2_utils.ball_query(float(radius), int(nsample), pool_xyz.contiguous(),
                                     centers.contiguous()).long()  # (B, N, K)
    grouped = gather_points(pool_xyz, idx)  # (B, N, K, 3)
    in_ball = ((grouped - centers[:, :, None, :]) ** 2).sum(-1) < radius * radius  # (B, N, K)
    same = (grouped[:, :, :, None, :] == grouped[:, :, None, :, :]).all(-1)  # (B, N, K, K)
    earlier = torch.tril(torch.ones(nsample, nsample, dtype=torch.bool, device=idx.device), diagonal=-1)
    duplicate = (same & earlier).any(-1)  # (B, N, K): equals some earlier slot
    return idx, in_ball & ~duplicate


def ball_points(points: torch.Tensor, batch_size: int, centers: torch.Tensor, radius: Union[float, Sequence[float]],
                cap: int, keep: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The points of each view within `radius` of its centres, the `cap` nearest first.

    points (M, 1 + C) with the batch index in column 0, centers (B, N, 3) -> xyz (B, N, cap, 3), valid (B, N, cap)
    bool (d² < r², ascending d² along the last axis) and rows (B, N, cap) long row indices into `points`
    (invalid slots repeat a valid row or point at the frame's first row). `radius`: one for all frames or one per
    frame (B,); `keep` (M,) bool: only these points may be in a ball.
    """
    if int(cap) < 1:
        raise ValueError(f"ball_points: expected a positive cap, got {cap}")
    radii = [float(r) for r in radius] if isinstance(radius, (list, tuple, torch.Tensor, np.ndarray)) \
        else [float(radius)] * batch_size
    if len(radii) != batch_size or min(radii) <= 0:
        raise ValueError(f"ball_points: expected one positive radius or {batch_size}, got {radius}")
    batch_idx = points[:, 0].long()
    xyz_out, valid_out, rows_out = [], [], []
    for b in range(batch_size):  # loop over frames only
        in_frame = batch_idx == b if keep is None else (batch_idx == b) & keep
        frame_rows = torch.nonzero(in_frame, as_tuple=False)[:, 0]  # (M_b,)
        if frame_rows.numel() == 0:
            raise ValueError(f"ball_points: frame {b} of the batch has no points")
        frame_xyz = points[frame_rows, 1:4].float().contiguous()  # (M_b, 3)
        d2, idx = neighbors.knn(frame_xyz, centers[b].float().contiguous(), int(cap))  # (N, cap) each
        xyz_out.append(frame_xyz[idx])  # (N, cap, 3)
        valid_out.append(d2 < radii[b] * radii[b])
        rows_out.append(frame_rows[idx])
    return torch.stack(xyz_out), torch.stack(valid_out), torch.stack(rows_out)


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (B, P, C), idx (B, ...) long -> (B, ..., C)."""
    batch, channels = values.shape[0], values.shape[-1]
    flat = idx.reshape(batch, -1, 1).expand(-1, -1, channels)
    return torch.gather(values, 1, flat).reshape(*idx.shape, channels)


def neighbour_pool(points: torch.Tensor, batch_size: int, pool_size: int, centers: Optional[torch.Tensor] = None,
                   generator: Optional[torch.Generator] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per-frame neighbour pool of fixed size (ProposalContrast draws 65 536 points per view).

    points (M, 1 + C) with the batch index in column 0; centers (B, N, 3) are put first in each pool
    (each ball then holds its own centre). Frames with more points draw `pool_size - N` at random
    without replacement; frames with fewer keep all and pad with random repeats.
    Returns pool_xyz (B, P, 3) and pool_rows (B, P) long row indices into `points` (-1 for centres).
    """
    num_centers = 0 if centers is None else centers.shape[1]
    draw = pool_size - num_centers
    if draw < 1:
        raise ValueError(f"TRAIL.NEIGHBOUR_POOL ({pool_size}) must exceed the number of proposals ({num_centers})")
    batch_idx = points[:, 0].long()
    pools, rows = [], []
    for b in range(batch_size):  # loop over frames only
        frame_rows = torch.nonzero(batch_idx == b, as_tuple=False)[:, 0]
        count = frame_rows.numel()
        if count == 0:
            raise ValueError(f"neighbour_pool: frame {b} of the batch has no points")
        if count >= draw:
            pick = torch.randperm(count, generator=generator)[:draw].to(points.device)
        else:
            extra = torch.randint(count, (draw - count,), generator=generator).to(points.device)
            pick = torch.cat([torch.arange(count, device=points.device), extra])
        chosen = frame_rows[pick]
        xyz = points[chosen, 1:4]
        row = chosen
        if centers is not None:
            xyz = torch.cat([centers[b].to(xyz.dtype), xyz], dim=0)
            row = torch.cat([torch.full((num_centers,), -1, dtype=torch.long, device=points.device), chosen])
        pools.append(xyz)
        rows.append(row)
    return torch.stack(pools), torch.stack(rows)


def view_scales(lidar_aug_matrix: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) view = M_b @ original -> (B,) the uniform scale s_b of each view, |det M_b[:3, :3]|^(1/3)
    (flips and rotations have |det| 1)."""
    if lidar_aug_matrix.ndim != 3 or tuple(lidar_aug_matrix.shape[1:]) != (4, 4):
        raise ValueError(f"view_scales: expected lidar_aug_matrix of shape (B, 4, 4), got "
                         f"{tuple(lidar_aug_matrix.shape)}")
    det = torch.linalg.det(lidar_aug_matrix[:, :3, :3].double()).abs()
    return det.pow(1.0 / 3.0).float()


def points_in_both_views(point_index: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> torch.Tensor:
    """point_index (M,) each point's index in the scene's original cloud, batch_idx (M,), b = 2·scene + view ->
    (M,) bool: the point is in the other view of its scene too (it survived both views' dropout and range)."""
    if batch_size % 2:
        raise ValueError(f"points_in_both_views: expected 2 views per scene (an even batch), got {batch_size}")
    both = torch.zeros_like(batch_idx, dtype=torch.bool)
    for b in range(batch_size):
        mine = batch_idx == b
        other = point_index[batch_idx == (b ^ 1)]
        both[mine] = torch.isin(point_index[mine], other)
    return both
