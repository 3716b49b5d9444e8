"""Sparse 3D conv backbones of SECOND (`VoxelBackBone8x`) and CenterPoint (`VoxelResBackBone8x`).

Layer lists, indice keys, state_dict keys and batch_dict outputs are OpenPCDet's; the sparse convs are
`pcdet_trail.ops.spconv` (pure torch), used exactly like `spconv.pytorch`.
"""
from functools import partial
from typing import Callable, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn as nn

from pcdet_trail.ops import spconv
from pcdet_trail.utils.errors import ConfigError

IntOrTriple = Union[int, Sequence[int]]
NormFn = Callable[[int], nn.Module]

# Sparse stride of each stage; OpenPCDet writes it as `multi_scale_3d_strides`.
STAGE_STRIDES = {'x_conv1': 1, 'x_conv2': 2, 'x_conv3': 4, 'x_conv4': 8}


def post_act_block(in_channels: int, out_channels: int, kernel_size: IntOrTriple, indice_key: Optional[str] = None,
                   stride: IntOrTriple = 1, padding: IntOrTriple = 0, conv_type: str = 'subm',
                   norm_fn: Optional[NormFn] = None) -> spconv.SparseSequential:
    """conv -> norm -> ReLU, the conv being 'subm' (submanifold), 'spconv' (strided) or 'inverseconv'."""
    if norm_fn is None:
        raise ValueError("post_act_block: norm_fn is required (e.g. partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01))")
    if conv_type == 'subm':
        conv = spconv.SubMConv3d(in_channels, out_channels, kernel_size, bias=False, indice_key=indice_key)
    elif conv_type == 'spconv':
        conv = spconv.SparseConv3d(in_channels, out_channels, kernel_size, stride=stride, padding=padding,
                                   bias=False, indice_key=indice_key)
    elif conv_type == 'inverseconv':
        conv = spconv.SparseInverseConv3d(in_channels, out_channels, kernel_size, indice_key=indice_key, bias=False)
    else:
        raise ValueError(f"post_act_block: conv_type must be 'subm', 'spconv' or 'inverseconv', got {conv_type!r}")
    return spconv.SparseSequential(conv, norm_fn(out_channels), nn.ReLU())


class SparseBasicBlock(spconv.SparseModule):
    """Residual block of two submanifold convs: relu(bn2(conv2(relu(bn1(conv1(x))))) + x)."""
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: IntOrTriple = 1, bias: Optional[bool] = None,
                 norm_fn: Optional[NormFn] = None, downsample: Optional[nn.Module] = None,
                 indice_key: Optional[str] = None):
        super().__init__()
        if norm_fn is None:
            raise ValueError("SparseBasicBlock: norm_fn is required")
        if bias is None:
            bias = True  # OpenPCDet's rule `bias = norm_fn is not None`; norm_fn is required here
        self.conv1 = spconv.SubMConv3d(inplanes, planes, kernel_size=3, stride=stride, padding=1, bias=bias,
                                       indice_key=indice_key)
        self.bn1 = norm_fn(planes)
        self.relu = nn.ReLU()
        self.conv2 = spconv.SubMConv3d(planes, planes, kernel_size=3, stride=stride, padding=1, bias=bias,
                                       indice_key=indice_key)
        self.bn2 = norm_fn(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: spconv.SparseConvTensor) -> spconv.SparseConvTensor:
        identity = x
        out = self.conv1(x)
        out = out.replace_feature(self.relu(self.bn1(out.features)))
        out = self.conv2(out)
        out = out.replace_feature(self.bn2(out.features))
        if self.downsample is not None:
            identity = self.downsample(x)
        return out.replace_feature(self.relu(out.features + identity.features))


def _norm_fn() -> NormFn:
    return partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)


