"""Channels-last evaluation of PointNet++'s shared MLPs (OpenPCDet's `Conv2d(1x1) + BatchNorm2d + ReLU` stacks).

OpenPCDet runs these MLPs as 1x1 convolutions on (B, C, npoint, nsample) tensors. A 1x1 convolution is a
matrix product over the channels, so the same layers run here on rows (M, C) with one row per
(frame, centre, sample): `F.linear` with the conv weight viewed as (out, in), BatchNorm per channel over the
rows (BatchNorm2d's statistics are per channel over B, npoint and nsample, i.e. over the rows) and an
in-place ReLU. The modules and their parameters stay the `nn.Conv2d` / `nn.BatchNorm2d` / `nn.ReLU` of the
`nn.Sequential`, so state_dicts are unchanged; this file only changes how they are applied.

Without gradients and with no BatchNorm in training mode (an eval forward), the rows are produced, run
through the MLP and pooled chunk by chunk of groups, so the activations stay in the cache and no
(M, C) temporaries are allocated; otherwise (training, or gradients wanted) everything runs in one piece.

The groupers may also apply the first convolution themselves (`project_first_layer`): a 1x1 conv of the
grouped rows [xyz - centre, features[idx]] equals features @ W_f^T computed once per *point*, gathered, plus
(xyz - centre) @ W_xyz^T, which is several times fewer multiply-adds when points are grouped more than once.
"""
from __future__ import annotations

from typing import Callable, List, NamedTuple, Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.modules.batchnorm import _BatchNorm

from pcdet_trail.ops import onednn

CHUNK_ELEMENTS = 1 << 20  # rows x widest layer per eval chunk and torch thread (4 MiB of float32)
PROJECT_MIN_CHANNELS = 8  # project the first layer per point only for at least this many feature channels

RowMaker = Callable[[int, int], torch.Tensor]  # (first group, end group) -> rows (groups * group_size, C_in)
Affine = Tuple[torch.Tensor, torch.Tensor]  # per-channel (scale, shift) of a BatchNorm with running statistics


class GroupedRows(NamedTuple):
    """What a grouper hands to `grouped_mlp`: rows made lazily, chunk by chunk of groups."""
    make_rows: RowMaker  # (g0, g1) -> ((g1 - g0) * group_size, channels)
    num_groups: int
    group_size: int
    channels: int
    projected: bool = False  # make_rows already applied the MLP's first 1x1 conv (pre-activation rows)
    fresh: bool = False  # make_rows returns new tensors (the MLP may then work in place on them)
    keep: Optional[torch.Tensor] = None  # (num_groups,) the groups made, of total_groups; None: all of them
    total_groups: int = 0
    empty_rows: Optional[Callable[[], torch.Tensor]] = None  # the (group_size, channels) rows of every other group


def linear_weight(conv: nn.Module) -> torch.Tensor:
    """The (out, in) matrix of a 1x1 Conv1d/Conv2d (a view of its weight, so gradients reach it)."""
    if (any(k != 1 for k in conv.kernel_size) or any(s != 1 for s in conv.stride) or conv.groups != 1
            or any(p != 0 for p in conv.padding) or any(d != 1 for d in conv.dilation)):
        raise ValueError(f"shared MLP: expected a 1x1 convolution (stride 1, no padding, 1 group), got {conv}")
    return conv.weight.view(conv.out_channels, conv.in_channels)


def uses_running_stats(bn: _BatchNorm) -> bool:
    return not bn.training and bn.running_mean is not None and bn.running_var is not None


def bn_affine(bn: _BatchNorm) -> Affine:
    """The per-channel map an eval BatchNorm evaluates, x * scale + shift with scale = weight / sqrt(running_var
    + eps) and shift = bias - running_mean * scale, from the module's current buffers (nothing is cached)."""
    scale = torch.rsqrt(bn.running_var + bn.eps)  # (C,)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -bn.running_mean * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    return scale, shift


