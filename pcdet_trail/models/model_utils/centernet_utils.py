"""CenterNet/CenterPoint helpers (OpenPCDet's `pcdet.models.model_utils.centernet_utils`): Gaussian radius,
heatmap drawing, top-k peak extraction and box decoding. Everything runs on the input's device.

`draw_gaussian_to_heatmap` draws one object as OpenPCDet does; `draw_gaussians_to_heatmap` draws many at
once with a scatter-max and gives the same heatmap (the max is order-independent).
"""
from __future__ import annotations

from typing import List, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from pcdet_trail.utils.loss_utils import _gather_feat, _transpose_and_gather_feat
from pcdet_trail.utils.errors import ConfigError

__all__ = [
    'gaussian_radius', 'gaussian2D', 'draw_gaussian_to_heatmap', 'draw_gaussians_to_heatmap', '_nms', '_topk',
    '_gather_feat', '_transpose_and_gather_feat', 'decode_bbox_from_heatmap', 'decode_bbox_from_pred_dicts',
]


def gaussian_radius(height: torch.Tensor, width: torch.Tensor, min_overlap: float = 0.5) -> torch.Tensor:
    """Largest radius such that a box shifted by it keeps IoU >= min_overlap (CornerNet's three cases)."""
    a1 = 1
    b1 = (height + width)
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + (b1 ** 2 - 4 * a1 * c1).sqrt()) / 2

    a2 = 4
    b2 = 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + (b2 ** 2 - 4 * a2 * c2).sqrt()) / 2

    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + (b3 ** 2 - 4 * a3 * c3).sqrt()) / 2
    return torch.min(torch.min(r1, r2), r3)


def gaussian2D(shape: Sequence[int], sigma: float = 1) -> np.ndarray:
    """(h, w) float64 Gaussian centred in the window; values below eps * max set to 0."""
    m, n = [(ss - 1.) / 2. for ss in shape]
    y, x = np.ogrid[-m:m + 1, -n:n + 1]
    h = np.exp(-(x * x + y * y) / (2 * sigma * sigma))
    h[h < np.finfo(h.dtype).eps * h.max()] = 0
    return h


