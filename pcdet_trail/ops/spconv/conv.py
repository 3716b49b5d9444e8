"""Sparse 3D convolutions with spconv 2.x's constructors, attributes and weight layout.

`weight` is (out_channels, kD, kH, kW, in_channels) and `bias` (out_channels,), as spconv >= 2.2 stores
them, so OpenPCDet checkpoints load as they are.
"""
from __future__ import annotations

import math
from typing import List, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn as nn

from .functional import sparse_conv_features
from .modules import SparseModule
from .rulebook import IndiceData, build_conv_rulebook, build_subm_rulebook
from .sparse_tensor import SparseConvTensor

IntOrSeq = Union[int, Sequence[int]]


def _expand(name: str, value: IntOrSeq, ndim: int = 3) -> List[int]:
    values = [value] * ndim if isinstance(value, (int, np.integer)) else list(value)
    if len(values) != ndim or not all(isinstance(v, (int, np.integer)) for v in values):
        raise ValueError(f"sparse conv: {name} must be an int or {ndim} ints, got {value!r}")
    return [int(v) for v in values]


class SparseConvolution(SparseModule):
    """Common base of SubMConv3d, SparseConv3d and SparseInverseConv3d (spconv's SparseConvolution).

    spconv-only tuning arguments (algo, fp32_accum, record_voxel_count, large_kernel_fast_algo, act_*)
    are accepted and ignored.
    """

    def __init__(self, ndim: int, in_channels: int, out_channels: int, kernel_size: IntOrSeq = 3,
                 stride: IntOrSeq = 1, padding: IntOrSeq = 0, dilation: IntOrSeq = 1, groups: int = 1,
                 bias: bool = True, subm: bool = False, output_padding: IntOrSeq = 0, transposed: bool = False,
                 inverse: bool = False, indice_key: Optional[str] = None, algo=None, fp32_accum=None,
                 record_voxel_count: bool = False, act_type=None, act_alpha: float = 0, act_beta: float = 0,
                 large_kernel_fast_algo: bool = False, name: Optional[str] = None):
        super().__init__(name=name)
        if ndim != 3:
            raise ValueError(f"sparse conv: only 3-D convolutions are implemented, got ndim={ndim}")
        if groups != 1:
            raise ValueError(f"sparse conv: groups must be 1 (as in spconv), got {groups}")
        if transposed:
            raise ValueError("sparse conv: transposed convolutions are not implemented; use SparseInverseConv3d")
        if in_channels <= 0 or out_channels <= 0:
            raise ValueError(f"sparse conv: channels must be > 0, got in={in_channels}, out={out_channels}")
        self.ndim = ndim
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = _expand("kernel_size", kernel_size)
        self.stride = _expand("stride", stride)
        self.padding = _expand("padding", padding)
        self.dilation = _expand("dilation", dilation)
        self.output_padding = _expand("output_padding", output_padding)
        if min(self.kernel_size) <= 0 or min(self.stride) <= 0 or min(self.dilation) <= 0 or min(self.padding) < 0:
            raise ValueError(f"sparse conv: kernel_size/stride/dilation must be > 0 and padding >= 0, got "
                             f"{self.kernel_size}/{self.stride}/{self.dilation}/{self.padding}")
        if subm and self.stride != [1] * ndim:
            raise ValueError(f"SubMConv3d: stride must be 1, got {self.stride}")
        if inverse and indice_key is None:
            raise ValueError("SparseInverseConv3d: indice_key is required (the key of the SparseConv3d to invert)")
        self.groups = groups
        self.subm = subm
        self.transposed = transposed
        self.inverse = inverse
        self.indice_key = indice_key
        self.algo = algo
        self.fp32_accum = fp32_accum
        self.weight = nn.Parameter(torch.empty(self.out_channels, *self.kernel_size, self.in_channels))
        if bias:
            self.bias = nn.Parameter(torch.empty(self.out_channels))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming-uniform like nn.Conv3d, fan_in = in_channels * prod(kernel_size)."""
        fan_in = self.in_channels * int(np.prod(self.kernel_size))
        bound = 1.0 / math.sqrt(fan_in)
        # kaiming_uniform_(a=sqrt(5)) on fan_in gives the same bound as the bias: 1 / sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        text = (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, padding={self.padding}, dilation={self.dilation}")
        if self.bias is None:
            text += ", bias=False"
        if self.indice_key is not None:
            text += f", indice_key={self.indice_key!r}"
        return text

    def forward(self, input: SparseConvTensor) -> SparseConvTensor:
        if not isinstance(input, SparseConvTensor):
            raise ValueError(f"{type(self).__name__}: expected a SparseConvTensor, got {type(input).__name__}")
        if input.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__}: expected {self.in_channels} input channels, got "
                             f"{input.features.shape[1]}")
        indice_dict = dict(input.indice_dict)
        book = self._rulebook(input, indice_dict)
        features = sparse_conv_features(input.features, self.weight, book, inverse=self.inverse)
        if self.bias is not None:
            features = features + self.bias
        if self.inverse:
            out_indices, out_shape = book.indices, book.spatial_shape
        else:
            out_indices, out_shape = book.out_indices, book.out_spatial_shape
        return SparseConvTensor(features, out_indices, out_shape, input.batch_size, indice_dict=indice_dict,
                                benchmark=input.benchmark)

    def _rulebook(self, input: SparseConvTensor, indice_dict: dict) -> IndiceData:
        """The cached rule book of `indice_key` if there is one (and it fits), else a new one, cached."""
        cached = input.find_indice_pair(self.indice_key)
        if self.inverse:
            return self._check_inverse_reuse(input, cached)
        if cached is not None:
            return self._check_subm_reuse(input, cached)
        if self.subm:
            book = build_subm_rulebook(input.indices, input.spatial_shape, self.kernel_size, self.dilation)
        else:
            book = build_conv_rulebook(input.indices, input.spatial_shape, self.kernel_size, self.stride,
                                       self.padding, self.dilation)
        if self.indice_key is not None:
            indice_dict[self.indice_key] = book
        return book

    def _check_subm_reuse(self, input: SparseConvTensor, cached: IndiceData) -> IndiceData:
        name, key = type(self).__name__, self.indice_key
        if not self.subm:
            raise ValueError(f"{name}: indice_key {key!r} already exists in this sparse tensor; only SubMConv3d "
                             f"layers can share a key")
        if not cached.is_subm:
            raise ValueError(f"{name}: indice_key {key!r} holds a SparseConv3d rule book, not a SubM one")
        if cached.ksize != self.kernel_size or cached.dilation != self.dilation:
            raise ValueError(f"{name}: layers sharing indice_key {key!r} must have the same kernel_size and "
                             f"dilation, expected {cached.ksize}/{cached.dilation}, this layer "
                             f"{self.kernel_size}/{self.dilation}")
        if cached.spatial_shape != input.spatial_shape or cached.indices.shape[0] != input.indices.shape[0]:
            raise ValueError(f"{name}: indice_key {key!r} was built for {cached.indices.shape[0]} sites in "
                             f"{cached.spatial_shape}, input has {input.indices.shape[0]} in {input.spatial_shape}")
        return cached

    def _check_inverse_reuse(self, input: SparseConvTensor, cached: Optional[IndiceData]) -> IndiceData:
        key = self.indice_key
        if cached is None:
            raise ValueError(f"SparseInverseConv3d: indice_key {key!r} not found in the input's indice_dict "
                             f"(known: {sorted(input.indice_dict)})")
        if cached.is_subm:
            raise ValueError(f"SparseInverseConv3d: indice_key {key!r} belongs to a SubMConv3d; it must be a "
                             f"SparseConv3d's")
        if cached.ksize != self.kernel_size:
            raise ValueError(f"SparseInverseConv3d: kernel_size {self.kernel_size} differs from {cached.ksize} "
                             f"of the SparseConv3d with indice_key {key!r}")
        if cached.out_spatial_shape != input.spatial_shape or cached.out_indices.shape[0] != input.indices.shape[0]:
            raise ValueError(f"SparseInverseConv3d: indice_key {key!r} produced {cached.out_indices.shape[0]} sites "
                             f"in {cached.out_spatial_shape}, input has {input.indices.shape[0]} in "
                             f"{input.spatial_shape}")
        return cached


class SubMConv3d(SparseConvolution):
    """Submanifold conv: outputs only at the input sites (same order); stride 1, padding ignored."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: IntOrSeq, stride: IntOrSeq = 1,
                 padding: IntOrSeq = 0, dilation: IntOrSeq = 1, groups: int = 1, bias: bool = True,
                 indice_key: Optional[str] = None, algo=None, fp32_accum=None, large_kernel_fast_algo: bool = False,
                 name: Optional[str] = None, **unused_kwargs):
        super().__init__(3, in_channels, out_channels, kernel_size, stride, padding, dilation, groups, bias,
                         subm=True, indice_key=indice_key, algo=algo, fp32_accum=fp32_accum,
                         large_kernel_fast_algo=large_kernel_fast_algo, name=name)


