"""Rotated 3D IoU and NMS (OpenPCDet `pcdet.ops.iou3d_nms`)."""