def draw_gaussian_to_heatmap(heatmap: torch.Tensor, center, radius: int, k: float = 1,
                             valid_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """heatmap (H, W) <- max(heatmap, k * Gaussian(radius)) around int(center) (x, y), in place."""
    diameter = 2 * radius + 1
    gaussian = gaussian2D((diameter, diameter), sigma=diameter / 6)
    x, y = int(center[0]), int(center[1])
    height, width = heatmap.shape[0:2]
    left, right = min(x, radius), min(width - x, radius + 1)
    top, bottom = min(y, radius), min(height - y, radius + 1)

    masked_heatmap = heatmap[y - top:y + bottom, x - left:x + right]
    masked_gaussian = torch.from_numpy(
        gaussian[radius - top:radius + bottom, radius - left:radius + right]
    ).to(heatmap.device).float()
    if min(masked_gaussian.shape) > 0 and min(masked_heatmap.shape) > 0:
        if valid_mask is not None:
            masked_gaussian = masked_gaussian * valid_mask[y - top:y + bottom, x - left:x + right].float()
        torch.max(masked_heatmap, masked_gaussian * k, out=masked_heatmap)
    return heatmap


def draw_gaussians_to_heatmap(heatmap: torch.Tensor, class_ids: torch.Tensor, centers: torch.Tensor,
                              radii: torch.Tensor) -> torch.Tensor:
    """Draw N objects at once, in place: heatmap (C, H, W); class_ids (N,) 0-based; centers (N, 2) (x, y)
    in feature-map cells (>= 0); radii (N,) int. Same values as N calls of draw_gaussian_to_heatmap."""
    if class_ids.numel() == 0:
        return heatmap
    num_class, height, width = heatmap.shape
    radii = radii.long()
    r_max = int(radii.max())
    offsets = torch.arange(-r_max, r_max + 1, device=heatmap.device)
    dy, dx = torch.meshgrid(offsets, offsets, indexing='ij')  # (D, D)
    dx, dy = dx[None], dy[None]  # (1, D, D)

    cx = centers[:, 0].int().long()[:, None, None]  # truncation, as int(center[0])
    cy = centers[:, 1].int().long()[:, None, None]
    r = radii[:, None, None]
    px, py = cx + dx, cy + dy  # (N, D, D)
    valid = (dx.abs() <= r) & (dy.abs() <= r) & (px >= 0) & (px < width) & (py >= 0) & (py < height)

    sigma = (2 * r + 1).double() / 6
    gaussian = torch.exp(-(dx * dx + dy * dy).double() / (2 * sigma * sigma))  # (N, D, D), peak 1
    gaussian = torch.where(gaussian < np.finfo(np.float64).eps, torch.zeros_like(gaussian), gaussian)

    flat = (class_ids.long()[:, None, None] * height + py) * width + px
    heatmap.view(-1).scatter_reduce_(0, flat[valid], gaussian[valid].to(heatmap.dtype), reduce='amax')
    return heatmap


def _nms(heat: torch.Tensor, kernel: int = 3) -> torch.Tensor:
    """Keep only local maxima of a (B, C, H, W) heatmap."""
    pad = (kernel - 1) // 2
    hmax = F.max_pool2d(heat, (kernel, kernel), stride=1, padding=pad)
    return heat * (hmax == heat).float()


def _topk(scores: torch.Tensor, K: int = 40):
    """Top K peaks over all classes of (B, C, H, W): scores, flat inds, classes, ys, xs, each (B, K)."""
    batch, num_class, height, width = scores.size()
    topk_scores, topk_inds = torch.topk(scores.flatten(2, 3), K)  # (B, C, K) per class
    topk_inds = topk_inds % (height * width)
    topk_ys = (topk_inds // width).float()
    topk_xs = (topk_inds % width).int().float()

    topk_score, topk_ind = torch.topk(topk_scores.view(batch, -1), K)  # (B, K) over classes
    topk_classes = (topk_ind // K).int()
    topk_inds = _gather_feat(topk_inds.view(batch, -1, 1), topk_ind).view(batch, K)
    topk_ys = _gather_feat(topk_ys.view(batch, -1, 1), topk_ind).view(batch, K)
    topk_xs = _gather_feat(topk_xs.view(batch, -1, 1), topk_ind).view(batch, K)
    return topk_score, topk_inds, topk_classes, topk_ys, topk_xs


def decode_bbox_from_heatmap(heatmap: torch.Tensor, rot_cos: torch.Tensor, rot_sin: torch.Tensor,
                             center: torch.Tensor, center_z: torch.Tensor, dim: torch.Tensor,
                             point_cloud_range=None, voxel_size=None, feature_map_stride=None,
                             vel: Optional[torch.Tensor] = None, iou: Optional[torch.Tensor] = None, K: int = 100,
                             circle_nms: bool = False, score_thresh: Optional[float] = None,
                             post_center_limit_range: Optional[torch.Tensor] = None) -> List[dict]:
    """Boxes at the K best heatmap peaks, filtered by centre range and score, per sample.

    heatmap: (B, C, H, W) probabilities; rot_cos/rot_sin/center_z: (B, 1, H, W); center: (B, 2, H, W);
    dim: (B, 3, H, W) sizes (already exp'ed); vel: (B, 2, H, W). Returns per sample
    {'pred_boxes': (N, 7 or 9), 'pred_scores': (N,), 'pred_labels': (N,) 0-based in the head}.
    """
    if circle_nms:
        raise ConfigError("NMS_TYPE 'circle_nms' is not supported by CenterHead (OpenPCDet leaves it unchecked); "
                          "use nms_gpu or class_specific_nms")
    if post_center_limit_range is None:
        raise ConfigError("decode_bbox_from_heatmap needs post_center_limit_range (POST_CENTER_LIMIT_RANGE)")
    batch_size = heatmap.size(0)
    K = min(K, heatmap.shape[2] * heatmap.shape[3])

    scores, inds, class_ids, ys, xs = _topk(heatmap, K=K)
    center = _transpose_and_gather_feat(center, inds).view(batch_size, K, 2)
    rot_sin = _transpose_and_gather_feat(rot_sin, inds).view(batch_size, K, 1)
    rot_cos = _transpose_and_gather_feat(rot_cos, inds).view(batch_size, K, 1)
    center_z = _transpose_and_gather_feat(center_z, inds).view(batch_size, K, 1)
    dim = _transpose_and_gather_feat(dim, inds).view(batch_size, K, 3)

    angle = torch.atan2(rot_sin, rot_cos)
    xs = xs.view(batch_size, K, 1) + center[:, :, 0:1]
    ys = ys.view(batch_size, K, 1) + center[:, :, 1:2]
    xs = xs * feature_map_stride * voxel_size[0] + point_cloud_range[0]
    ys = ys * feature_map_stride * voxel_size[1] + point_cloud_range[1]

    box_part_list = [xs, ys, center_z, dim, angle]
    if vel is not None:
        box_part_list.append(_transpose_and_gather_feat(vel, inds).view(batch_size, K, 2))
    if iou is not None:
        iou = _transpose_and_gather_feat(iou, inds).view(batch_size, K)

    final_box_preds = torch.cat(box_part_list, dim=-1)  # (B, K, 7 or 9)
    final_scores = scores.view(batch_size, K)
    final_class_ids = class_ids.view(batch_size, K)

    limit = post_center_limit_range.to(final_box_preds)
    mask = (final_box_preds[..., :3] >= limit[:3]).all(2)
    mask &= (final_box_preds[..., :3] <= limit[3:]).all(2)
    if score_thresh is not None:
        mask &= (final_scores > score_thresh)

    ret_pred_dicts = []
    for k in range(batch_size):
        cur_mask = mask[k]
        ret_pred_dicts.append({
            'pred_boxes': final_box_preds[k, cur_mask],
            'pred_scores': final_scores[k, cur_mask],
            'pred_labels': final_class_ids[k, cur_mask],
        })
        if iou is not None:
            ret_pred_dicts[-1]['pred_iou'] = iou[k, cur_mask]
    return ret_pred_dicts


def decode_bbox_from_pred_dicts(pred_dict: dict, point_cloud_range=None, voxel_size=None,
                                feature_map_stride=None) -> torch.Tensor:
    """Dense decoding of every cell of one head's predictions: (B, H, W, 7 or 9)."""
    batch_size, _, H, W = pred_dict['center'].shape

    def flat(t: torch.Tensor) -> torch.Tensor:  # (B, D, H, W) -> (B, H*W, D)
        return t.permute(0, 2, 3, 1).contiguous().view(batch_size, H * W, t.shape[1])

    batch_center = flat(pred_dict['center'])
    batch_center_z = flat(pred_dict['center_z'])
    batch_dim = flat(pred_dict['dim'].exp())
    batch_rot_cos = flat(pred_dict['rot'][:, 0:1])
    batch_rot_sin = flat(pred_dict['rot'][:, 1:2])
    angle = torch.atan2(batch_rot_sin, batch_rot_cos)  # (B, H*W, 1)

    ys, xs = torch.meshgrid(torch.arange(0, H, device=batch_center.device, dtype=batch_center.dtype),
                            torch.arange(0, W, device=batch_center.device, dtype=batch_center.dtype),
                            indexing='ij')
    xs = xs.reshape(1, -1, 1) + batch_center[:, :, 0:1]
    ys = ys.reshape(1, -1, 1) + batch_center[:, :, 1:2]
    xs = xs * feature_map_stride * voxel_size[0] + point_cloud_range[0]
    ys = ys * feature_map_stride * voxel_size[1] + point_cloud_range[1]

    box_part_list = [xs, ys, batch_center_z, batch_dim, angle]
    if 'vel' in pred_dict:
        box_part_list.append(flat(pred_dict['vel']))
    return torch.cat(box_part_list, dim=-1).view(batch_size, H, W, -1)
