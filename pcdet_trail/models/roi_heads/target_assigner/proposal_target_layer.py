"""`ProposalTargetLayer`: samples the RoIs a second stage trains on and gives each its gt box and IoU
(the semantics of OpenPCDet's `pcdet/models/roi_heads/target_assigner/proposal_target_layer.py`).

Per sample, RoIs are split by their best 3D IoU with a gt box into
  fg      IoU >= min(REG_FG_THRESH, CLS_FG_THRESH),
  hard bg CLS_BG_THRESH_LO <= IoU < REG_FG_THRESH,
  easy bg IoU < CLS_BG_THRESH_LO,
and ROI_PER_IMAGE of them are drawn: round(FG_RATIO * ROI_PER_IMAGE) fg at most (without replacement),
the rest bg, HARD_BG_RATIO of those hard (with replacement).

Random draws use the same streams as OpenPCDet (numpy's global RNG for the fg permutation, torch's global
CPU generator for the bg draws), so `np.random.seed(s); torch.manual_seed(s)` reproduces its samples. Pass
`generator=` (a `torch.Generator`) to draw everything from one private torch stream instead.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import numpy as np
import torch
import torch.nn as nn

from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils

REQUIRED_KEYS = ('ROI_PER_IMAGE', 'FG_RATIO', 'REG_FG_THRESH', 'CLS_FG_THRESH', 'CLS_BG_THRESH',
                 'CLS_BG_THRESH_LO', 'HARD_BG_RATIO', 'CLS_SCORE_TYPE')


class ProposalTargetLayer(nn.Module):
    """`forward(batch_dict)` -> targets_dict with rois, gt_of_rois, gt_iou_of_rois, roi_scores, roi_labels,
    reg_valid_mask, rcnn_cls_labels, each (B, ROI_PER_IMAGE, ...)."""

    def __init__(self, roi_sampler_cfg, generator: Optional[torch.Generator] = None):
        super().__init__()
        missing = [k for k in REQUIRED_KEYS if k not in roi_sampler_cfg]
        if missing:
            raise KeyError(f"ROI_HEAD.TARGET_CONFIG is missing {', '.join(missing)}")
        if roi_sampler_cfg.CLS_SCORE_TYPE not in ('cls', 'roi_iou'):
            raise ValueError(f"ROI_HEAD.TARGET_CONFIG.CLS_SCORE_TYPE must be 'cls' or 'roi_iou', "
                             f"got {roi_sampler_cfg.CLS_SCORE_TYPE!r}")
        self.roi_sampler_cfg = roi_sampler_cfg
        self.generator = generator

    # ------------------------------------------------------------------------------------------ targets
    def forward(self, batch_dict: dict) -> Dict[str, torch.Tensor]:
        cfg = self.roi_sampler_cfg
        rois, gt_of_rois, ious, scores, labels = self.sample_rois_for_rcnn(batch_dict)
        reg_valid_mask = (ious > cfg.REG_FG_THRESH).long()  # (B, M)
        if cfg.CLS_SCORE_TYPE == 'cls':
            cls_labels = (ious > cfg.CLS_FG_THRESH).long()
            cls_labels[(ious > cfg.CLS_BG_THRESH) & (ious < cfg.CLS_FG_THRESH)] = -1  # ignored
        else:  # 'roi_iou': 1 above fg, 0 below bg, linear in between
            lo, hi = cfg.CLS_BG_THRESH, cfg.CLS_FG_THRESH
            cls_labels = (ious > hi).float()
            between = (ious <= hi) & (ious >= lo)
            cls_labels[between] = (ious[between] - lo) / (hi - lo)
        return {'rois': rois, 'gt_of_rois': gt_of_rois, 'gt_iou_of_rois': ious, 'roi_scores': scores,
                'roi_labels': labels, 'reg_valid_mask': reg_valid_mask, 'rcnn_cls_labels': cls_labels}

    def sample_rois_for_rcnn(self, batch_dict: dict) -> Tuple[torch.Tensor, ...]:
        """rois (B, N, 7 + C), roi_scores/roi_labels (B, N), gt_boxes (B, G, 7 + C + 1) ->
        sampled rois (B, M, 7 + C), their gt (B, M, 7 + C + 1), IoUs, scores, labels (B, M)."""
        rois, roi_scores, roi_labels = batch_dict['rois'], batch_dict['roi_scores'], batch_dict['roi_labels']
        gt_boxes = batch_dict['gt_boxes']
        out = ([], [], [], [], [])
        for index in range(batch_dict['batch_size']):
            cur_gt = self._strip_padding(gt_boxes[index])  # (G', 7 + C + 1), at least one row
            if self.roi_sampler_cfg.get('SAMPLE_ROI_BY_EACH_CLASS', False):
                max_overlaps, gt_assignment = self.get_max_iou_with_same_class(
                    rois[index], roi_labels[index], cur_gt[:, 0:7], cur_gt[:, -1].long())
            else:
                iou3d = iou3d_nms_utils.boxes_iou3d_gpu(rois[index][:, 0:7], cur_gt[:, 0:7])  # (N, G')
                max_overlaps, gt_assignment = torch.max(iou3d, dim=1)
            sampled = self.subsample_rois(max_overlaps)  # (M,)
            for dst, value in zip(out, (rois[index][sampled], cur_gt[gt_assignment[sampled]],
                                        max_overlaps[sampled], roi_scores[index][sampled],
                                        roi_labels[index][sampled])):
                dst.append(value)
        return tuple(torch.stack(values, dim=0) for values in out)

    @staticmethod
    def _strip_padding(gt: torch.Tensor) -> torch.Tensor:
        """Drop trailing all-zero rows; a frame without gt gets one all-zero box (IoU 0 with every RoI)."""
        nonzero = (gt.sum(dim=-1) != 0).nonzero()
        if nonzero.numel() == 0:
            return gt.new_zeros((1, gt.shape[1]))
        return gt[:int(nonzero[-1, 0]) + 1]

    # ------------------------------------------------------------------------------------------ sampling
    def _permutation(self, n: int, device: torch.device) -> torch.Tensor:
        if self.generator is not None:
            return torch.randperm(n, generator=self.generator).to(device)
        return torch.from_numpy(np.random.permutation(n)).long().to(device)

    def _uniform_indices(self, n: int, count: int, device: torch.device) -> torch.Tensor:
        """`count` draws from 0..n-1 with replacement (fg-only frames), numpy stream as OpenPCDet."""
        if self.generator is not None:
            return torch.randint(0, n, (count,), generator=self.generator).to(device)
        return torch.from_numpy(np.floor(np.random.rand(count) * n)).long().to(device)

    def _randint(self, n: int, count: int, device: torch.device) -> torch.Tensor:
        return torch.randint(low=0, high=n, size=(count,), generator=self.generator).long().to(device)

    def subsample_rois(self, max_overlaps: torch.Tensor) -> torch.Tensor:
        """max_overlaps: (N,) -> indices (ROI_PER_IMAGE,), fg first, then hard bg, then easy bg."""
        cfg = self.roi_sampler_cfg
        fg_per_image = int(np.round(cfg.FG_RATIO * cfg.ROI_PER_IMAGE))
        fg_thresh = min(cfg.REG_FG_THRESH, cfg.CLS_FG_THRESH)
        fg_inds = (max_overlaps >= fg_thresh).nonzero().view(-1)
        easy_bg_inds = (max_overlaps < cfg.CLS_BG_THRESH_LO).nonzero().view(-1)
        hard_bg_inds = ((max_overlaps < cfg.REG_FG_THRESH) &
                        (max_overlaps >= cfg.CLS_BG_THRESH_LO)).nonzero().view(-1)
        num_fg, num_bg = fg_inds.numel(), hard_bg_inds.numel() + easy_bg_inds.numel()
        device = max_overlaps.device
        if num_fg == 0 and num_bg == 0:
            raise ValueError(f"ProposalTargetLayer: no RoI is fg or bg ({max_overlaps.numel()} RoIs); "
                             f"every frame needs at least one RoI")
        if num_bg == 0:  # fg only: ROI_PER_IMAGE fg with replacement
            return fg_inds[self._uniform_indices(num_fg, cfg.ROI_PER_IMAGE, device)]
        num_fg_kept = min(fg_per_image, num_fg)
        if num_fg > 0:
            fg_inds = fg_inds[self._permutation(num_fg, device)[:num_fg_kept]]
        bg_inds = self.sample_bg_inds(hard_bg_inds, easy_bg_inds, cfg.ROI_PER_IMAGE - num_fg_kept,
                                      cfg.HARD_BG_RATIO)
        return torch.cat((fg_inds, bg_inds), dim=0)

    def sample_bg_inds(self, hard_bg_inds: torch.Tensor, easy_bg_inds: torch.Tensor,
                       bg_rois_per_this_image: int, hard_bg_ratio: float) -> torch.Tensor:
        """Draw `bg_rois_per_this_image` bg indices with replacement, `hard_bg_ratio` of them hard
        (capped by how many hard ones exist); all from one kind when the other is absent."""
        num_hard, num_easy = hard_bg_inds.numel(), easy_bg_inds.numel()
        if num_hard > 0 and num_easy > 0:
            hard_count = min(int(bg_rois_per_this_image * hard_bg_ratio), num_hard)
        else:
            hard_count = bg_rois_per_this_image if num_hard > 0 else 0
        easy_count = bg_rois_per_this_image - hard_count
        parts = []
        if num_hard > 0:
            parts.append(hard_bg_inds[self._randint(num_hard, hard_count, hard_bg_inds.device)])
        if num_easy > 0:
            parts.append(easy_bg_inds[self._randint(num_easy, easy_count, easy_bg_inds.device)])
        return torch.cat(parts, dim=0)

    @staticmethod
    def get_max_iou_with_same_class(rois: torch.Tensor, roi_labels: torch.Tensor, gt_boxes: torch.Tensor,
                                    gt_labels: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Best IoU of each RoI (N, 7) with a gt box (G, 7) of its own label -> (N,), gt index (N,)."""
        max_overlaps = rois.new_zeros(rois.shape[0])
        gt_assignment = roi_labels.new_zeros(roi_labels.shape[0])
        for k in torch.unique(gt_labels).tolist():
            roi_mask, gt_mask = roi_labels == k, gt_labels == k
            if roi_mask.any() and gt_mask.any():
                iou3d = iou3d_nms_utils.boxes_iou3d_gpu(rois[roi_mask][:, 0:7], gt_boxes[gt_mask][:, 0:7])
                cur_max, cur_assign = torch.max(iou3d, dim=1)
                max_overlaps[roi_mask] = cur_max
                gt_assignment[roi_mask] = gt_mask.nonzero().view(-1)[cur_assign]
        return max_overlaps, gt_assignment
