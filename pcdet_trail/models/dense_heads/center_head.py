"""CenterPoint's dense head (OpenPCDet's `CenterHead`): a shared conv, one `SeparateHead` per class group,
Gaussian heatmap targets, focal + L1 losses, peak decoding and NMS."""
from __future__ import annotations

import copy
from functools import partial
from typing import Dict, List, Sequence, Tuple

import torch
import torch.nn as nn
from torch.nn.init import kaiming_normal_

from pcdet_trail.utils import loss_utils
from pcdet_trail.utils.errors import ConfigError
from ..model_utils import centernet_utils, model_nms_utils


class SeparateHead(nn.Module):
    """One small conv tower per output (`center`, `center_z`, `dim`, `rot`, [`vel`], `hm`), in dict order."""

    def __init__(self, input_channels: int, sep_head_dict: dict, init_bias: float = -2.19, use_bias: bool = False,
                 norm_func=None):
        super().__init__()
        self.sep_head_dict = sep_head_dict
        for cur_name in self.sep_head_dict:
            output_channels = self.sep_head_dict[cur_name]['out_channels']
            num_conv = self.sep_head_dict[cur_name]['num_conv']
            fc_list = []
            for _ in range(num_conv - 1):
                fc_list.append(nn.Sequential(
                    nn.Conv2d(input_channels, input_channels, kernel_size=3, stride=1, padding=1, bias=use_bias),
                    nn.BatchNorm2d(input_channels) if norm_func is None else norm_func(input_channels),
                    nn.ReLU()
                ))
            fc_list.append(nn.Conv2d(input_channels, output_channels, kernel_size=3, stride=1, padding=1, bias=True))
            fc = nn.Sequential(*fc_list)
            if 'hm' in cur_name:
                fc[-1].bias.data.fill_(init_bias)
            else:
                for m in fc.modules():
                    if isinstance(m, nn.Conv2d):
                        kaiming_normal_(m.weight.data)
                        if m.bias is not None:
                            nn.init.constant_(m.bias, 0)
            self.__setattr__(cur_name, fc)

    def forward(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        return {cur_name: self.__getattr__(cur_name)(x) for cur_name in self.sep_head_dict}


class CenterHead(nn.Module):
    def __init__(self, model_cfg, input_channels: int, num_class: int, class_names: Sequence[str], grid_size,
                 point_cloud_range, voxel_size, predict_boxes_when_training=True, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_class = num_class
        self.grid_size = grid_size
        self.point_cloud_range = point_cloud_range
        self.voxel_size = voxel_size
        self.feature_map_stride = self.model_cfg.TARGET_ASSIGNER_CONFIG.get('FEATURE_MAP_STRIDE', None)

        self.class_names = list(class_names)
        self.class_names_each_head = []
        class_id_mapping_each_head = []
        for cur_class_names in self.model_cfg.CLASS_NAMES_EACH_HEAD:
            names = [x for x in cur_class_names if x in self.class_names]
            self.class_names_each_head.append(names)
            class_id_mapping_each_head.append(torch.tensor([self.class_names.index(x) for x in names], dtype=torch.long))
        total_classes = sum(len(x) for x in self.class_names_each_head)
        if total_classes != len(self.class_names):
            raise ConfigError(f"DENSE_HEAD.CLASS_NAMES_EACH_HEAD {self.class_names_each_head} must cover "
                              f"CLASS_NAMES {self.class_names} exactly once")
        for i, mapping in enumerate(class_id_mapping_each_head):
            self.register_buffer(f'_class_id_mapping_{i}', mapping, persistent=False)

        norm_func = partial(nn.BatchNorm2d, eps=self.model_cfg.get('BN_EPS', 1e-5),
                            momentum=self.model_cfg.get('BN_MOM', 0.1))
        use_bias = self.model_cfg.get('USE_BIAS_BEFORE_NORM', False)
        self.shared_conv = nn.Sequential(
            nn.Conv2d(input_channels, self.model_cfg.SHARED_CONV_CHANNEL, 3, stride=1, padding=1, bias=use_bias),
            norm_func(self.model_cfg.SHARED_CONV_CHANNEL),
            nn.ReLU(),
        )

        self.heads_list = nn.ModuleList()
        self.separate_head_cfg = self.model_cfg.SEPARATE_HEAD_CFG
        for cur_class_names in self.class_names_each_head:
            cur_head_dict = copy.deepcopy(self.separate_head_cfg.HEAD_DICT)
            cur_head_dict['hm'] = dict(out_channels=len(cur_class_names), num_conv=self.model_cfg.NUM_HM_CONV)
            self.heads_list.append(SeparateHead(
                input_channels=self.model_cfg.SHARED_CONV_CHANNEL, sep_head_dict=cur_head_dict, init_bias=-2.19,
                use_bias=use_bias, norm_func=norm_func,
            ))
        self.predict_boxes_when_training = predict_boxes_when_training
        self.forward_ret_dict = {}
        self.build_losses()

    @property
    def class_id_mapping_each_head(self) -> List[torch.Tensor]:
        """Per head: 0-based global class index of each of its classes."""
        return [getattr(self, f'_class_id_mapping_{i}') for i in range(len(self.class_names_each_head))]

    def build_losses(self) -> None:
        self.add_module('hm_loss_func', loss_utils.FocalLossCenterNet())
        self.add_module('reg_loss_func', loss_utils.RegLossCenterNet())

    # --------------------------------------------------------------------------------------- targets
    def assign_target_of_single_head(self, num_classes: int, gt_boxes: torch.Tensor, feature_map_size,
                                     feature_map_stride: int, num_max_objs: int = 500, gaussian_overlap: float = 0.1,
                                     min_radius: int = 2):
        """gt_boxes: (N, 7 + C + 1) with head-local 1-based class last; feature_map_size: [x, y] (W, H).

        Returns heatmap (num_classes, H, W), ret_boxes (num_max_objs, 8 + C) [dx, dy offsets, z, log dims,
        cos, sin, extra], inds (num_max_objs,) flat y * W + x, mask (num_max_objs,), ret_boxes_src
        (num_max_objs, 7 + C + 1).
        """
        width, height = int(feature_map_size[0]), int(feature_map_size[1])
        heatmap = gt_boxes.new_zeros(num_classes, height, width)
        ret_boxes = gt_boxes.new_zeros((num_max_objs, gt_boxes.shape[-1]))
        inds = gt_boxes.new_zeros(num_max_objs).long()
        mask = gt_boxes.new_zeros(num_max_objs).long()
        ret_boxes_src = gt_boxes.new_zeros(num_max_objs, gt_boxes.shape[-1])
        gt_boxes = gt_boxes[:num_max_objs]  # objects beyond NUM_MAX_OBJS get no target
        num = gt_boxes.shape[0]
        ret_boxes_src[:num] = gt_boxes
        if num == 0:
            return heatmap, ret_boxes, inds, mask, ret_boxes_src

        x, y, z = gt_boxes[:, 0], gt_boxes[:, 1], gt_boxes[:, 2]
        coord_x = (x - self.point_cloud_range[0]) / self.voxel_size[0] / feature_map_stride
        coord_y = (y - self.point_cloud_range[1]) / self.voxel_size[1] / feature_map_stride
        coord_x = torch.clamp(coord_x, min=0, max=width - 0.5)  # int() of the clamp stays inside the map
        coord_y = torch.clamp(coord_y, min=0, max=height - 0.5)
        center = torch.stack((coord_x, coord_y), dim=-1)  # (N, 2)
        center_int = center.int()
        center_int_float = center_int.float()

        dx = gt_boxes[:, 3] / self.voxel_size[0] / feature_map_stride
        dy = gt_boxes[:, 4] / self.voxel_size[1] / feature_map_stride
        radius = centernet_utils.gaussian_radius(dx, dy, min_overlap=gaussian_overlap)
        radius = torch.clamp_min(radius.int(), min=min_radius)

        valid = (dx > 0) & (dy > 0)  # (N,)
        cls_ids = (gt_boxes[:, -1] - 1).long()
        centernet_utils.draw_gaussians_to_heatmap(heatmap, cls_ids[valid], center[valid], radius[valid])

        inds[:num] = torch.where(valid, center_int[:, 1].long() * width + center_int[:, 0].long(), 0)
        mask[:num] = valid.long()
        targets = torch.cat([
            center - center_int_float, z[:, None], gt_boxes[:, 3:6].log(),
            torch.cos(gt_boxes[:, 6:7]), torch.sin(gt_boxes[:, 6:7]), gt_boxes[:, 7:-1],
        ], dim=-1)  # (N, 8 + C)
        ret_boxes[:num] = torch.where(valid[:, None], targets, torch.zeros_like(targets))
        return heatmap, ret_boxes, inds, mask, ret_boxes_src

    def _head_boxes(self, gt_boxes: torch.Tensor, head_class_names: Sequence[str]) -> torch.Tensor:
        """Rows of (M, 7 + C + 1) whose class is in this head, in order, class relabelled 1-based in the head."""
        to_local = torch.zeros(len(self.class_names) + 1, dtype=torch.long, device=gt_boxes.device)
        for local, name in enumerate(head_class_names):
            to_local[self.class_names.index(name) + 1] = local + 1
        classes = gt_boxes[:, -1].long().clamp(min=0, max=len(self.class_names))
        local = to_local[classes]  # 0 for padding and other heads' classes
        keep = local > 0
        return torch.cat([gt_boxes[keep, :-1], local[keep, None].to(gt_boxes.dtype)], dim=-1)

    def assign_targets(self, gt_boxes: torch.Tensor, feature_map_size=None, **kwargs) -> dict:
        """gt_boxes: (B, M, 7 + C + 1); feature_map_size: [H, W]. Returns lists (one entry per head) of
        heatmaps (B, n_cls, H, W), target_boxes (B, max_objs, 8 + C), inds, masks, target_boxes_src."""
        feature_map_size = list(feature_map_size)[::-1]  # [H, W] -> [x, y]
        cfg = self.model_cfg.TARGET_ASSIGNER_CONFIG
        ret_dict = {key: [] for key in ('heatmaps', 'target_boxes', 'inds', 'masks', 'heatmap_masks',
                                        'target_boxes_src')}
        for cur_class_names in self.class_names_each_head:
            per_sample = [self.assign_target_of_single_head(
                num_classes=len(cur_class_names), gt_boxes=self._head_boxes(gt_boxes[bs_idx], cur_class_names),
                feature_map_size=feature_map_size, feature_map_stride=cfg.FEATURE_MAP_STRIDE,
                num_max_objs=cfg.NUM_MAX_OBJS, gaussian_overlap=cfg.GAUSSIAN_OVERLAP, min_radius=cfg.MIN_RADIUS,
            ) for bs_idx in range(gt_boxes.shape[0])]
            for key, pos in (('heatmaps', 0), ('target_boxes', 1), ('inds', 2), ('masks', 3), ('target_boxes_src', 4)):
                ret_dict[key].append(torch.stack([item[pos] for item in per_sample], dim=0))
        return ret_dict

    # ---------------------------------------------------------------------------------------- losses
    def sigmoid(self, x: torch.Tensor) -> torch.Tensor:
        return torch.clamp(x.sigmoid(), min=1e-4, max=1 - 1e-4)

    def get_loss(self) -> Tuple[torch.Tensor, dict]:
        """Sum over heads of cls_weight * focal(hm) + loc_weight * sum(code_weights * L1); tb keys
        hm_loss_head_<i>, loc_loss_head_<i>, rpn_loss."""
        if 'target_dicts' not in self.forward_ret_dict:
            raise RuntimeError("CenterHead.get_loss() needs a forward pass in training mode "
                               "(with batch_dict['gt_boxes']) first")
        pred_dicts = self.forward_ret_dict['pred_dicts']
        target_dicts = self.forward_ret_dict['target_dicts']
        loss_weights = self.model_cfg.LOSS_CONFIG.LOSS_WEIGHTS
        tb_dict, loss = {}, 0
        for idx, pred_dict in enumerate(pred_dicts):
            hm_pred = self.sigmoid(pred_dict['hm'])
            hm_loss = self.hm_loss_func(hm_pred, target_dicts['heatmaps'][idx]) * loss_weights['cls_weight']

            pred_boxes = torch.cat([pred_dict[name] for name in self.separate_head_cfg.HEAD_ORDER], dim=1)
            reg_loss = self.reg_loss_func(pred_boxes, target_dicts['masks'][idx], target_dicts['inds'][idx],
                                          target_dicts['target_boxes'][idx])  # (code,)
            loc_loss = (reg_loss * reg_loss.new_tensor(loss_weights['code_weights'])).sum()
            loc_loss = loc_loss * loss_weights['loc_weight']

            loss = loss + hm_loss + loc_loss
            tb_dict['hm_loss_head_%d' % idx] = hm_loss.item()
            tb_dict['loc_loss_head_%d' % idx] = loc_loss.item()
        tb_dict['rpn_loss'] = loss.item()
        return loss, tb_dict

    # -------------------------------------------------------------------------------------- decoding
    def _nms_one(self, final_dict: dict, post_process_cfg) -> Tuple[torch.Tensor, torch.Tensor]:
        nms_config = post_process_cfg.NMS_CONFIG
        if nms_config.NMS_TYPE == 'class_specific_nms':
            return model_nms_utils.class_specific_nms(
                box_scores=final_dict['pred_scores'], box_preds=final_dict['pred_boxes'],
                box_labels=final_dict['pred_labels'], nms_config=nms_config,
                score_thresh=nms_config.get('SCORE_THRESH', None))
        return model_nms_utils.class_agnostic_nms(
            box_scores=final_dict['pred_scores'], box_preds=final_dict['pred_boxes'], nms_config=nms_config,
            score_thresh=None)

    def generate_predicted_boxes(self, batch_size: int, pred_dicts: List[dict]) -> List[dict]:
        """Per sample {'pred_boxes' (N, 7 or 9), 'pred_scores' (N,), 'pred_labels' (N,) 1-based}, after
        top-k (MAX_OBJ_PER_SAMPLE), centre-range and SCORE_THRESH filters and NMS, heads concatenated."""
        post_process_cfg = self.model_cfg.POST_PROCESSING
        post_center_limit_range = torch.tensor(post_process_cfg.POST_CENTER_LIMIT_RANGE, dtype=torch.float32)
        ret_dict = [{'pred_boxes': [], 'pred_scores': [], 'pred_labels': []} for _ in range(batch_size)]
        for idx, pred_dict in enumerate(pred_dicts):
            final_pred_dicts = centernet_utils.decode_bbox_from_heatmap(
                heatmap=pred_dict['hm'].sigmoid(), rot_cos=pred_dict['rot'][:, 0:1], rot_sin=pred_dict['rot'][:, 1:2],
                center=pred_dict['center'], center_z=pred_dict['center_z'], dim=pred_dict['dim'].exp(),
                vel=pred_dict['vel'] if 'vel' in self.separate_head_cfg.HEAD_ORDER else None,
                iou=(pred_dict['iou'] + 1) * 0.5 if 'iou' in pred_dict else None,
                point_cloud_range=self.point_cloud_range, voxel_size=self.voxel_size,
                feature_map_stride=self.feature_map_stride, K=post_process_cfg.MAX_OBJ_PER_SAMPLE,
                circle_nms=(post_process_cfg.NMS_CONFIG.NMS_TYPE == 'circle_nms'),
                score_thresh=post_process_cfg.SCORE_THRESH, post_center_limit_range=post_center_limit_range,
            )
            mapping = self.class_id_mapping_each_head[idx]
            for k, final_dict in enumerate(final_pred_dicts):
                final_dict['pred_labels'] = mapping.to(final_dict['pred_labels'].device)[final_dict['pred_labels'].long()]
                if post_process_cfg.get('USE_IOU_TO_RECTIFY_SCORE', False) and 'pred_iou' in final_dict:
                    pred_iou = torch.clamp(final_dict['pred_iou'], min=0, max=1.0)
                    rectifier = final_dict['pred_scores'].new_tensor(post_process_cfg.IOU_RECTIFIER)[final_dict['pred_labels']]
                    final_dict['pred_scores'] = torch.pow(final_dict['pred_scores'], 1 - rectifier) * torch.pow(pred_iou, rectifier)
                selected, selected_scores = self._nms_one(final_dict, post_process_cfg)
                ret_dict[k]['pred_boxes'].append(final_dict['pred_boxes'][selected])
                ret_dict[k]['pred_scores'].append(selected_scores)
                ret_dict[k]['pred_labels'].append(final_dict['pred_labels'][selected])

        for k in range(batch_size):
            ret_dict[k]['pred_boxes'] = torch.cat(ret_dict[k]['pred_boxes'], dim=0)
            ret_dict[k]['pred_scores'] = torch.cat(ret_dict[k]['pred_scores'], dim=0)
            ret_dict[k]['pred_labels'] = torch.cat(ret_dict[k]['pred_labels'], dim=0) + 1
        return ret_dict

    @staticmethod
    def reorder_rois_for_refining(batch_size: int, pred_dicts: List[dict]):
        """Pad per-sample predictions into rois (B, R, 7 + C), roi_scores (B, R), roi_labels (B, R)."""
        num_max_rois = max(1, max(len(cur_dict['pred_boxes']) for cur_dict in pred_dicts))
        pred_boxes = pred_dicts[0]['pred_boxes']
        rois = pred_boxes.new_zeros((batch_size, num_max_rois, pred_boxes.shape[-1]))
        roi_scores = pred_boxes.new_zeros((batch_size, num_max_rois))
        roi_labels = pred_boxes.new_zeros((batch_size, num_max_rois)).long()
        for bs_idx in range(batch_size):
            num_boxes = len(pred_dicts[bs_idx]['pred_boxes'])
            rois[bs_idx, :num_boxes, :] = pred_dicts[bs_idx]['pred_boxes']
            roi_scores[bs_idx, :num_boxes] = pred_dicts[bs_idx]['pred_scores']
            roi_labels[bs_idx, :num_boxes] = pred_dicts[bs_idx]['pred_labels']
        return rois, roi_scores, roi_labels

    def forward(self, data_dict: dict) -> dict:
        """Reads `spatial_features_2d` (B, C, H, W); training: targets from `gt_boxes`; eval: writes
        `final_box_dicts` (or rois/roi_scores/roi_labels when a second stage needs boxes)."""
        spatial_features_2d = data_dict['spatial_features_2d']
        x = self.shared_conv(spatial_features_2d)
        pred_dicts = [head(x) for head in self.heads_list]

        if self.training:
            if 'gt_boxes' not in data_dict:
                raise KeyError("CenterHead in training mode needs batch_dict['gt_boxes'] (B, M, 8)")
            self.forward_ret_dict['target_dicts'] = self.assign_targets(
                data_dict['gt_boxes'], feature_map_size=spatial_features_2d.size()[2:],
                feature_map_stride=data_dict.get('spatial_features_2d_strides', None)
            )
        self.forward_ret_dict['pred_dicts'] = pred_dicts

        if not self.training or self.predict_boxes_when_training:
            pred_dicts = self.generate_predicted_boxes(data_dict['batch_size'], pred_dicts)
            if self.predict_boxes_when_training:
                rois, roi_scores, roi_labels = self.reorder_rois_for_refining(data_dict['batch_size'], pred_dicts)
                data_dict['rois'] = rois
                data_dict['roi_scores'] = roi_scores
                data_dict['roi_labels'] = roi_labels
                data_dict['has_class_labels'] = True
            else:
                data_dict['final_box_dicts'] = pred_dicts
        return data_dict
