"""Conv+BN folding for inference (`Detector3DTemplate.fuse_for_inference()`).

In eval mode a BatchNorm after a linear layer is an affine map per output channel, so it folds into the layer:
    W' = W * g / sqrt(var + eps)  (per output channel),   b' = (b - mean) * g / sqrt(var + eps) + beta.
Folded here: `nn.Conv1d`, `nn.Conv2d`, `nn.Conv3d`, `nn.ConvTranspose1d/2d/3d` and `nn.Linear` followed directly by
a `BatchNorm1d/2d/3d` (with running statistics) inside an `nn.Sequential`, the way OpenPCDet's backbones and heads
are built. The sparse convolutions of `pcdet_trail.ops.spconv` are not folded (their BN runs on the voxels).

The modules and their parameters stay where they are, so `state_dict()` (its keys, values and order),
`load_state_dict()` and saving are untouched: only the two modules' `forward` are replaced, per instance, by
a folded convolution and an identity. The folded weights are recomputed whenever a parameter or running
statistic changes (a later `load_state_dict`, `.to()`), and in train mode both modules run as before, so a
fused model can still be trained or loaded. `unfuse(model)` restores the original forwards.
"""
from __future__ import annotations

from typing import Any, List, Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

FOLDABLE = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d, nn.Linear)
BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)


def _out_channels(layer: nn.Module) -> int:
    return layer.out_features if isinstance(layer, nn.Linear) else layer.out_channels


def _channel_dim(layer: nn.Module) -> int:
    """The weight dimension of the output channels: 1 for transposed convs (C_in, C_out/groups, k...), else 0."""
    return 1 if isinstance(layer, nn.modules.conv._ConvTransposeNd) else 0


def foldable_pairs(model: nn.Module) -> List[Tuple[nn.Module, nn.Module]]:
    """(layer, bn) pairs: a FOLDABLE layer directly followed by a BatchNorm of its width in an nn.Sequential."""
    pairs = []
    for module in model.modules():
        if not isinstance(module, nn.Sequential):
            continue
        children = list(module.children())
        for layer, bn in zip(children[:-1], children[1:]):
            if _foldable(layer, bn):
                pairs.append((layer, bn))
    return pairs


def _foldable(layer: nn.Module, bn: nn.Module) -> bool:
    if not (isinstance(layer, FOLDABLE) and isinstance(bn, BATCH_NORMS)) or _is_fused(layer) or _is_fused(bn):
        return False
    if not bn.track_running_stats or bn.running_mean is None or bn.num_features != _out_channels(layer):
        return False
    return _channel_dim(layer) == 0 or layer.groups == 1  # grouped transposed weights: channels not in one dim


def _is_fused(module: nn.Module) -> bool:
    return isinstance(module.__dict__.get("forward"), (_FoldedLayerForward, _FoldedBatchNormForward))


def fold_weights(layer: nn.Module, bn: nn.Module) -> Tuple[torch.Tensor, torch.Tensor]:
    """(W', b') of `layer` followed by `bn` in eval mode, computed in float64, returned in the weight's dtype."""
    weight = layer.weight.detach()
    w64 = weight.double()
    scale = 1.0 / torch.sqrt(bn.running_var.detach().double() + bn.eps)  # (C_out,)
    if bn.weight is not None:
        scale = scale * bn.weight.detach().double()
    shift = bn.bias.detach().double() if bn.bias is not None else torch.zeros_like(scale)
    bias = layer.bias.detach().double() if layer.bias is not None else torch.zeros_like(scale)
    shape = [1] * w64.dim()
    shape[_channel_dim(layer)] = -1
    folded_w = w64 * scale.reshape(shape)
    folded_b = (bias - bn.running_mean.detach().double()) * scale + shift
    return folded_w.to(weight.dtype), folded_b.to(weight.dtype)


def _state_key(tensors: Tuple[Optional[torch.Tensor], ...], eps: float) -> Tuple[Any, ...]:
    """Changes when any tensor is modified in place (load_state_dict, optimizer) or replaced (.to())."""
    return (eps,) + tuple(None if t is None else (t.data_ptr(), t._version, t.dtype, t.device) for t in tensors)


class _FoldedLayerForward:
    """The layer's forward once fused: layer with the folded weights (eval) or layer as before (bn in train)."""

    def __init__(self, layer: nn.Module, bn: nn.Module):
        self.layer, self.bn = layer, bn
        self.key: Optional[Tuple[Any, ...]] = None
        self.folded: Optional[Tuple[torch.Tensor, torch.Tensor]] = None

    def _weights(self) -> Tuple[torch.Tensor, torch.Tensor]:
        layer, bn = self.layer, self.bn
        key = _state_key((layer.weight, layer.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var), bn.eps)
        if key != self.key:
            self.folded, self.key = fold_weights(layer, bn), key
        return self.folded

    def __call__(self, x: torch.Tensor, *args: Any, **kwargs: Any) -> torch.Tensor:
        layer, bn = self.layer, self.bn
        if bn.training or args or kwargs or (isinstance(layer, nn.Linear) and x.dim() != 2):
            out = type(layer).forward(layer, x, *args, **kwargs)
            return out if bn.training else type(bn).forward(bn, out)  # bn's own forward is the identity now
        weight, bias = self._weights()
        return _apply_layer(layer, x, weight, bias)


class _FoldedBatchNormForward:
    """The BN's forward once fused: identity in eval (folded into the layer before it), BN in train."""

    def __init__(self, bn: nn.Module):
        self.bn = bn

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return type(self.bn).forward(self.bn, x) if self.bn.training else x


def _apply_layer(layer: nn.Module, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    if isinstance(layer, nn.Linear):
        return F.linear(x, weight, bias)
    if isinstance(layer, nn.modules.conv._ConvTransposeNd):
        output_padding = layer._output_padding(x, None, layer.stride, layer.padding, layer.kernel_size,
                                               len(layer.kernel_size), layer.dilation)
        fn = {1: F.conv_transpose1d, 2: F.conv_transpose2d, 3: F.conv_transpose3d}[len(layer.kernel_size)]
        return fn(x, weight, bias, layer.stride, layer.padding, output_padding, layer.groups, layer.dilation)
    return layer._conv_forward(x, weight, bias)


def fuse(model: nn.Module) -> int:
    """Fold every Conv/Linear + BatchNorm pair of `model` (see the module docstring); returns how many."""
    pairs = foldable_pairs(model)
    for layer, bn in pairs:
        layer.forward = _FoldedLayerForward(layer, bn)
        bn.forward = _FoldedBatchNormForward(bn)
    return len(pairs)


def unfuse(model: nn.Module) -> int:
    """Undo `fuse`: the original forwards back; returns how many modules were restored."""
    count = 0
    for module in model.modules():
        if _is_fused(module):
            del module.forward
            count += 1
    return count