def batch_norm_rows(bn: _BatchNorm, rows: torch.Tensor, in_place: bool = False,
                    affine: Optional[Affine] = None) -> torch.Tensor:
    """`bn` applied to rows (M, C), channels last; the same bookkeeping as `_BatchNorm.forward`
    (num_batches_tracked, momentum None = cumulative average, track_running_stats False = batch statistics).

    With running statistics (eval) this is `bn_affine` as one addcmul, in place on `rows` when `in_place` and
    no gradients are recorded (`F.batch_norm` on (M, C) rows takes ~30x longer on the CPU for the same arithmetic)."""
    if uses_running_stats(bn):
        scale, shift = affine if affine is not None else bn_affine(bn)
        scale, shift = scale.to(rows.dtype), shift.to(rows.dtype)
        if in_place and not torch.is_grad_enabled():  # out= ops record no gradients
            return torch.addcmul(shift, rows, scale, out=rows)
        return torch.addcmul(shift, rows, scale)
    factor = 0.0 if bn.momentum is None else bn.momentum
    if bn.training and bn.track_running_stats and bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        factor = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
    keep_running = not bn.training or bn.track_running_stats
    return F.batch_norm(rows, bn.running_mean if keep_running else None, bn.running_var if keep_running else None,
                        bn.weight, bn.bias, True, factor, bn.eps)


def eval_affines(layers: nn.Sequential) -> List[Optional[Affine]]:
    """`bn_affine` of every BatchNorm of `layers` that uses running statistics (None elsewhere)."""
    return [bn_affine(m) if isinstance(m, _BatchNorm) and uses_running_stats(m) else None for m in layers]


def apply_layers(layers: nn.Sequential, rows: torch.Tensor, affines: Optional[List[Optional[Affine]]] = None,
                 own: bool = False) -> torch.Tensor:
    """Run a [1x1 Conv, BatchNorm, ReLU]* stack on rows (M, C_in) -> (M, C_out).

    In-place ops touch only tensors made here, or `rows` itself when `own` (the caller made it and lets go)."""
    in_place_ok = not torch.is_grad_enabled()
    for k, layer in enumerate(layers):
        if isinstance(layer, (nn.Conv1d, nn.Conv2d)):
            rows, own = onednn.linear(rows, linear_weight(layer), layer.bias), True  # F.linear's values
        elif isinstance(layer, _BatchNorm):
            affine = affines[k] if affines is not None else None
            rows, own = batch_norm_rows(layer, rows, in_place=own and in_place_ok, affine=affine), True
        elif isinstance(layer, nn.ReLU):
            rows = torch.relu_(rows) if own else torch.relu(rows)
            own = True
        elif isinstance(layer, nn.Identity) or (isinstance(layer, nn.Dropout) and (not layer.training or layer.p == 0)):
            continue  # an identity here (dropout in eval mode)
        else:
            raise TypeError(f"shared MLP: only 1x1 Conv1d/Conv2d, BatchNorm, ReLU (and eval-mode Dropout) layers "
                            f"run channels-last, got {type(layer).__name__}"
                            + (" in training mode" if isinstance(layer, nn.Dropout) else ""))
    return rows


def out_width(layers: nn.Sequential, in_channels: int) -> int:
    """Channels of the rows after `layers` (the last 1x1 convolution's width, else `in_channels`)."""
    convs = [m for m in layers if isinstance(m, (nn.Conv1d, nn.Conv2d))]
    return convs[-1].out_channels if convs else in_channels


def can_chunk(layers: nn.Sequential) -> bool:
    """True when the rows can be processed in independent chunks: no gradients are recorded, no BatchNorm of
    `layers` needs batch statistics and no Dropout is active."""
    if torch.is_grad_enabled():
        return False
    return not any((isinstance(m, _BatchNorm) and not uses_running_stats(m))
                   or (isinstance(m, nn.Dropout) and m.training and m.p > 0) for m in layers)


def first_conv(layers: nn.Sequential) -> Optional[nn.Module]:
    """The leading 1x1 conv of `layers`, which a grouper may apply per point (None if it does not start with one)."""
    return layers[0] if len(layers) > 0 and isinstance(layers[0], (nn.Conv1d, nn.Conv2d)) else None


def should_project(num_points: int, num_rows: int, feature_channels: int) -> bool:
    """Whether applying the first conv per point (then gathering) is cheaper than per grouped row."""
    return feature_channels >= PROJECT_MIN_CHANNELS and num_rows >= num_points


