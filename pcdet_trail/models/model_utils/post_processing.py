"""Detector post-processing (the logic of OpenPCDet's `Detector3DTemplate.post_processing` and
`generate_recall_record`), as functions the template calls with itself as `model`."""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch

from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils
from . import model_nms_utils


def _sample_predictions(batch_dict: dict, index: int):
    """Box and class predictions of sample `index`, from (B, N, ...) tensors or a flat list with batch_index."""
    box_preds_all = batch_dict['batch_box_preds']
    if batch_dict.get('batch_index', None) is not None:
        if box_preds_all.dim() != 2:
            raise ValueError(f"batch_box_preds must be (N, 7 + C) when batch_index is given, got {tuple(box_preds_all.shape)}")
        batch_mask = batch_dict['batch_index'] == index
    else:
        if box_preds_all.dim() != 3:
            raise ValueError(f"batch_box_preds must be (B, N, 7 + C), got {tuple(box_preds_all.shape)}")
        batch_mask = index
    box_preds = box_preds_all[batch_mask]
    cls_preds_all = batch_dict['batch_cls_preds']
    if isinstance(cls_preds_all, list):
        cls_preds = [x[batch_mask] for x in cls_preds_all]
    else:
        cls_preds = cls_preds_all[batch_mask]
    return box_preds, cls_preds


def _normalize(cls_preds, already_normalized: bool):
    if already_normalized:
        return cls_preds
    if isinstance(cls_preds, list):
        return [torch.sigmoid(x) for x in cls_preds]
    return torch.sigmoid(cls_preds)


def _multi_classes(model, batch_dict: dict, cls_preds, box_preds: torch.Tensor, post_process_cfg):
    """NMS per class (per head for multi-head outputs); labels mapped to 1-based class indices."""
    if not isinstance(cls_preds, list):
        cls_preds = [cls_preds]
        # OpenPCDet writes arange(1, num_class), one label short of its own assert; 1..num_class is meant
        multihead_label_mapping = [torch.arange(1, model.num_class + 1, device=cls_preds[0].device)]
    else:
        multihead_label_mapping = batch_dict['multihead_label_mapping']

    cur_start_idx = 0
    pred_scores, pred_labels, pred_boxes = [], [], []
    for cur_cls_preds, cur_label_mapping in zip(cls_preds, multihead_label_mapping):
        if cur_cls_preds.shape[1] != len(cur_label_mapping):
            raise ValueError(f"class scores have {cur_cls_preds.shape[1]} columns but the label mapping "
                             f"has {len(cur_label_mapping)} classes")
        cur_box_preds = box_preds[cur_start_idx: cur_start_idx + cur_cls_preds.shape[0]]
        cur_scores, cur_labels, cur_boxes = model_nms_utils.multi_classes_nms(
            cls_scores=cur_cls_preds, box_preds=cur_box_preds, nms_config=post_process_cfg.NMS_CONFIG,
            score_thresh=post_process_cfg.SCORE_THRESH
        )
        pred_scores.append(cur_scores)
        pred_labels.append(cur_label_mapping.to(cur_labels.device)[cur_labels])
        pred_boxes.append(cur_boxes)
        cur_start_idx += cur_cls_preds.shape[0]
    return torch.cat(pred_scores, dim=0), torch.cat(pred_labels, dim=0), torch.cat(pred_boxes, dim=0)


def _class_agnostic(batch_dict: dict, index: int, cls_preds: torch.Tensor, src_cls_preds: torch.Tensor,
                    box_preds: torch.Tensor, post_process_cfg):
    """Max over classes, one NMS for all; labels argmax + 1 (or the provided roi/pred labels)."""
    cls_scores, label_preds = torch.max(cls_preds, dim=-1)
    if batch_dict.get('has_class_labels', False):
        label_key = 'roi_labels' if 'roi_labels' in batch_dict else 'batch_pred_labels'
        label_preds = batch_dict[label_key][index]
    else:
        label_preds = label_preds + 1
    selected, selected_scores = model_nms_utils.class_agnostic_nms(
        box_scores=cls_scores, box_preds=box_preds, nms_config=post_process_cfg.NMS_CONFIG,
        score_thresh=post_process_cfg.SCORE_THRESH
    )
    if post_process_cfg.get('OUTPUT_RAW_SCORE', False):
        selected_scores = torch.max(src_cls_preds, dim=-1)[0][selected]
    return selected_scores, label_preds[selected], box_preds[selected]


