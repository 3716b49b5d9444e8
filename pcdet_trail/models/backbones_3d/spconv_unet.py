"""`UNetV2`: Part-A2's sparse 3D U-Net (Shi et al., "From Points to Parts", arXiv 1907.03670), as OpenPCDet's
`pcdet/models/backbones_3d/spconv_unet.py` builds it.

The encoder is VoxelBackBone8x's (conv_input, conv1..conv4 and, unless `RETURN_ENCODED_TENSOR: False`, conv_out
for the BEV branch); the decoder climbs back to the input voxels with one "UR block" per stage: a lateral
residual block (`conv_up_t*`) on the encoder features, concatenated with the features coming up from below,
a merge conv (`conv_up_m*`) plus a channel-summing shortcut, then `inv_conv*` (SparseInverseConv3d on the
encoder's `spconv*` rule book) or, at full resolution, `conv5`. Outputs `point_features` (N_voxels, 16) and
`point_coords` (N_voxels, 4) [bs_idx, x, y, z] at the voxel centres, in the order of the input voxels.
"""
from __future__ import annotations

import torch

from pcdet_trail.ops import spconv
from pcdet_trail.utils import common_utils

from .spconv_backbone import SparseBasicBlock, VoxelBackBone8x, _norm_fn, post_act_block


class UNetV2(VoxelBackBone8x):
    """Sparse U-Net for point-wise features; `encoded_spconv_tensor` (stride 8) too when RETURN_ENCODED_TENSOR."""

    def __init__(self, model_cfg, input_channels: int, grid_size, voxel_size, point_cloud_range, **kwargs):
        super().__init__(model_cfg, input_channels, grid_size)
        self.voxel_size = voxel_size
        self.point_cloud_range = point_cloud_range
        if not model_cfg.get('RETURN_ENCODED_TENSOR', True):
            self.conv_out = None  # stays registered (as None) so the state_dict order is OpenPCDet's
        norm_fn = _norm_fn()

        def lateral(channels: int, key: str) -> SparseBasicBlock:
            return SparseBasicBlock(channels, channels, bias=False, norm_fn=norm_fn, indice_key=key)

        def merge(c_in: int, c_out: int, key: str) -> spconv.SparseSequential:
            return post_act_block(c_in, c_out, 3, norm_fn=norm_fn, padding=1, indice_key=key)

        def inverse(c_in: int, c_out: int, key: str) -> spconv.SparseSequential:
            return post_act_block(c_in, c_out, 3, norm_fn=norm_fn, indice_key=key, conv_type='inverseconv')

        # [400, 352, 11] <- [200, 176, 5]
        self.conv_up_t4, self.conv_up_m4, self.inv_conv4 = lateral(64, 'subm4'), merge(128, 64, 'subm4'), \
            inverse(64, 64, 'spconv4')
        # [800, 704, 21] <- [400, 352, 11]
        self.conv_up_t3, self.conv_up_m3, self.inv_conv3 = lateral(64, 'subm3'), merge(128, 64, 'subm3'), \
            inverse(64, 32, 'spconv3')
        # [1600, 1408, 41] <- [800, 704, 21]
        self.conv_up_t2, self.conv_up_m2, self.inv_conv2 = lateral(32, 'subm2'), merge(64, 32, 'subm2'), \
            inverse(32, 16, 'spconv2')
        # [1600, 1408, 41] <- [1600, 1408, 41]
        self.conv_up_t1, self.conv_up_m1 = lateral(16, 'subm1'), merge(32, 16, 'subm1')
        self.conv5 = spconv.SparseSequential(merge(16, 16, 'subm1'))
        self.num_point_features = 16

    def UR_block_forward(self, x_lateral: spconv.SparseConvTensor, x_bottom: spconv.SparseConvTensor, conv_t,
                         conv_m, conv_inv) -> spconv.SparseConvTensor:
        """conv_inv(conv_m(cat) + channel_reduction(cat)), cat = [x_bottom, conv_t(x_lateral)] on the same sites."""
        x_trans = conv_t(x_lateral)
        x = x_trans.replace_feature(torch.cat((x_bottom.features, x_trans.features), dim=1))  # (N, 2C)
        x_m = conv_m(x)
        x = self.channel_reduction(x, x_m.features.shape[1])
        x = x.replace_feature(x_m.features + x.features)
        return conv_inv(x)

    @staticmethod
    def channel_reduction(x: spconv.SparseConvTensor, out_channels: int) -> spconv.SparseConvTensor:
        """Features (N, C1) -> (N, C2) by summing each run of C1 / C2 consecutive channels."""
        n, in_channels = x.features.shape
        if in_channels % out_channels != 0 or in_channels < out_channels:
            raise ValueError(f"channel_reduction: {in_channels} channels cannot be summed into {out_channels}")
        return x.replace_feature(x.features.view(n, out_channels, -1).sum(dim=2))

    def forward(self, batch_dict: dict) -> dict:
        """
        Args:
            batch_dict: batch_size (int), voxel_features (N, C), voxel_coords (N, 4) [batch_idx, z, y, x]
        Returns:
            batch_dict with point_features (N, 16), point_coords (N, 4) [bs_idx, x, y, z] and, with conv_out,
            encoded_spconv_tensor (stride 8, D = 2) and encoded_spconv_tensor_stride
        """
        voxel_features, voxel_coords = batch_dict['voxel_features'], batch_dict['voxel_coords']
        self._check_inputs(voxel_features, voxel_coords)
        x = self.conv_input(spconv.SparseConvTensor(
            features=voxel_features, indices=voxel_coords.int(),
            spatial_shape=[int(s) for s in self.sparse_shape], batch_size=batch_dict['batch_size']))
        x_conv1 = self.conv1(x)
        x_conv2 = self.conv2(x_conv1)
        x_conv3 = self.conv3(x_conv2)
        x_conv4 = self.conv4(x_conv3)
        if self.conv_out is not None:  # the BEV branch of the detection head
            batch_dict['encoded_spconv_tensor'] = self.conv_out(x_conv4)
            batch_dict['encoded_spconv_tensor_stride'] = 8

        x_up4 = self.UR_block_forward(x_conv4, x_conv4, self.conv_up_t4, self.conv_up_m4, self.inv_conv4)
        x_up3 = self.UR_block_forward(x_conv3, x_up4, self.conv_up_t3, self.conv_up_m3, self.inv_conv3)
        x_up2 = self.UR_block_forward(x_conv2, x_up3, self.conv_up_t2, self.conv_up_m2, self.inv_conv2)
        x_up1 = self.UR_block_forward(x_conv1, x_up2, self.conv_up_t1, self.conv_up_m1, self.conv5)

        batch_dict['point_features'] = x_up1.features  # (N, 16)
        centres = common_utils.get_voxel_centers(x_up1.indices[:, 1:], downsample_times=1,
                                                 voxel_size=self.voxel_size,
                                                 point_cloud_range=self.point_cloud_range)  # (N, 3)
        batch_dict['point_coords'] = torch.cat((x_up1.indices[:, 0:1].float(), centres), dim=1)  # (N, 4)
        return batch_dict
