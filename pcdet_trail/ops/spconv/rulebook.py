"""Rule books: for every kernel offset, the (input row, output row) pairs a sparse convolution sums over.

Conventions (spconv's, so output sites and their order match spconv 2.3.8 on the CPU):
* kernel offsets are enumerated row-major over (kD, kH, kW); offset `k` at kernel position `kv` links
  input site `i` to output site `o` when `i = o * stride - padding + kv * dilation` (cross-correlation,
  as `torch.nn.functional.conv3d`);
* SparseConv3d output sites are numbered in order of discovery, scanning offsets (outer loop) and input
  rows (inner loop); SubMConv3d output sites are the input sites, in the same order;
* within one offset, pairs are sorted by input row (SparseConv3d) or output row (SubM, offsets before the
  centre; the mirrored offset holds the same pairs swapped). The SubM centre is the identity, stored as None.

The CPU builds the pairs with numba hash tables (`_cpu_kernels`); any other device, and the CPU without
numba (`ops._numba`), uses the torch path below, which gives the same pairs in the same order.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch

from .. import _numba

Pair = Optional[Tuple[torch.Tensor, torch.Tensor]]  # (in_rows, out_rows) int64, None = identity


@dataclass
class IndiceData:
    """A cached rule book (spconv's `IndiceData`), stored in `SparseConvTensor.indice_dict[indice_key]`.

    The pairs of kernel offset k are rows `pair_ptr[k]:pair_ptr[k + 1]` of `in_rows` / `out_rows`.
    """

    out_indices: torch.Tensor  # (N_out, 4) int32 [b, z, y, x]
    indices: torch.Tensor  # (N_in, 4) int32
    in_rows: torch.Tensor  # (P,) int64
    out_rows: torch.Tensor  # (P,) int64
    pair_ptr: List[int]  # (K + 1,)
    spatial_shape: List[int]
    out_spatial_shape: List[int]
    is_subm: bool
    ksize: List[int]
    stride: List[int]
    padding: List[int]
    dilation: List[int]

    @property
    def centre(self) -> Optional[int]:
        """Kernel offset whose pairs are the identity (SubM only; it holds no explicit pair)."""
        return (len(self.pair_ptr) - 1) // 2 if self.is_subm else None

    @property
    def pairs(self) -> List[Pair]:
        """Per kernel offset, (in_rows, out_rows) views; None for the SubM identity."""
        centre = self.centre
        return [None if k == centre else (self.in_rows[a:b], self.out_rows[a:b])
                for k, (a, b) in enumerate(zip(self.pair_ptr[:-1], self.pair_ptr[1:]))]

    @property
    def indice_pair_num(self) -> torch.Tensor:
        """Number of pairs per kernel offset (K,) int32, on the CPU (the SubM centre counts every site)."""
        counts = np.diff(np.asarray(self.pair_ptr))
        if self.is_subm:
            counts[self.centre] = self.indices.shape[0]
        return torch.from_numpy(counts.astype(np.int32))


def out_spatial_shape(spatial_shape: Sequence[int], ksize: Sequence[int], stride: Sequence[int],
                      padding: Sequence[int], dilation: Sequence[int]) -> List[int]:
    """Output grid of a (non-submanifold) convolution: (in + 2p - d(k-1) - 1) // s + 1 per dimension."""
    shape = [(n + 2 * p - d * (k - 1) - 1) // s + 1
             for n, k, s, p, d in zip(spatial_shape, ksize, stride, padding, dilation)]
    if min(shape) <= 0:
        raise ValueError(f"sparse conv: kernel {list(ksize)}, stride {list(stride)}, padding {list(padding)}, "
                         f"dilation {list(dilation)} leave an empty output grid {shape} for input "
                         f"{list(spatial_shape)}")
    return shape


def kernel_offsets(ksize: Sequence[int], device: torch.device) -> torch.Tensor:
    """Kernel positions (K, ndim) int64, row-major over ksize."""
    grids = torch.meshgrid(*[torch.arange(k, device=device) for k in ksize], indexing="ij")
    return torch.stack([g.reshape(-1) for g in grids], dim=1)


def _linear_keys(batch: torch.Tensor, coords: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """Row-major key of (b, *coords) in a grid of `shape`; coords (..., ndim) int64."""
    key = batch
    for dim, size in enumerate(shape):
        key = key * size + coords[..., dim]
    return key


def _subm_half_pairs_torch(indices: torch.Tensor, spatial_shape: Sequence[int], ksize: Sequence[int],
                           dilation: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor, List[int]]:
    """Pairs of the offsets before the centre: sorted keys + searchsorted."""
    device = indices.device
    coords = indices.long()  # (N, 4)
    n = coords.shape[0]
    shape = torch.tensor(spatial_shape, device=device)
    keys = _linear_keys(coords[:, 0], coords[:, 1:], spatial_shape)  # (N,)
    sorted_keys, order = torch.sort(keys)
    offsets = kernel_offsets(ksize, device)
    half = offsets.shape[0] // 2
    centre = torch.tensor([k // 2 for k in ksize], device=device)
    delta = (offsets[:half] - centre) * torch.tensor(list(dilation), device=device)  # (h, 3)
    neighbours = coords[None, :, 1:] + delta[:, None, :]  # (h, N, 3)
    inside = ((neighbours >= 0) & (neighbours < shape)).all(dim=-1)  # (h, N)
    nb_keys = _linear_keys(coords[None, :, 0], neighbours, spatial_shape)  # (h, N)
    pos = torch.searchsorted(sorted_keys, nb_keys).clamp_(max=max(n - 1, 0))
    found = inside & (sorted_keys[pos] == nb_keys)
    k_rows, out_rows = found.nonzero(as_tuple=True)  # offset-major, output rows ascending
    in_rows = order[pos[k_rows, out_rows]]
    counts = found.sum(dim=1).tolist()
    return in_rows, out_rows, counts


def _conv_pairs_torch(indices: torch.Tensor, out_shape: Sequence[int], ksize: Sequence[int], stride: Sequence[int],
                      padding: Sequence[int],
                      dilation: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, List[int]]:
    """All offsets' pairs and the output sites in discovery order (offset-major, then input row)."""
    device = indices.device
    coords = indices.long()  # (N, 4)
    offsets = kernel_offsets(ksize, device)  # (K, 3)
    as_t = lambda v: torch.tensor(list(v), device=device)  # noqa: E731
    numer = coords[None, :, 1:] + as_t(padding) - offsets[:, None, :] * as_t(dilation)  # (K, N, 3)
    out_pos = torch.div(numer, as_t(stride), rounding_mode="floor")
    valid = ((out_pos * as_t(stride) == numer) & (out_pos >= 0) & (out_pos < as_t(out_shape))).all(dim=-1)
    k_rows, in_rows = valid.nonzero(as_tuple=True)  # (P,), offset-major, input rows ascending
    batch = coords[in_rows, 0]
    keys = _linear_keys(batch, out_pos[k_rows, in_rows], out_shape)  # (P,)
    unique_keys, inverse = torch.unique(keys, return_inverse=True)
    num_pairs = keys.shape[0]
    first_seen = torch.full_like(unique_keys, num_pairs).scatter_reduce_(
        0, inverse, torch.arange(num_pairs, device=device), reduce="amin")
    discovery = torch.argsort(first_seen)  # unique key ids in order of first discovery
    rank = torch.empty_like(discovery)
    rank[discovery] = torch.arange(discovery.shape[0], device=device)
    out_rows = rank[inverse]
    out_indices = _decode_keys(unique_keys[discovery], out_shape)
    counts = torch.bincount(k_rows, minlength=offsets.shape[0]).tolist()
    return in_rows, out_rows, out_indices, counts


def _decode_keys(keys: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """Inverse of _linear_keys: (M,) int64 -> (M, 1 + ndim) int32 [b, *coords]."""
    cols = []
    for size in reversed(list(shape)):
        cols.append(keys % size)
        keys = torch.div(keys, size, rounding_mode="floor")
    cols.append(keys)
    return torch.stack(cols[::-1], dim=1).int()


def _use_numba(device: torch.device, backend: Optional[str]) -> bool:
    if backend not in (None, "torch", "numba"):
        raise ValueError(f"rule book backend must be None, 'torch' or 'numba', got {backend!r}")
    if backend == "numba" and device.type != "cpu":
        raise ValueError(f"the numba rule book runs on the CPU only, indices are on {device}")
    if backend == "numba":
        _numba.require("rule book")
        return True
    return backend is None and _numba.use_kernels(device)


def _check_sites(indices: torch.Tensor, spatial_shape: Sequence[int]) -> None:
    """Sites must be [b >= 0, z, y, x] inside the grid (the CPU kernels index tables with them)."""
    if indices.shape[0] == 0:
        return
    if indices.device.type == "cpu":  # numpy: no OpenMP region on the CPU path
        lowest, highest = indices.numpy().min(axis=0).tolist(), indices.numpy().max(axis=0).tolist()
    else:
        lowest, highest = indices.min(dim=0).values.tolist(), indices.max(dim=0).values.tolist()
    if min(lowest) < 0 or any(h >= n for h, n in zip(highest[1:], spatial_shape)):
        raise ValueError(f"sparse conv: indices [b, z, y, x] span {lowest}..{highest}, outside batch >= 0 and "
                         f"spatial_shape {list(spatial_shape)}")


def _pointers(counts: Sequence[int]) -> List[int]:
    return np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).tolist()


def build_subm_rulebook(indices: torch.Tensor, spatial_shape: Sequence[int], ksize: Sequence[int],
                        dilation: Sequence[int], backend: Optional[str] = None) -> IndiceData:
    """Rule book of a submanifold convolution: output sites = input sites, odd kernel sizes only."""
    if any(k % 2 == 0 for k in ksize):
        raise ValueError(f"SubMConv3d: kernel_size must be odd in every dimension, got {list(ksize)}")
    _check_sites(indices, spatial_shape)
    if _use_numba(indices.device, backend):
        from . import _cpu_kernels
        half_in, half_out, counts = _cpu_kernels.subm_half_pairs(indices, spatial_shape, ksize, dilation)
    else:
        half_in, half_out, counts = _subm_half_pairs_torch(indices, spatial_shape, ksize, dilation)
    # offsets after the centre mirror those before it: offset K-1-k holds offset k's pairs swapped
    mirrored_in = list(torch.split(half_out, counts))[::-1]
    mirrored_out = list(torch.split(half_in, counts))[::-1]
    in_rows = torch.cat([half_in] + mirrored_in)
    out_rows = torch.cat([half_out] + mirrored_out)
    pair_ptr = _pointers(list(counts) + [0] + list(counts)[::-1])
    return IndiceData(indices, indices, in_rows, out_rows, pair_ptr, list(spatial_shape), list(spatial_shape),
                      True, list(ksize), [1] * len(ksize), [k // 2 for k in ksize], list(dilation))


def build_conv_rulebook(indices: torch.Tensor, spatial_shape: Sequence[int], ksize: Sequence[int],
                        stride: Sequence[int], padding: Sequence[int], dilation: Sequence[int],
                        backend: Optional[str] = None) -> IndiceData:
    """Rule book of a regular sparse convolution (output site = any site whose window holds an input)."""
    out_shape = out_spatial_shape(spatial_shape, ksize, stride, padding, dilation)
    _check_sites(indices, spatial_shape)
    if _use_numba(indices.device, backend):
        from . import _cpu_kernels
        in_rows, out_rows, out_indices, counts = _cpu_kernels.conv_pairs(
            indices, spatial_shape, out_shape, ksize, stride, padding, dilation)
    else:
        in_rows, out_rows, out_indices, counts = _conv_pairs_torch(
            indices, out_shape, ksize, stride, padding, dilation)
    return IndiceData(out_indices, indices, in_rows, out_rows, _pointers(counts), list(spatial_shape), out_shape,
                      False, list(ksize), list(stride), list(padding), list(dilation))