class SparseConv3d(SparseConvolution):
    """Regular sparse conv: an output wherever the kernel window holds at least one input site."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: IntOrSeq, stride: IntOrSeq = 1,
                 padding: IntOrSeq = 0, dilation: IntOrSeq = 1, groups: int = 1, bias: bool = True,
                 indice_key: Optional[str] = None, algo=None, fp32_accum=None, record_voxel_count: bool = False,
                 large_kernel_fast_algo: bool = False, name: Optional[str] = None, **unused_kwargs):
        super().__init__(3, in_channels, out_channels, kernel_size, stride, padding, dilation, groups, bias,
                         indice_key=indice_key, algo=algo, fp32_accum=fp32_accum,
                         record_voxel_count=record_voxel_count, large_kernel_fast_algo=large_kernel_fast_algo,
                         name=name)


class SparseInverseConv3d(SparseConvolution):
    """Goes back to the input sites of the SparseConv3d that cached `indice_key` (same kernel_size)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: IntOrSeq, indice_key: Optional[str] = None,
                 bias: bool = True, algo=None, fp32_accum=None, large_kernel_fast_algo: bool = False,
                 name: Optional[str] = None, **unused_kwargs):
        super().__init__(3, in_channels, out_channels, kernel_size, bias=bias, inverse=True,
                         indice_key=indice_key, algo=algo, fp32_accum=fp32_accum,
                         large_kernel_fast_algo=large_kernel_fast_algo, name=name)
