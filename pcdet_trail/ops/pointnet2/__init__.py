"""PointNet++ ops (OpenPCDet `pcdet.ops.pointnet2`): padded-batch and stacked-batch variants."""
