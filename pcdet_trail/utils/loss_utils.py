"""Detection losses with OpenPCDet's names, signatures and reductions (`pcdet.utils.loss_utils`).

All losses return unreduced, weighted tensors exactly as OpenPCDet's do; callers sum and normalise.
`code_weights` are plain attributes (never in a state_dict) moved to the input's device on use.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from pcdet_trail.utils import box_utils


def _code_weights_tensor(code_weights: Optional[Sequence[float]]) -> Optional[torch.Tensor]:
    if code_weights is None:
        return None
    return torch.from_numpy(np.array(code_weights, dtype=np.float32))


def _check_anchor_weights(weights: torch.Tensor, loss: torch.Tensor, name: str) -> None:
    if weights.shape[0] != loss.shape[0] or weights.shape[1] != loss.shape[1]:
        raise ValueError(f"{name}: weights shape {tuple(weights.shape)} does not match the first two dims "
                         f"of the loss {tuple(loss.shape)}")


class SigmoidFocalClassificationLoss(nn.Module):
    """Sigmoid focal loss (RetinaNet) on logits; alpha weights positives, gamma down-weights easy ones."""

    def __init__(self, gamma: float = 2.0, alpha: float = 0.25):
        super().__init__()
        self.alpha = alpha
        self.gamma = gamma

    @staticmethod
    def sigmoid_cross_entropy_with_logits(input: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Stable max(x, 0) - x z + log(1 + exp(-|x|)), elementwise."""
        return torch.clamp(input, min=0) - input * target + torch.log1p(torch.exp(-torch.abs(input)))

    def forward(self, input: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """input, target: (B, A, K) logits / one-hot; weights: (B, A) -> (B, A, K)."""
        pred_sigmoid = torch.sigmoid(input)
        alpha_weight = target * self.alpha + (1 - target) * (1 - self.alpha)
        pt = target * (1.0 - pred_sigmoid) + (1.0 - target) * pred_sigmoid
        focal_weight = alpha_weight * torch.pow(pt, self.gamma)
        loss = focal_weight * self.sigmoid_cross_entropy_with_logits(input, target)

        if weights.dim() == 2 or (weights.dim() == 1 and target.dim() == 2):
            weights = weights.unsqueeze(-1)
        if weights.dim() != loss.dim():
            raise ValueError(f"SigmoidFocalClassificationLoss: weights of shape {tuple(weights.shape)} "
                             f"cannot weight a loss of shape {tuple(loss.shape)}")
        return loss * weights


class WeightedSmoothL1Loss(nn.Module):
    """Code-wise weighted smooth-L1: 0.5 x^2 / beta if |x| < beta else |x| - 0.5 beta (L1 if beta < 1e-5).
    NaN targets are ignored (replaced by the prediction)."""

    def __init__(self, beta: float = 1.0 / 9.0, code_weights: Optional[Sequence[float]] = None):
        super().__init__()
        self.beta = beta
        self.code_weights = _code_weights_tensor(code_weights)

    @staticmethod
    def smooth_l1_loss(diff: torch.Tensor, beta: float) -> torch.Tensor:
        if beta < 1e-5:
            return torch.abs(diff)
        n = torch.abs(diff)
        return torch.where(n < beta, 0.5 * n ** 2 / beta, n - 0.5 * beta)

    def forward(self, input: torch.Tensor, target: torch.Tensor,
                weights: Optional[torch.Tensor] = None) -> torch.Tensor:
        """input, target: (B, A, C); weights: (B, A) -> (B, A, C)."""
        target = torch.where(torch.isnan(target), input, target)
        diff = input - target
        if self.code_weights is not None:
            diff = diff * self.code_weights.to(diff.device).view(1, 1, -1)
        loss = self.smooth_l1_loss(diff, self.beta)
        if weights is not None:
            _check_anchor_weights(weights, loss, "WeightedSmoothL1Loss")
            loss = loss * weights.unsqueeze(-1)
        return loss


class WeightedL1Loss(nn.Module):
    """Code-wise weighted L1 with NaN targets ignored."""

    def __init__(self, code_weights: Optional[Sequence[float]] = None):
        super().__init__()
        self.code_weights = _code_weights_tensor(code_weights)

    def forward(self, input: torch.Tensor, target: torch.Tensor,
                weights: Optional[torch.Tensor] = None) -> torch.Tensor:
        """input, target: (B, A, C); weights: (B, A) -> (B, A, C)."""
        target = torch.where(torch.isnan(target), input, target)
        diff = input - target
        if self.code_weights is not None:
            diff = diff * self.code_weights.to(diff.device).view(1, 1, -1)
        loss = torch.abs(diff)
        if weights is not None:
            _check_anchor_weights(weights, loss, "WeightedL1Loss")
            loss = loss * weights.unsqueeze(-1)
        return loss


class WeightedCrossEntropyLoss(nn.Module):
    """Softmax cross entropy over one-hot targets with anchor-wise weights."""

    def forward(self, input: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """input: (B, A, K) logits, target: (B, A, K) one-hot, weights: (B, A) -> (B, A)."""
        return F.cross_entropy(input.permute(0, 2, 1), target.argmax(dim=-1), reduction="none") * weights


def get_corner_loss_lidar(pred_bbox3d: torch.Tensor, gt_bbox3d: torch.Tensor) -> torch.Tensor:
    """Mean smooth-L1 (beta 1) corner distance, the smaller of the gt box and its heading-flipped twin.

    pred_bbox3d, gt_bbox3d: (N, 7) -> (N,).
    """
    if pred_bbox3d.shape[0] != gt_bbox3d.shape[0]:
        raise ValueError(f"get_corner_loss_lidar: {pred_bbox3d.shape[0]} predicted vs {gt_bbox3d.shape[0]} gt boxes")
    pred_corners = box_utils.boxes_to_corners_3d(pred_bbox3d)  # (N, 8, 3)
    gt_corners = box_utils.boxes_to_corners_3d(gt_bbox3d)
    gt_flip = gt_bbox3d.clone()
    gt_flip[:, 6] += np.pi
    gt_corners_flip = box_utils.boxes_to_corners_3d(gt_flip)
    corner_dist = torch.min(torch.norm(pred_corners - gt_corners, dim=2),
                            torch.norm(pred_corners - gt_corners_flip, dim=2))  # (N, 8)
    return WeightedSmoothL1Loss.smooth_l1_loss(corner_dist, beta=1.0).mean(dim=1)


def neg_loss_cornernet(pred: torch.Tensor, gt: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """CornerNet's penalty-reduced focal loss on a heatmap.

    pred: (B, C, H, W) probabilities in (0, 1); gt: (B, C, H, W) Gaussian heatmap; mask: (B, H, W).
    Normalised by the number of peaks (gt == 1); with no peak only the negative term remains.
    """
    pos_inds = gt.eq(1).float()
    neg_inds = gt.lt(1).float()
    neg_weights = torch.pow(1 - gt, 4)

    pos_loss = torch.log(pred) * torch.pow(1 - pred, 2) * pos_inds
    neg_loss = torch.log(1 - pred) * torch.pow(pred, 2) * neg_weights * neg_inds
    if mask is not None:
        mask = mask[:, None, :, :].float()
        pos_loss = pos_loss * mask
        neg_loss = neg_loss * mask
        num_pos = (pos_inds * mask).sum()
    else:
        num_pos = pos_inds.sum()

    pos_loss = pos_loss.sum()
    neg_loss = neg_loss.sum()
    if num_pos == 0:
        return -neg_loss
    return -(pos_loss + neg_loss) / num_pos


class FocalLossCenterNet(nn.Module):
    """CenterNet heatmap focal loss (`neg_loss_cornernet`)."""

    def __init__(self):
        super().__init__()
        self.neg_loss = neg_loss_cornernet

    def forward(self, out: torch.Tensor, target: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self.neg_loss(out, target, mask=mask)


def _gather_feat(feat: torch.Tensor, ind: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """feat: (B, N, D), ind: (B, M) -> (B, M, D) (or the masked rows (K, D))."""
    dim = feat.size(2)
    feat = feat.gather(1, ind.unsqueeze(2).expand(ind.size(0), ind.size(1), dim))
    if mask is not None:
        feat = feat[mask.unsqueeze(2).expand_as(feat)].view(-1, dim)
    return feat


def _transpose_and_gather_feat(feat: torch.Tensor, ind: torch.Tensor) -> torch.Tensor:
    """feat: (B, D, H, W), ind: (B, M) flat indices y * W + x -> (B, M, D)."""
    feat = feat.permute(0, 2, 3, 1).contiguous()
    feat = feat.view(feat.size(0), -1, feat.size(3))
    return _gather_feat(feat, ind)


def _reg_loss(regr: torch.Tensor, gt_regr: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked L1 summed over batch and objects, divided by the number of objects: (D,) per code."""
    num = mask.float().sum()
    mask = mask.unsqueeze(2).expand_as(gt_regr).float()
    mask = mask * (~torch.isnan(gt_regr)).float()
    loss = torch.abs(regr * mask - torch.nan_to_num(gt_regr) * mask)  # (B, M, D)
    loss = loss.sum(dim=(0, 1))
    return loss / torch.clamp_min(num, min=1.0)


class RegLossCenterNet(nn.Module):
    """CenterNet L1 regression at the object centres."""

    def forward(self, output: torch.Tensor, mask: torch.Tensor, ind: Optional[torch.Tensor] = None,
                target: Optional[torch.Tensor] = None) -> torch.Tensor:
        """output: (B, D, H, W) (or already gathered (B, M, D)); mask, ind: (B, M); target: (B, M, D) -> (D,)."""
        pred = output if ind is None else _transpose_and_gather_feat(output, ind)
        return _reg_loss(pred, target, mask)
