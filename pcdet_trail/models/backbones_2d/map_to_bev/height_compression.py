"""HeightCompression: stack the z layers of the sparse 3D output into BEV channels (OpenPCDet's)."""
import torch.nn as nn
from pcdet_trail.utils.errors import ConfigError


class HeightCompression(nn.Module):
    def __init__(self, model_cfg, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        if 'NUM_BEV_FEATURES' not in model_cfg:
            raise ConfigError("HeightCompression: MODEL.MAP_TO_BEV.NUM_BEV_FEATURES is required (e.g. 256)")
        self.num_bev_features = model_cfg['NUM_BEV_FEATURES']

    def forward(self, batch_dict: dict) -> dict:
        """
        Args:
            batch_dict: encoded_spconv_tensor (sparse, C channels, spatial [D, H, W]), encoded_spconv_tensor_stride
        Returns:
            batch_dict with spatial_features (B, C * D, H, W), channel c * D + d, and spatial_features_stride
        """
        spatial_features = batch_dict['encoded_spconv_tensor'].dense()  # (B, C, D, H, W)
        n, c, d, h, w = spatial_features.shape
        if c * d != self.num_bev_features:
            raise ConfigError(f"HeightCompression: the 3D backbone gives C * D = {c} * {d} = {c * d} BEV channels but "
                              f"MAP_TO_BEV.NUM_BEV_FEATURES is {self.num_bev_features} (check POINT_CLOUD_RANGE z "
                              f"and VOXEL_SIZE z: the shipped cfgs use 40 z voxels, giving D = 2)")
        batch_dict['spatial_features'] = spatial_features.reshape(n, c * d, h, w)
        batch_dict['spatial_features_stride'] = batch_dict['encoded_spconv_tensor_stride']
        return batch_dict