def projected_table(features: torch.Tensor, conv: nn.Module, xyz_channels: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """features (N, C) -> (features @ W[:, xyz_channels:]^T + bias (N, C1), W[:, :xyz_channels] (C1, xyz_channels))."""
    weight = linear_weight(conv)  # (C1, xyz_channels + C)
    if weight.shape[1] != xyz_channels + features.shape[1]:
        raise ValueError(f"shared MLP: the first conv takes {weight.shape[1]} channels, the grouping gives "
                         f"{xyz_channels} + {features.shape[1]}")
    table = onednn.linear(features, weight[:, xyz_channels:], conv.bias)  # bf16 under CPU autocast
    return table, weight[:, :xyz_channels].to(table.dtype)


def pool_rows(features: torch.Tensor, group_size: int, pool_method: Optional[str]) -> torch.Tensor:
    """features (G * group_size, C) pooled over each group -> (G, C); pool_method None keeps the rows."""
    if pool_method is None:
        return features
    grouped = features.view(-1, group_size, features.shape[-1])  # (G, group_size, C)
    if pool_method == "max_pool":  # with gradients: to the first maximum, as OpenPCDet's max_pool2d (amax's backward
        # splits it between ties, which a padded ball's repeated first neighbour makes, at ~4x the cost)
        return grouped.max(dim=1).values if grouped.requires_grad else grouped.amax(dim=1)
    if pool_method == "avg_pool":
        return grouped.mean(dim=1)
    raise ValueError(f"pool_method: expected 'max_pool' or 'avg_pool', got {pool_method!r}")


def grouped_mlp(layers: nn.Sequential, make_rows: RowMaker, num_groups: int, group_size: int, in_channels: int,
                pool_method: Optional[str] = "max_pool", out: Optional[torch.Tensor] = None,
                rows_are_own: bool = False) -> torch.Tensor:
    """MLP of the rows of `num_groups` groups of `group_size` rows each, pooled per group.

    make_rows(g0, g1) -> rows (g1 - g0) * group_size x in_channels of groups g0..g1-1 (fresh tensors, unless
    rows_are_own is False). Returns (G, C_out) (pooled) or (G * group_size, C_out) (pool_method None); with `out`
    given, writes into it and returns it.
    """
    if num_groups == 0 or not can_chunk(layers):
        result = pool_rows(apply_layers(layers, make_rows(0, num_groups)), group_size, pool_method)
        return out.copy_(result) if out is not None else result
    affines = eval_affines(layers)  # once per call, shared by the chunks
    widest = max([in_channels] + [m.out_channels for m in layers if isinstance(m, (nn.Conv1d, nn.Conv2d))])
    chunk = CHUNK_ELEMENTS * max(1, torch.get_num_threads())  # the same rows per thread, half the parallel regions
    step = max(1, chunk // max(widest * group_size, 1))  # groups per chunk
    per_group = 1 if pool_method is not None else group_size  # output rows per group
    for g0 in range(0, num_groups, step):
        g1 = min(g0 + step, num_groups)
        features = apply_layers(layers, make_rows(g0, g1), affines, own=rows_are_own)
        pooled = pool_rows(features, group_size, pool_method)
        if out is None:
            out = pooled.new_empty((num_groups * per_group, pooled.shape[1]))
        out[g0 * per_group:g1 * per_group] = pooled
    return out


def run_grouped(layers: nn.Sequential, grouped: GroupedRows, pool_method: Optional[str],
                out: Optional[torch.Tensor] = None) -> torch.Tensor:
    """`grouped_mlp` of a grouper's rows -> (groups, C_out); skips the first conv when the grouper applied it,
    and computes the groups the grouper left out (`keep`) once, from their common rows."""
    layers = layers[1:] if grouped.projected else layers
    if grouped.keep is None:
        return grouped_mlp(layers, grouped.make_rows, grouped.num_groups, grouped.group_size, grouped.channels,
                           pool_method, out=out, rows_are_own=grouped.fresh)
    if pool_method is None:
        raise ValueError("run_grouped: groups left out (keep) need a pool_method")
    made = grouped_mlp(layers, grouped.make_rows, grouped.num_groups, grouped.group_size, grouped.channels,
                       pool_method, rows_are_own=grouped.fresh)  # (K, C_out)
    common = pool_rows(apply_layers(layers, grouped.empty_rows()), grouped.group_size, pool_method)  # (1, C_out)
    if out is None:
        out = common.new_empty((grouped.total_groups, common.shape[1]))
    out.copy_(common.expand(out.shape[0], -1))
    out[grouped.keep] = made
    return out
