"""Anchor target assignment by nearest-axis BEV IoU, per class (OpenPCDet's `AxisAlignedTargetAssigner`).

For each sample and each anchor class: anchors with IoU >= matched_threshold to a gt of that class are
positive, those below unmatched_threshold negative, the rest ignored (-1); every gt's best anchor(s) are
force-matched. Labels are 1-based class indices into `class_names`.
"""
from __future__ import annotations

from typing import Dict, List, Sequence

import torch

from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils
from pcdet_trail.utils import box_utils


def _strip_padding(gt_boxes: torch.Tensor) -> torch.Tensor:
    """Drop trailing all-zero rows of a padded (M, C) gt tensor (keeps row 0, as OpenPCDet)."""
    nonzero = (gt_boxes.sum(dim=-1) != 0).nonzero()
    count = int(nonzero[-1, 0]) + 1 if nonzero.numel() > 0 else min(1, gt_boxes.shape[0])
    return gt_boxes[:count]


class AxisAlignedTargetAssigner(object):
    def __init__(self, model_cfg, class_names: Sequence[str], box_coder, match_height: bool = False):
        super().__init__()
        anchor_generator_cfg = model_cfg.ANCHOR_GENERATOR_CONFIG
        anchor_target_cfg = model_cfg.TARGET_ASSIGNER_CONFIG
        self.box_coder = box_coder
        self.match_height = match_height
        self.class_names = list(class_names)
        self.anchor_class_names = [config['class_name'] for config in anchor_generator_cfg]
        self.pos_fraction = anchor_target_cfg.POS_FRACTION if anchor_target_cfg.POS_FRACTION >= 0 else None
        self.sample_size = anchor_target_cfg.SAMPLE_SIZE
        self.norm_by_num_examples = anchor_target_cfg.NORM_BY_NUM_EXAMPLES
        self.matched_thresholds = {c['class_name']: c['matched_threshold'] for c in anchor_generator_cfg}
        self.unmatched_thresholds = {c['class_name']: c['unmatched_threshold'] for c in anchor_generator_cfg}
        self.use_multihead = model_cfg.get('USE_MULTIHEAD', False)

    def _class_index(self, name: str) -> int:
        """1-based index of an anchor class in `class_names` (0 if absent: no gt can match it)."""
        return self.class_names.index(name) + 1 if name in self.class_names else 0

    def assign_targets(self, all_anchors: List[torch.Tensor], gt_boxes_with_classes: torch.Tensor) -> Dict[str, torch.Tensor]:
        """all_anchors: per class (nz, ny, nx, ns, nr, 7 + C); gt_boxes_with_classes: (B, M, 7 + C + 1).

        Returns box_cls_labels (B, A) int32, box_reg_targets (B, A, code_size), reg_weights (B, A),
        with A the anchors of all classes in the head's order.
        """
        bbox_targets, cls_labels, reg_weights = [], [], []
        for k in range(gt_boxes_with_classes.shape[0]):
            cur = _strip_padding(gt_boxes_with_classes[k])
            cur_gt, cur_gt_classes = cur[:, :-1], cur[:, -1].int()
            target_list = []
            for anchor_class_name, anchors in zip(self.anchor_class_names, all_anchors):
                mask = cur_gt_classes == self._class_index(anchor_class_name)
                flat_anchors = self._flatten_anchors(anchors)
                target_list.append(self.assign_targets_single(
                    flat_anchors, cur_gt[mask], gt_classes=cur_gt_classes[mask],
                    matched_threshold=self.matched_thresholds[anchor_class_name],
                    unmatched_threshold=self.unmatched_thresholds[anchor_class_name],
                ))
            target_dict = self._merge_classes(target_list, all_anchors)
            bbox_targets.append(target_dict['box_reg_targets'])
            cls_labels.append(target_dict['box_cls_labels'])
            reg_weights.append(target_dict['reg_weights'])
        return {
            'box_cls_labels': torch.stack(cls_labels, dim=0),
            'box_reg_targets': torch.stack(bbox_targets, dim=0),
            'reg_weights': torch.stack(reg_weights, dim=0),
        }

    def _flatten_anchors(self, anchors: torch.Tensor) -> torch.Tensor:
        """(nz, ny, nx, ns, nr, D) -> (N, D) in the order the head's predictions use."""
        if self.use_multihead:
            anchors = anchors.permute(3, 4, 0, 1, 2, 5).contiguous()
        return anchors.reshape(-1, anchors.shape[-1])

    def _merge_classes(self, target_list: List[dict], all_anchors: List[torch.Tensor]) -> dict:
        """Interleave the per-class targets per BEV location (single head) or concatenate them (multihead)."""
        code_size = self.box_coder.code_size
        if self.use_multihead:
            return {
                'box_cls_labels': torch.cat([t['box_cls_labels'].view(-1) for t in target_list], dim=0),
                'box_reg_targets': torch.cat([t['box_reg_targets'].view(-1, code_size) for t in target_list], dim=0),
                'reg_weights': torch.cat([t['reg_weights'].view(-1) for t in target_list], dim=0),
            }
        feature_map_size = all_anchors[0].shape[:3]  # (nz, ny, nx)
        return {
            'box_cls_labels': torch.cat(
                [t['box_cls_labels'].view(*feature_map_size, -1) for t in target_list], dim=-1).view(-1),
            'box_reg_targets': torch.cat(
                [t['box_reg_targets'].view(*feature_map_size, -1, code_size) for t in target_list], dim=-2
            ).view(-1, code_size),
            'reg_weights': torch.cat(
                [t['reg_weights'].view(*feature_map_size, -1) for t in target_list], dim=-1).view(-1),
        }

    def _overlaps(self, anchors: torch.Tensor, gt_boxes: torch.Tensor) -> torch.Tensor:
        """(N, M) anchor-to-gt IoU: 3D rotated if MATCH_HEIGHT, else nearest-axis aligned BEV."""
        if self.match_height:
            return iou3d_nms_utils.boxes_iou3d_gpu(anchors[:, 0:7], gt_boxes[:, 0:7])
        return box_utils.boxes3d_nearest_bev_iou(anchors[:, 0:7], gt_boxes[:, 0:7])

    def _match(self, anchors: torch.Tensor, gt_boxes: torch.Tensor):
        """Best gt per anchor (index, IoU) and the force-matched anchors: each gt's best anchor(s)."""
        overlap = self._overlaps(anchors, gt_boxes)  # (N, M)
        anchor_to_gt_argmax = overlap.argmax(dim=1)  # (N,)
        anchor_to_gt_max = overlap.gather(1, anchor_to_gt_argmax[:, None])[:, 0]
        gt_to_anchor_max = overlap.max(dim=0)[0]  # (M,)
        gt_to_anchor_max = torch.where(gt_to_anchor_max == 0, torch.full_like(gt_to_anchor_max, -1),
                                       gt_to_anchor_max)  # a gt touching no anchor forces nothing
        anchors_with_max_overlap = (overlap == gt_to_anchor_max).nonzero()[:, 0]
        return anchor_to_gt_argmax, anchor_to_gt_max, anchors_with_max_overlap

    def assign_targets_single(self, anchors: torch.Tensor, gt_boxes: torch.Tensor, gt_classes: torch.Tensor,
                              matched_threshold: float = 0.6, unmatched_threshold: float = 0.45) -> dict:
        """anchors: (N, D), gt_boxes: (M, 7 + C), gt_classes: (M,) -> labels (N,), targets (N, code), weights (N,)."""
        num_anchors, device = anchors.shape[0], anchors.device
        labels = torch.full((num_anchors,), -1, dtype=torch.int32, device=device)
        has_gt = len(gt_boxes) > 0 and num_anchors > 0

        if has_gt:
            anchor_to_gt_argmax, anchor_to_gt_max, forced = self._match(anchors, gt_boxes)
            forced_classes = gt_classes[anchor_to_gt_argmax[forced]]
            labels[forced] = forced_classes
            pos_inds = anchor_to_gt_max >= matched_threshold
            labels[pos_inds] = gt_classes[anchor_to_gt_argmax[pos_inds]]
            bg_inds = (anchor_to_gt_max < unmatched_threshold).nonzero()[:, 0]
        else:
            bg_inds = torch.arange(num_anchors, device=device)

        if self.pos_fraction is not None:
            self._subsample(labels, bg_inds)
        elif not has_gt:
            labels[:] = 0
        else:
            labels[bg_inds] = 0
            labels[forced] = forced_classes  # a forced match survives a low IoU

        fg_inds = (labels > 0).nonzero()[:, 0]
        bbox_targets = anchors.new_zeros((num_anchors, self.box_coder.code_size))
        if has_gt and len(fg_inds) > 0:
            fg_gt_boxes = gt_boxes[anchor_to_gt_argmax[fg_inds], :]
            bbox_targets[fg_inds, :] = self.box_coder.encode_torch(fg_gt_boxes, anchors[fg_inds, :])

        reg_weights = anchors.new_zeros((num_anchors,))
        if self.norm_by_num_examples:
            reg_weights[labels > 0] = 1.0 / max(float((labels >= 0).sum()), 1.0)
        else:
            reg_weights[labels > 0] = 1.0
        return {'box_cls_labels': labels, 'box_reg_targets': bbox_targets, 'reg_weights': reg_weights}

    def _subsample(self, labels: torch.Tensor, bg_inds: torch.Tensor) -> None:
        """POS_FRACTION >= 0: keep at most pos_fraction * sample_size positives (random), then fill the
        sample with random negatives; in place on `labels`.

        OpenPCDet disables `labels[perm]` (indices into the positive list used as anchor indices, a slip);
        here the chosen positives themselves are disabled, which is what the sampling intends.
        """
        fg_inds = (labels > 0).nonzero()[:, 0]
        num_fg = int(self.pos_fraction * self.sample_size)
        if len(fg_inds) > num_fg:
            perm = torch.randperm(len(fg_inds), device=labels.device)
            labels[fg_inds[perm[:len(fg_inds) - num_fg]]] = -1
        num_bg = self.sample_size - int((labels > 0).sum())
        if len(bg_inds) > num_bg:
            enable = bg_inds[torch.randint(0, len(bg_inds), size=(num_bg,), device=labels.device)]
            labels[enable] = 0