def _sparse_shape(grid_size) -> np.ndarray:
    """[Z + 1, Y, X] from grid_size [X, Y, Z]: the extra z layer lets the strided convs end at D = 2."""
    grid = np.asarray(grid_size, dtype=np.int64)
    if grid.shape != (3,):
        raise ConfigError(f"grid_size must be [X, Y, Z] voxel counts, got {grid_size!r}")
    return grid[::-1] + [1, 0, 0]


def _conv_out_block(channels: int, model_cfg, norm_fn: NormFn) -> spconv.SparseSequential:
    """Halve z with a (3, 1, 1) conv: KITTI [5, 200, 176] -> [2, 200, 176]."""
    last_pad = model_cfg.get('last_pad', 0)
    return spconv.SparseSequential(
        spconv.SparseConv3d(channels, 128, (3, 1, 1), stride=(2, 1, 1), padding=last_pad, bias=False,
                            indice_key='spconv_down2'),
        norm_fn(128),
        nn.ReLU(),
    )


class _VoxelBackBone8xBase(nn.Module):
    """What both 8x backbones share: the input block, the sparse input tensor and the outputs."""

    def __init__(self, model_cfg, input_channels: int, grid_size):
        super().__init__()
        self.model_cfg = model_cfg
        self.input_channels = input_channels
        self.sparse_shape = _sparse_shape(grid_size)  # [Z + 1, Y, X]
        self.conv_input = spconv.SparseSequential(
            spconv.SubMConv3d(input_channels, 16, 3, padding=1, bias=False, indice_key='subm1'),
            _norm_fn()(16),
            nn.ReLU(),
        )

    def forward(self, batch_dict: dict) -> dict:
        """
        Args:
            batch_dict: batch_size (int), voxel_features (N, C), voxel_coords (N, 4) [batch_idx, z, y, x]
        Returns:
            batch_dict with encoded_spconv_tensor (stride 8, D = 2), encoded_spconv_tensor_stride,
            multi_scale_3d_features {x_conv1..x_conv4} and multi_scale_3d_strides
        """
        voxel_features, voxel_coords = batch_dict['voxel_features'], batch_dict['voxel_coords']
        self._check_inputs(voxel_features, voxel_coords)
        input_sp_tensor = spconv.SparseConvTensor(
            features=voxel_features,
            indices=voxel_coords.int(),
            spatial_shape=[int(s) for s in self.sparse_shape],
            batch_size=batch_dict['batch_size'],
        )
        x = self.conv_input(input_sp_tensor)
        x_conv1 = self.conv1(x)
        x_conv2 = self.conv2(x_conv1)
        x_conv3 = self.conv3(x_conv2)
        x_conv4 = self.conv4(x_conv3)
        out = self.conv_out(x_conv4)

        batch_dict['encoded_spconv_tensor'] = out
        batch_dict['encoded_spconv_tensor_stride'] = 8
        batch_dict['multi_scale_3d_features'] = {
            'x_conv1': x_conv1, 'x_conv2': x_conv2, 'x_conv3': x_conv3, 'x_conv4': x_conv4,
        }
        batch_dict['multi_scale_3d_strides'] = dict(STAGE_STRIDES)
        return batch_dict

    def _check_inputs(self, voxel_features: torch.Tensor, voxel_coords: torch.Tensor) -> None:
        name = type(self).__name__
        if voxel_features.dim() != 2 or voxel_features.shape[1] != self.input_channels:
            raise ValueError(f"{name}: batch_dict['voxel_features'] must be (num_voxels, {self.input_channels}), "
                             f"got {tuple(voxel_features.shape)}")
        if voxel_coords.shape != (voxel_features.shape[0], 4):
            raise ValueError(f"{name}: batch_dict['voxel_coords'] must be ({voxel_features.shape[0]}, 4) "
                             f"[batch_idx, z, y, x], got {tuple(voxel_coords.shape)}")


