"""BaseBEVBackbone: the 2D conv pyramid on the BEV map, upsampled and concatenated (OpenPCDet's).

Memory layout (cfg `CHANNELS_LAST`, not in OpenPCDet): the input is made `torch.channels_last` once and every
conv, BN, ReLU, transposed conv and the concatenation keep that layout, so the output is channels_last too (its
consumers, the dense heads' 1x1 convs and `.permute(0, 2, 3, 1)`, take it without a copy). `True` always,
`False` never, unset (default): only under CPU autocast (bf16, `--use_amp`), where oneDNN's channels_last
kernels are the fast ones; float32 runs stay bit-identical to the contiguous layout by default (channels_last
changes float32 sums by ~2e-6 relative).

Each down block starts with OpenPCDet's `ZeroPad2d(1)` + `Conv2d(padding=0)`; the forward runs that pair as one
conv with `padding=1` (`run_block`): the same sums without materialising and back-propagating through a padded
copy of the map (SECOND's (2, 256, 102, 90): a fill and a copy each way per step). The modules, and so the
state_dict keys, stay OpenPCDet's.
"""
from typing import List, Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from pcdet_trail.utils.errors import ConfigError


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=1e-3, momentum=0.01)


def _level_cfg(model_cfg) -> Tuple[List[int], List[int], List[int]]:
    """(LAYER_NUMS, LAYER_STRIDES, NUM_FILTERS), all of one length, or three empty lists."""
    if model_cfg.get('LAYER_NUMS', None) is None:
        return [], [], []
    lists = [list(model_cfg[k]) for k in ('LAYER_NUMS', 'LAYER_STRIDES', 'NUM_FILTERS')]
    if not len(lists[0]) == len(lists[1]) == len(lists[2]):
        raise ConfigError(f"BaseBEVBackbone: LAYER_NUMS, LAYER_STRIDES and NUM_FILTERS must have one length, "
                          f"got {lists[0]}, {lists[1]}, {lists[2]}")
    return lists[0], lists[1], lists[2]


def _upsample_cfg(model_cfg) -> Tuple[List[float], List[int]]:
    """(UPSAMPLE_STRIDES, NUM_UPSAMPLE_FILTERS) of one length, or two empty lists."""
    if model_cfg.get('UPSAMPLE_STRIDES', None) is None:
        return [], []
    strides, filters = list(model_cfg['UPSAMPLE_STRIDES']), list(model_cfg['NUM_UPSAMPLE_FILTERS'])
    if len(strides) != len(filters):
        raise ConfigError(f"BaseBEVBackbone: UPSAMPLE_STRIDES and NUM_UPSAMPLE_FILTERS must have one length, "
                          f"got {strides} and {filters}")
    if any(s <= 0 for s in strides):
        raise ConfigError(f"BaseBEVBackbone: UPSAMPLE_STRIDES must be > 0, got {strides}")
    return strides, filters


def _down_block(c_in: int, c_out: int, stride: int, num_layers: int) -> nn.Sequential:
    """A strided 3x3 conv (explicit zero pad) then `num_layers` 3x3 convs, each with BN and ReLU."""
    layers = [nn.ZeroPad2d(1), nn.Conv2d(c_in, c_out, kernel_size=3, stride=stride, padding=0, bias=False),
              _bn(c_out), nn.ReLU()]
    for _ in range(num_layers):
        layers += [nn.Conv2d(c_out, c_out, kernel_size=3, padding=1, bias=False), _bn(c_out), nn.ReLU()]
    return nn.Sequential(*layers)


def _folded_padding(pad: nn.Module, conv: nn.Module) -> Optional[Tuple[int, int]]:
    """(pad_h, pad_w) when `pad` then `conv` equal one conv with that padding (a symmetric zero pad in front of an
    unpadded Conv2d that runs its own forward: not Conv+BN-folded by `fuse_for_inference`, no hooks), else None."""
    if not (isinstance(pad, nn.ZeroPad2d) and type(conv) is nn.Conv2d and conv.padding == (0, 0)
            and conv.padding_mode == 'zeros'):
        return None
    if 'forward' in vars(conv) or conv._forward_hooks or conv._forward_pre_hooks or pad._forward_hooks \
            or pad._forward_pre_hooks:
        return None
    left, right, top, bottom = pad.padding
    return (top, left) if left == right and top == bottom else None