def post_processing(model, batch_dict: dict) -> Tuple[List[Dict[str, torch.Tensor]], dict]:
    """Per sample: sigmoid (unless `cls_preds_normalized`), score filter, NMS as NMS_CONFIG says.

    Returns (pred_dicts, recall_dict); pred_dicts[i] = {'pred_boxes' (N, 7 + C), 'pred_scores' (N,),
    'pred_labels' (N,) 1-based}.
    """
    post_process_cfg = model.model_cfg.POST_PROCESSING
    recall_dict, pred_dicts = {}, []
    for index in range(batch_dict['batch_size']):
        box_preds, src_cls_preds = _sample_predictions(batch_dict, index)
        src_box_preds = box_preds
        if not isinstance(src_cls_preds, list) and src_cls_preds.shape[1] not in (1, model.num_class):
            raise ValueError(f"batch_cls_preds has {src_cls_preds.shape[1]} classes, expected 1 or {model.num_class}")
        cls_preds = _normalize(src_cls_preds, batch_dict.get('cls_preds_normalized', False))

        if post_process_cfg.NMS_CONFIG.MULTI_CLASSES_NMS:
            final_scores, final_labels, final_boxes = _multi_classes(
                model, batch_dict, cls_preds, box_preds, post_process_cfg)
        else:
            final_scores, final_labels, final_boxes = _class_agnostic(
                batch_dict, index, cls_preds, src_cls_preds, box_preds, post_process_cfg)

        recall_dict = generate_recall_record(
            box_preds=final_boxes if 'rois' not in batch_dict else src_box_preds,
            recall_dict=recall_dict, batch_index=index, data_dict=batch_dict,
            thresh_list=post_process_cfg.RECALL_THRESH_LIST
        )
        pred_dicts.append({'pred_boxes': final_boxes, 'pred_scores': final_scores, 'pred_labels': final_labels})
    return pred_dicts, recall_dict


def _strip_gt_padding(gt_boxes: torch.Tensor) -> torch.Tensor:
    """Drop trailing all-zero rows of (M, C) padded gt boxes."""
    nonzero = (gt_boxes.sum(dim=-1) != 0).nonzero()
    return gt_boxes[:int(nonzero[-1, 0]) + 1] if nonzero.numel() > 0 else gt_boxes[:0]


def generate_recall_record(box_preds: torch.Tensor, recall_dict: dict, batch_index: int,
                           data_dict: Optional[dict] = None, thresh_list: Sequence[float] = ()) -> dict:
    """Accumulate `gt`, `roi_<t>`, `rcnn_<t>`: gt boxes of sample `batch_index` recalled at 3D IoU > t
    by `box_preds` (and by `data_dict['rois']` when present)."""
    if data_dict is None or 'gt_boxes' not in data_dict:
        return recall_dict
    rois = data_dict['rois'][batch_index] if 'rois' in data_dict else None
    if len(recall_dict) == 0:
        recall_dict = {'gt': 0}
        for cur_thresh in thresh_list:
            recall_dict['roi_%s' % str(cur_thresh)] = 0
            recall_dict['rcnn_%s' % str(cur_thresh)] = 0

    cur_gt = _strip_gt_padding(data_dict['gt_boxes'][batch_index])
    if cur_gt.shape[0] == 0:
        return recall_dict

    iou3d_rcnn = iou3d_nms_utils.boxes_iou3d_gpu(box_preds[:, 0:7], cur_gt[:, 0:7]) if box_preds.shape[0] > 0 else None
    iou3d_roi = iou3d_nms_utils.boxes_iou3d_gpu(rois[:, 0:7], cur_gt[:, 0:7]) if rois is not None and rois.shape[0] > 0 else None
    for cur_thresh in thresh_list:
        if iou3d_rcnn is not None:
            recall_dict['rcnn_%s' % str(cur_thresh)] += int((iou3d_rcnn.max(dim=0)[0] > cur_thresh).sum().item())
        if iou3d_roi is not None:
            recall_dict['roi_%s' % str(cur_thresh)] += int((iou3d_roi.max(dim=0)[0] > cur_thresh).sum().item())
    recall_dict['gt'] += cur_gt.shape[0]
    return recall_dict
