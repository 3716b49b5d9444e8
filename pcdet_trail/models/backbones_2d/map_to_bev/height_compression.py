"""HeightCompression: stack the z layers of the sparse 3D output into BEV channels (OpenPCDet's).

The BEV map is scattered straight into its final memory layout (no permuted copy of the map, forward or
backward): contiguous (B, C * D, H, W) by default, or `torch.channels_last` (memory order (B, H, W, C, D)) when
the BEV backbone will run channels_last, i.e. cfg `CHANNELS_LAST` (not in OpenPCDet) True, or unset and the
forward runs in low precision on the CPU (`engine.amp.low_precision_active`, BaseBEVBackbone's own default).
The values are the same in both layouts; only where they sit in memory differs.
"""
from typing import Optional

import torch
import torch.nn as nn

from pcdet_trail.ops.spconv.sparse_tensor import scatter_rows
from pcdet_trail.utils.errors import ConfigError


class HeightCompression(nn.Module):
    def __init__(self, model_cfg, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        if 'NUM_BEV_FEATURES' not in model_cfg:
            raise ConfigError("HeightCompression: MODEL.MAP_TO_BEV.NUM_BEV_FEATURES is required (e.g. 256)")
        self.num_bev_features = model_cfg['NUM_BEV_FEATURES']
        self.channels_last: Optional[bool] = model_cfg.get('CHANNELS_LAST', None)

    def use_channels_last(self, features: torch.Tensor) -> bool:
        if self.channels_last is not None:
            return bool(self.channels_last)
        from pcdet_trail.engine.amp import low_precision_active

        return features.device.type == 'cpu' and low_precision_active('cpu')

    def forward(self, batch_dict: dict) -> dict:
        """
        Args:
            batch_dict: encoded_spconv_tensor (sparse, C channels, spatial [D, H, W]), encoded_spconv_tensor_stride
        Returns:
            batch_dict with spatial_features (B, C * D, H, W), channel c * D + d, and spatial_features_stride
        """
        sparse = batch_dict['encoded_spconv_tensor']
        features = sparse.features  # (N, C)
        c = features.shape[1]
        d, h, w = sparse.spatial_shape
        if c * d != self.num_bev_features:
            raise ConfigError(f"HeightCompression: the 3D backbone gives C * D = {c} * {d} = {c * d} BEV channels but "
                              f"MAP_TO_BEV.NUM_BEV_FEATURES is {self.num_bev_features} (check POINT_CLOUD_RANGE z "
                              f"and VOXEL_SIZE z: the shipped cfgs use 40 z voxels, giving D = 2)")
        n = sparse.batch_size
        if self.use_channels_last(features):
            bev = features.new_zeros(n, h, w, c, d).view(n, h, w, c * d).permute(0, 3, 1, 2)  # channels_last

            def sites_of(t):  # (B, C * D, H, W) channels_last -> its (B, D, H, W, C) view
                return t.permute(0, 2, 3, 1).reshape(n, h, w, c, d).permute(0, 4, 1, 2, 3)
        else:
            bev = features.new_zeros(n, c * d, h, w)

            def sites_of(t):  # (B, C * D, H, W) contiguous -> its (B, D, H, W, C) view
                return t.reshape(n, c, d, h, w).permute(0, 2, 3, 4, 1)
        spatial_features = scatter_rows(features, sparse.indices, bev, sites_of)  # (B, C * D, H, W)
        batch_dict['spatial_features'] = spatial_features
        batch_dict['spatial_features_stride'] = batch_dict['encoded_spconv_tensor_stride']
        return batch_dict