def run_block(block: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """`block(x)`, with each ZeroPad2d + unpadded Conv2d pair run as one padded conv."""
    layers, i = list(block), 0
    while i < len(layers):
        padding = _folded_padding(layers[i], layers[i + 1]) if i + 1 < len(layers) else None
        if padding is not None:
            conv = layers[i + 1]
            x = F.conv2d(x, conv.weight, conv.bias, conv.stride, padding, conv.dilation, conv.groups)
            i += 2
        else:
            x = layers[i](x)
            i += 1
    return x


def _up_block(c_in: int, c_out: int, stride: float, use_conv_for_no_stride: bool) -> nn.Sequential:
    """Back to the common resolution: a transposed conv for stride >= 1, a strided conv for stride < 1."""
    if stride > 1 or (stride == 1 and not use_conv_for_no_stride):
        k = int(stride)
        conv = nn.ConvTranspose2d(c_in, c_out, k, stride=k, bias=False)
    else:
        k = int(round(1 / stride))  # stride 1/2 -> a 2x2 conv of stride 2
        conv = nn.Conv2d(c_in, c_out, k, stride=k, bias=False)
    return nn.Sequential(conv, _bn(c_out), nn.ReLU())


class BaseBEVBackbone(nn.Module):
    def __init__(self, model_cfg, input_channels: int):
        super().__init__()
        self.model_cfg = model_cfg
        layer_nums, layer_strides, num_filters = _level_cfg(model_cfg)
        upsample_strides, num_upsample_filters = _upsample_cfg(model_cfg)
        use_conv_for_no_stride = model_cfg.get('USE_CONV_FOR_NO_STRIDE', False)

        num_levels = len(layer_nums)
        c_in_list = [input_channels, *num_filters[:-1]]
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        for idx in range(num_levels):
            self.blocks.append(_down_block(c_in_list[idx], num_filters[idx], layer_strides[idx], layer_nums[idx]))
            if len(upsample_strides) > 0:
                self.deblocks.append(_up_block(num_filters[idx], num_upsample_filters[idx], upsample_strides[idx],
                                               use_conv_for_no_stride))

        if num_upsample_filters:
            c_in = sum(num_upsample_filters)
        else:  # OpenPCDet reports 0 here; the output really has these channels
            c_in = sum(num_filters) if num_filters else input_channels
        if len(upsample_strides) > num_levels:
            k = int(upsample_strides[-1])
            self.deblocks.append(nn.Sequential(
                nn.ConvTranspose2d(c_in, c_in, k, stride=k, bias=False), _bn(c_in), nn.ReLU(),
            ))
        self.num_bev_features = c_in
        self.channels_last: Optional[bool] = model_cfg.get('CHANNELS_LAST', None)

    def use_channels_last(self, x: torch.Tensor) -> bool:
        """CHANNELS_LAST if set, else True under CPU autocast only."""
        if self.channels_last is not None:
            return bool(self.channels_last)
        return x.device.type == 'cpu' and torch.is_autocast_enabled('cpu')

    def forward(self, data_dict: dict) -> dict:
        """
        Args:
            data_dict: spatial_features (B, C, H, W)
        Returns:
            data_dict with spatial_features_2d (B, num_bev_features, H', W'); SECOND: (B, 512, H, W)
        """
        x = data_dict['spatial_features']
        # the one layout change, a no-op when map_to_bev already gave this layout (HeightCompression does)
        x = x.contiguous(memory_format=torch.channels_last if self.use_channels_last(x) else torch.contiguous_format)
        ups = []
        for i, block in enumerate(self.blocks):
            x = run_block(block, x)  # (B, NUM_FILTERS[i], H / stride_i, W / stride_i)
            ups.append(self.deblocks[i](x) if len(self.deblocks) > 0 else x)
        if len(ups) > 1:
            x = torch.cat(ups, dim=1)
        elif len(ups) == 1:
            x = ups[0]
        if len(self.deblocks) > len(self.blocks):
            x = self.deblocks[-1](x)
        data_dict['spatial_features_2d'] = x
        return data_dict
