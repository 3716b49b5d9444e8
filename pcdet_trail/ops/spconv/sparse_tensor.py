"""`SparseConvTensor`: active sites of a voxel grid and their features (spconv.pytorch.core's class)."""
from __future__ import annotations

from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch


def _check_inputs(features: torch.Tensor, indices: torch.Tensor, spatial_shape: Sequence[int],
                  batch_size: int) -> None:
    if not isinstance(features, torch.Tensor) or features.dim() != 2:
        raise ValueError(f"SparseConvTensor: features must be a 2-D tensor (N, C), got "
                         f"{getattr(features, 'shape', type(features))}")
    if not isinstance(indices, torch.Tensor) or indices.dim() != 2:
        raise ValueError(f"SparseConvTensor: indices must be a 2-D tensor (N, 1 + ndim), got "
                         f"{getattr(indices, 'shape', type(indices))}")
    if indices.is_floating_point() or indices.is_complex() or indices.dtype == torch.bool:
        raise ValueError(f"SparseConvTensor: indices must be int32 [b, z, y, x], got dtype {indices.dtype}")
    if indices.shape[0] != features.shape[0]:
        raise ValueError(f"SparseConvTensor: features has {features.shape[0]} rows but indices has "
                         f"{indices.shape[0]}")
    if indices.shape[1] != len(spatial_shape) + 1:
        raise ValueError(f"SparseConvTensor: indices has {indices.shape[1]} columns, expected "
                         f"1 + len(spatial_shape) = {len(spatial_shape) + 1}")
    if indices.device != features.device:
        raise ValueError(f"SparseConvTensor: features are on {features.device} but indices on {indices.device}")
    if int(batch_size) <= 0:
        raise ValueError(f"SparseConvTensor: batch_size must be > 0, got {batch_size}")


class _ScatterRows(torch.autograd.Function):
    """out (zeros) with out's sites[b, z, y, x, :] = features; the backward gathers the same sites of the output
    gradient. Written as a Function because autograd's own in-place scatter into a view copies the whole map
    (CopySlices) in the backward."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, coords: torch.Tensor, out: torch.Tensor,
                sites_of: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        sites_of(out)[coords.unbind(1)] = features
        ctx.save_for_backward(coords)
        ctx.sites_of = sites_of
        ctx.mark_non_differentiable(coords)
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        (coords,) = ctx.saved_tensors
        return ctx.sites_of(grad_out)[coords.unbind(1)], None, None, None


def scatter_rows(features: torch.Tensor, indices: torch.Tensor, out: torch.Tensor,
                 sites_of: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """`out`, a zero tensor in the dense layout the caller wants, with the rows of `features` (N, C) written at
    `indices` (N, 1 + ndim) of `sites_of(out)`, its (B, *spatial, C) view: no permuted copy of the map follows,
    forward or backward. `sites_of` maps any tensor shaped like `out` (the gradient too) to that view."""
    coords = indices.to(features.device).long()  # (N, 1 + ndim)
    return _ScatterRows.apply(features, coords, out, sites_of)


class SparseConvTensor:
    """Sparse voxel tensor: `features` (N, C) at `indices` (N, 4) int32 rows `[b, z, y, x]`.

    `indice_dict` caches rule books by `indice_key`; it is shared by the tensors a network derives
    from one input so that later layers with the same key reuse the pairs.
    """

    def __init__(self, features: torch.Tensor, indices: torch.Tensor, spatial_shape: Sequence[int],
                 batch_size: int, grid: Optional[torch.Tensor] = None, voxel_num: Optional[torch.Tensor] = None,
                 indice_dict: Optional[Dict[str, object]] = None, benchmark: bool = False, **unused_kwargs):
        spatial_shape = [int(v) for v in spatial_shape]
        _check_inputs(features, indices, spatial_shape, batch_size)
        if indices.dtype != torch.int32:
            indices = indices.int()
        self._features = features
        self.indices = indices
        self.spatial_shape: List[int] = spatial_shape
        self.batch_size = int(batch_size)
        self.indice_dict: Dict[str, object] = {} if indice_dict is None else indice_dict
        self.grid = grid
        self.voxel_num = voxel_num
        self.benchmark = benchmark
        self.benchmark_record: dict = {}

    def __repr__(self) -> str:
        return (f"SparseConvTensor[shape={tuple(self._features.shape)}, spatial_shape={self.spatial_shape}, "
                f"batch_size={self.batch_size}]")

    @property
    def features(self) -> torch.Tensor:
        return self._features

    @features.setter
    def features(self, value: torch.Tensor) -> None:
        raise ValueError("SparseConvTensor.features cannot be set; use x = x.replace_feature(new_features)")

    @property
    def spatial_size(self) -> int:
        return int(np.prod(self.spatial_shape))

    def replace_feature(self, feature: torch.Tensor) -> "SparseConvTensor":
        """Same sites, shape and rule-book cache, new features (N, C')."""
        return SparseConvTensor(feature, self.indices, self.spatial_shape, self.batch_size, self.grid,
                                self.voxel_num, self.indice_dict, self.benchmark)

    def shadow_copy(self) -> "SparseConvTensor":
        return self.replace_feature(self._features)

    def find_indice_pair(self, key: Optional[str]):
        if key is None:
            return None
        return self.indice_dict.get(key)

    def dense(self, channels_first: bool = True) -> torch.Tensor:
        """Scatter into a dense (B, C, D, H, W) tensor ((B, D, H, W, C) if not channels_first)."""
        channels = self._features.shape[1]
        ndim = len(self.spatial_shape)
        if not channels_first:
            out = self._features.new_zeros([self.batch_size] + self.spatial_shape + [channels])
            return scatter_rows(self._features, self.indices, out, lambda t: t)
        out = self._features.new_zeros([self.batch_size, channels] + self.spatial_shape)
        return scatter_rows(self._features, self.indices, out, lambda t: t.permute(0, *range(2, ndim + 2), 1))

    @classmethod
    def from_dense(cls, x: torch.Tensor) -> "SparseConvTensor":
        """Sites where a channels-last dense tensor (B, D, H, W, C) has any non-zero channel."""
        if x.dim() < 3:
            raise ValueError(f"SparseConvTensor.from_dense: expected (B, *spatial, C), got {tuple(x.shape)}")
        active = (x != 0).any(dim=-1)  # (B, D, H, W)
        coords = active.nonzero()  # (N, 1 + ndim), row-major order
        features = x[active]
        return cls(features, coords.int(), list(x.shape[1:-1]), x.shape[0])

    @property
    def sparity(self) -> float:
        return self.indices.shape[0] / max(1, self.spatial_size * self.batch_size)