class VoxelBackBone8x(_VoxelBackBone8xBase):
    """SECOND's backbone: 4 stages of (strided) sparse conv blocks, 16-32-64-64 channels, then 128."""

    def __init__(self, model_cfg, input_channels: int, grid_size, **kwargs):
        super().__init__(model_cfg, input_channels, grid_size)
        norm_fn = _norm_fn()
        block = post_act_block
        self.conv1 = spconv.SparseSequential(
            block(16, 16, 3, norm_fn=norm_fn, padding=1, indice_key='subm1'),
        )
        self.conv2 = spconv.SparseSequential(  # [41, 1600, 1408] -> [21, 800, 704]
            block(16, 32, 3, norm_fn=norm_fn, stride=2, padding=1, indice_key='spconv2', conv_type='spconv'),
            block(32, 32, 3, norm_fn=norm_fn, padding=1, indice_key='subm2'),
            block(32, 32, 3, norm_fn=norm_fn, padding=1, indice_key='subm2'),
        )
        self.conv3 = spconv.SparseSequential(  # [21, 800, 704] -> [11, 400, 352]
            block(32, 64, 3, norm_fn=norm_fn, stride=2, padding=1, indice_key='spconv3', conv_type='spconv'),
            block(64, 64, 3, norm_fn=norm_fn, padding=1, indice_key='subm3'),
            block(64, 64, 3, norm_fn=norm_fn, padding=1, indice_key='subm3'),
        )
        self.conv4 = spconv.SparseSequential(  # [11, 400, 352] -> [5, 200, 176]
            block(64, 64, 3, norm_fn=norm_fn, stride=2, padding=(0, 1, 1), indice_key='spconv4', conv_type='spconv'),
            block(64, 64, 3, norm_fn=norm_fn, padding=1, indice_key='subm4'),
            block(64, 64, 3, norm_fn=norm_fn, padding=1, indice_key='subm4'),
        )
        self.conv_out = _conv_out_block(64, model_cfg, norm_fn)  # [5, 200, 176] -> [2, 200, 176]
        self.num_point_features = 128
        self.backbone_channels = {'x_conv1': 16, 'x_conv2': 32, 'x_conv3': 64, 'x_conv4': 64}


class VoxelResBackBone8x(_VoxelBackBone8xBase):
    """CenterPoint's backbone: like VoxelBackBone8x with SparseBasicBlocks and 128 channels at stage 4."""

    def __init__(self, model_cfg, input_channels: int, grid_size, **kwargs):
        super().__init__(model_cfg, input_channels, grid_size)
        use_bias = model_cfg.get('USE_BIAS', None)
        norm_fn = _norm_fn()
        block = post_act_block

        def res_block(channels: int, key: str) -> SparseBasicBlock:
            return SparseBasicBlock(channels, channels, bias=use_bias, norm_fn=norm_fn, indice_key=key)

        self.conv1 = spconv.SparseSequential(res_block(16, 'res1'), res_block(16, 'res1'))
        self.conv2 = spconv.SparseSequential(
            block(16, 32, 3, norm_fn=norm_fn, stride=2, padding=1, indice_key='spconv2', conv_type='spconv'),
            res_block(32, 'res2'), res_block(32, 'res2'),
        )
        self.conv3 = spconv.SparseSequential(
            block(32, 64, 3, norm_fn=norm_fn, stride=2, padding=1, indice_key='spconv3', conv_type='spconv'),
            res_block(64, 'res3'), res_block(64, 'res3'),
        )
        self.conv4 = spconv.SparseSequential(
            block(64, 128, 3, norm_fn=norm_fn, stride=2, padding=(0, 1, 1), indice_key='spconv4', conv_type='spconv'),
            res_block(128, 'res4'), res_block(128, 'res4'),
        )
        self.conv_out = _conv_out_block(128, model_cfg, norm_fn)
        self.num_point_features = 128
        self.backbone_channels = {'x_conv1': 16, 'x_conv2': 32, 'x_conv3': 64, 'x_conv4': 128}
