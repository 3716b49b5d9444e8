"""Points-in-boxes and RoI-aware pooling (OpenPCDet `pcdet.ops.roiaware_pool3d`)."""
