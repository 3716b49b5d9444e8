"""KITTI official evaluation on the CPU (OpenPCDet's `kitti_object_eval_python`).

Entry point: `eval.get_official_eval_result(gt_annos, dt_annos, current_classes)`.
"""
