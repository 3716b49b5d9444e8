"""Score filtering + rotated NMS as configured by `NMS_CONFIG` (OpenPCDet's `model_nms_utils`).

NMS_CONFIG keys: NMS_TYPE (a function of `iou3d_nms_utils`, e.g. nms_gpu = rotated BEV NMS,
nms_normal_gpu = axis-aligned), NMS_THRESH, NMS_PRE_MAXSIZE, NMS_POST_MAXSIZE.
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import torch

from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils
from pcdet_trail.utils.errors import ConfigError


def _nms_function(nms_type: str):
    nms_fn = getattr(iou3d_nms_utils, nms_type, None)
    if nms_fn is None or not callable(nms_fn):
        raise ConfigError(f"NMS_CONFIG.NMS_TYPE '{nms_type}' is not an NMS of pcdet_trail.ops.iou3d_nms."
                          f"iou3d_nms_utils (use nms_gpu or nms_normal_gpu)")
    return nms_fn


def _topk_then_nms(box_scores: torch.Tensor, box_preds: torch.Tensor, nms_config) -> torch.Tensor:
    """Indices into `box_scores` kept by: top NMS_PRE_MAXSIZE by score -> NMS -> first NMS_POST_MAXSIZE."""
    if box_scores.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=box_scores.device)
    box_scores_nms, indices = torch.topk(box_scores, k=min(nms_config.NMS_PRE_MAXSIZE, box_scores.shape[0]))
    keep_idx, _ = _nms_function(nms_config.NMS_TYPE)(
        box_preds[indices][:, 0:7], box_scores_nms, nms_config.NMS_THRESH,
        max_keep=nms_config.NMS_POST_MAXSIZE, **nms_config
    )
    return indices[keep_idx[:nms_config.NMS_POST_MAXSIZE]]


def class_agnostic_nms(box_scores: torch.Tensor, box_preds: torch.Tensor, nms_config,
                       score_thresh: Optional[float] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """box_scores: (N,), box_preds: (N, 7 + C) -> (selected indices (K,), their scores (K,))."""
    src_box_scores = box_scores
    scores_mask = None
    if score_thresh is not None:
        scores_mask = box_scores >= score_thresh
        box_scores = box_scores[scores_mask]
        box_preds = box_preds[scores_mask]

    selected = _topk_then_nms(box_scores, box_preds, nms_config)
    if scores_mask is not None:
        selected = scores_mask.nonzero().view(-1)[selected]
    return selected, src_box_scores[selected]


def multi_classes_nms(cls_scores: torch.Tensor, box_preds: torch.Tensor, nms_config,
                      score_thresh: Optional[float] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """NMS per class column. cls_scores: (N, K), box_preds: (N, 7 + C) ->
    scores (M,), labels (M,) 0-based column index, boxes (M, 7 + C), grouped by class."""
    pred_scores, pred_labels, pred_boxes = [], [], []
    for k in range(cls_scores.shape[1]):
        if score_thresh is not None:
            scores_mask = cls_scores[:, k] >= score_thresh
            box_scores = cls_scores[scores_mask, k]
            cur_box_preds = box_preds[scores_mask]
        else:
            box_scores = cls_scores[:, k]
            cur_box_preds = box_preds
        selected = _topk_then_nms(box_scores, cur_box_preds, nms_config)
        pred_scores.append(box_scores[selected])
        pred_labels.append(torch.full((len(selected),), k, dtype=torch.long, device=cls_scores.device))
        pred_boxes.append(cur_box_preds[selected])
    return torch.cat(pred_scores, dim=0), torch.cat(pred_labels, dim=0), torch.cat(pred_boxes, dim=0)


def class_specific_nms(box_scores: torch.Tensor, box_preds: torch.Tensor, box_labels: torch.Tensor, nms_config,
                       score_thresh: Optional[Union[float, list]] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """NMS per label k with per-class lists NMS_THRESH[k], NMS_PRE_MAXSIZE[k], NMS_POST_MAXSIZE[k].
    box_labels are 0-based. Returns (selected indices, their scores), grouped by class.

    NMS_POST_MAXSIZE[k] is applied here; OpenPCDet passes it as a keyword its nms_gpu ignores.
    """
    nms_fn = iou3d_nms_utils.nms_gpu
    selected = []
    for k in range(len(nms_config.NMS_THRESH)):
        curr_mask = box_labels == k
        if isinstance(score_thresh, float):
            curr_mask &= box_scores > score_thresh
        elif isinstance(score_thresh, (list, tuple)):
            curr_mask &= box_scores > score_thresh[k]
        curr_idx = curr_mask.nonzero()[:, 0]
        if curr_idx.numel() == 0:
            continue
        keep_idx, _ = nms_fn(box_preds[curr_mask][:, 0:7], box_scores[curr_mask], thresh=nms_config.NMS_THRESH[k],
                             pre_maxsize=nms_config.NMS_PRE_MAXSIZE[k],
                             max_keep=nms_config.NMS_POST_MAXSIZE[k])
        selected.append(curr_idx[keep_idx[:nms_config.NMS_POST_MAXSIZE[k]]])
    selected = torch.cat(selected) if selected else torch.zeros(0, dtype=torch.long, device=box_scores.device)
    return selected, box_scores[selected]
