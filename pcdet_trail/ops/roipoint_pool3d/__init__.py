"""RoI point pooling (OpenPCDet `pcdet.ops.roipoint_pool3d`)."""
