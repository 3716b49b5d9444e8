"""CenterPoint (Yin et al. 2021) as OpenPCDet builds it: the SECOND chain with a CenterHead, whose
`final_box_dicts` are already NMS'ed, so post-processing only records recall."""
from __future__ import annotations

from .single_stage_detector import SingleStageDetector


class CenterPoint(SingleStageDetector):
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
