"""MeanVFE: a voxel's feature is the mean of its points (OpenPCDet's `MeanVFE`)."""
import torch

from .vfe_template import VFETemplate


class MeanVFE(VFETemplate):
    def __init__(self, model_cfg, num_point_features: int, **kwargs):
        super().__init__(model_cfg=model_cfg)
        self.num_point_features = num_point_features

    def get_output_feature_dim(self) -> int:
        return self.num_point_features

    def forward(self, batch_dict: dict, **kwargs) -> dict:
        """
        Args:
            batch_dict: voxels (num_voxels, max_points_per_voxel, C), voxel_num_points (num_voxels,)
        Returns:
            batch_dict with voxel_features (num_voxels, C)

        Like OpenPCDet, every row of a voxel is summed: voxelizers zero the unused rows, so this is the
        mean over the valid points; the count is clamped to 1 so an empty voxel gives zeros, not NaN.
        """
        voxels = batch_dict['voxels']
        voxel_num_points = batch_dict['voxel_num_points']
        _check_inputs(voxels, voxel_num_points, self.num_point_features)
        points_sum = voxels.sum(dim=1)  # (N, C)
        normalizer = torch.clamp_min(voxel_num_points.view(-1, 1), min=1.0).type_as(voxels)  # (N, 1)
        batch_dict['voxel_features'] = (points_sum / normalizer).contiguous()
        return batch_dict


def _check_inputs(voxels: torch.Tensor, voxel_num_points: torch.Tensor, num_features: int) -> None:
    if voxels.dim() != 3 or voxels.shape[-1] != num_features:
        raise ValueError(f"MeanVFE: batch_dict['voxels'] must be (num_voxels, max_points, {num_features}), "
                         f"got {tuple(voxels.shape)}")
    if voxel_num_points.shape != voxels.shape[:1]:
        raise ValueError(f"MeanVFE: batch_dict['voxel_num_points'] must be ({voxels.shape[0]},), "
                         f"got {tuple(voxel_num_points.shape)}")
