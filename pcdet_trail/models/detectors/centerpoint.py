"""CenterPoint (Yin et al. 2021) as OpenPCDet builds it: the SECOND chain with a CenterHead, whose
`final_box_dicts` are already NMS'ed, so post-processing only records recall."""
from __future__ import annotations

from typing import Tuple

import torch

from .detector3d_template import Detector3DTemplate


class CenterPoint(Detector3DTemplate):
    def __init__(self, model_cfg, num_class: int, dataset):
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        self.module_list = self.build_networks()

    def forward(self, batch_dict: dict):
        """Training: ({'loss': loss}, tb_dict, disp_dict); eval: (pred_dicts, recall_dict)."""
        for cur_module in self.module_list:
            batch_dict = cur_module(batch_dict)
        if self.training:
            loss, tb_dict, disp_dict = self.get_training_loss()
            return {'loss': loss}, tb_dict, disp_dict
        return self.post_processing(batch_dict)

    def get_training_loss(self) -> Tuple[torch.Tensor, dict, dict]:
        loss_rpn, tb_dict = self.dense_head.get_loss()
        tb_dict = {'loss_rpn': loss_rpn.item(), **tb_dict}
        return loss_rpn, tb_dict, {}

    def post_processing(self, batch_dict: dict):
        """The head's `final_box_dicts` and the recall record over them."""
        post_process_cfg = self.model_cfg.POST_PROCESSING
        final_pred_dict = batch_dict['final_box_dicts']
        recall_dict = {}
        for index in range(batch_dict['batch_size']):
            recall_dict = self.generate_recall_record(
                box_preds=final_pred_dict[index]['pred_boxes'], recall_dict=recall_dict, batch_index=index,
                data_dict=batch_dict, thresh_list=post_process_cfg.RECALL_THRESH_LIST
            )
        return final_pred_dict, recall_dict
