"""numba CPU kernels: rule books (open-addressing hash tables over linear site keys) and the compute.

Serial loops on purpose: the pairs and their order must be the same at any thread count, and
they match the torch path of `rulebook.py` exactly (same sites, same order). The one parallel kernel,
`move_rows_parallel`, splits its scatter-add by output row (each row's additions in pair order) and
its gathers by pair, so its result does not depend on the thread count either.
"""
from __future__ import annotations

import math
from typing import List, Sequence, Tuple

import numpy as np
import torch

from .. import _numba
from .._numba import njit

prange = _numba.numba.prange if _numba.AVAILABLE else range

_EMPTY = np.int64(-1)
_FIB = np.uint64(11400714819323198485)  # 2**64 / golden ratio, Fibonacci hashing
_MAX_FILTER_CELLS = 1 << 24  # occupancy filters up to 16 MB, else every lookup goes to the table


@njit(cache=True)
def _new_table(bits):
    return np.full(1 << bits, _EMPTY, dtype=np.int64), np.empty(1 << bits, dtype=np.int64)


@njit(cache=True, inline="always")
def _slot(key, bits):
    return np.int64((np.uint64(key) * _FIB) >> np.uint64(64 - bits))


@njit(cache=True)
def _find_slot(table_keys, bits, key):
    """Slot holding `key`, or the empty slot where it would go (linear probing)."""
    mask = (1 << bits) - 1
    slot = _slot(key, bits)
    while table_keys[slot] != key and table_keys[slot] != _EMPTY:
        slot = (slot + 1) & mask
    return slot


@njit(cache=True)
def _grow(table_keys, table_vals, bits):
    """The same entries in a table twice as large."""
    new_keys, new_vals = _new_table(bits + 1)
    for s in range(table_keys.shape[0]):
        if table_keys[s] != _EMPTY:
            slot = _find_slot(new_keys, bits + 1, table_keys[s])
            new_keys[slot] = table_keys[s]
            new_vals[slot] = table_vals[s]
    return new_keys, new_vals


@njit(cache=True)
def _bits_for(num_keys):
    bits = 4
    while (1 << bits) < 2 * num_keys:
        bits += 1
    return bits


@njit(cache=True)
def _subm_kernel(coords, shape, deltas, use_filters):
    """coords (N, 4) int32, shape (3,), deltas (h, 3) -> in rows (P,), out rows (P,), counts (h,).

    Before probing the hash table, a neighbour must lie in an occupied (b, z, y) row and an occupied
    (b, z, x) column: two small byte maps that reject most empty neighbours cheaply.
    """
    n = coords.shape[0]
    h = deltas.shape[0]
    d0, d1, d2 = shape[0], shape[1], shape[2]
    num_batch = 1
    for i in range(n):
        num_batch = max(num_batch, coords[i, 0] + 1)
    rows = np.zeros(num_batch * d0 * d1 if use_filters else 1, dtype=np.uint8)  # only read if use_filters
    cols = np.zeros(num_batch * d0 * d2 if use_filters else 1, dtype=np.uint8)
    bits = _bits_for(n)
    table_keys, table_vals = _new_table(bits)
    for i in range(n):
        bz = np.int64(coords[i, 0]) * d0 + coords[i, 1]
        if use_filters:
            rows[bz * d1 + coords[i, 2]] = 1
            cols[bz * d2 + coords[i, 3]] = 1
        key = (bz * d1 + coords[i, 2]) * d2 + coords[i, 3]
        slot = _find_slot(table_keys, bits, key)
        table_keys[slot] = key
        table_vals[slot] = i
    in_rows = np.empty(h * n, dtype=np.int64)  # offset-major, written sequentially
    out_rows = np.empty(h * n, dtype=np.int64)
    counts = np.zeros(h, dtype=np.int64)
    c = 0
    for k in range(h):
        dz, dy, dx = deltas[k, 0], deltas[k, 1], deltas[k, 2]
        start = c
        for o in range(n):
            z = coords[o, 1] + dz
            y = coords[o, 2] + dy
            x = coords[o, 3] + dx
            if z < 0 or z >= d0 or y < 0 or y >= d1 or x < 0 or x >= d2:
                continue
            bz = np.int64(coords[o, 0]) * d0 + z
            if use_filters and (rows[bz * d1 + y] == 0 or cols[bz * d2 + x] == 0):
                continue
            key = (bz * d1 + y) * d2 + x
            slot = _find_slot(table_keys, bits, key)
            if table_keys[slot] == key:
                in_rows[c] = table_vals[slot]
                out_rows[c] = o
                c += 1
        counts[k] = c - start
    return in_rows[:c], out_rows[:c], counts


@njit(cache=True)
def _axis_outputs(coords, axis, in_size, size, out_size, stride, padding, dilation):
    """(k, N): output coordinate along `axis` reached from each input through kernel tap k, or -1.

    The division is done once per coordinate value (a small table), not once per input.
    """
    table = np.full((size, in_size), -1, dtype=np.int64)
    for kk in range(size):
        for v in range(in_size):
            num = v + padding - kk * dilation
            if num >= 0 and num % stride == 0 and num // stride < out_size:
                table[kk, v] = num // stride
    n = coords.shape[0]
    q = np.empty((size, n), dtype=np.int64)
    for kk in range(size):
        for i in range(n):
            q[kk, i] = table[kk, coords[i, axis]]
    return q


@njit(cache=True)
def _conv_offset_pairs(coords, qz, qy, qx, out_shape, table_keys, table_vals, bits, out_coords, num_out,
                       in_rows, out_rows, c, first):
    """Pairs of one kernel offset from input row `first` on (qz/qy/qx: (N,) output coordinates or -1).

    Stops early when the table gets half full; returns (num_out, c, next input row).
    """
    o0, o1, o2 = out_shape[0], out_shape[1], out_shape[2]
    half = table_keys.shape[0] // 2
    for i in range(first, coords.shape[0]):
        if num_out >= half:
            return num_out, c, i
        z, y, x = qz[i], qy[i], qx[i]
        if z < 0 or y < 0 or x < 0:
            continue
        b = coords[i, 0]
        key = ((np.int64(b) * o0 + z) * o1 + y) * o2 + x
        slot = _find_slot(table_keys, bits, key)
        if table_keys[slot] == _EMPTY:
            table_keys[slot] = key
            table_vals[slot] = num_out
            out_coords[num_out, 0] = b
            out_coords[num_out, 1] = z
            out_coords[num_out, 2] = y
            out_coords[num_out, 3] = x
            num_out += 1
        in_rows[c] = i
        out_rows[c] = table_vals[slot]
        c += 1
    return num_out, c, coords.shape[0]


@njit(cache=True)
def _conv_kernel(coords, in_shape, out_shape, ksize, stride, padding, dilation, max_out_per_site):
    """Pairs (P,) in discovery order (offset-major, then input rows), counts (K,), output sites (M, 4)."""
    n = coords.shape[0]
    num_k = ksize[0] * ksize[1] * ksize[2]
    qz = _axis_outputs(coords, 1, in_shape[0], ksize[0], out_shape[0], stride[0], padding[0], dilation[0])
    qy = _axis_outputs(coords, 2, in_shape[1], ksize[1], out_shape[1], stride[1], padding[1], dilation[1])
    qx = _axis_outputs(coords, 3, in_shape[2], ksize[2], out_shape[2], stride[2], padding[2], dilation[2])
    bits = _bits_for(2 * n)
    table_keys, table_vals = _new_table(bits)
    cap = max(1, n * max_out_per_site)
    out_coords = np.empty((cap, 4), dtype=np.int32)
    in_rows = np.empty(cap, dtype=np.int64)  # written sequentially
    out_rows = np.empty(cap, dtype=np.int64)
    counts = np.zeros(num_k, dtype=np.int64)
    num_out = 0
    c = 0
    for k in range(num_k):
        kz, ky, kx = k // (ksize[1] * ksize[2]), (k // ksize[2]) % ksize[1], k % ksize[2]
        start = c
        first = 0
        while first < n:
            num_out, c, first = _conv_offset_pairs(coords, qz[kz], qy[ky], qx[kx], out_shape, table_keys,
                                                   table_vals, bits, out_coords, num_out, in_rows, out_rows, c, first)
            if first < n:  # half full: double the table and go on (load factor stays <= 1/2)
                table_keys, table_vals = _grow(table_keys, table_vals, bits)
                bits += 1
        counts[k] = c - start
    return in_rows[:c].copy(), out_rows[:c].copy(), counts, out_coords[:num_out].copy()


def _max_outputs_per_site(ksize: Sequence[int], stride: Sequence[int], dilation: Sequence[int]) -> int:
    """Upper bound of the output sites one input reaches: per dim, kernel taps kv with kv * d = r (mod s)."""
    periods = [s // math.gcd(s, d) for s, d in zip(stride, dilation)]
    return int(np.prod([-(-k // t) for k, t in zip(ksize, periods)]))


def subm_half_pairs(indices: torch.Tensor, spatial_shape: Sequence[int], ksize: Sequence[int],
                    dilation: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor, List[int]]:
    coords = np.ascontiguousarray(indices.numpy(), dtype=np.int32)  # (N, 4)
    grid = np.array(np.meshgrid(*[np.arange(k) for k in ksize], indexing="ij")).reshape(len(ksize), -1).T
    half = grid.shape[0] // 2
    deltas = ((grid[:half] - np.array(ksize) // 2) * np.array(dilation)).astype(np.int64)  # (h, 3)
    num_batch = int(coords[:, 0].max()) + 1 if coords.shape[0] else 1
    use_filters = num_batch * spatial_shape[0] * max(spatial_shape[1], spatial_shape[2]) <= _MAX_FILTER_CELLS
    in_rows, out_rows, counts = _subm_kernel(coords, np.array(spatial_shape, dtype=np.int64), deltas, use_filters)
    return torch.from_numpy(in_rows.copy()), torch.from_numpy(out_rows.copy()), counts.tolist()


def conv_pairs(indices: torch.Tensor, spatial_shape: Sequence[int], out_shape: Sequence[int], ksize: Sequence[int],
               stride: Sequence[int], padding: Sequence[int],
               dilation: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, List[int]]:
    coords = np.ascontiguousarray(indices.numpy(), dtype=np.int32)
    as_i64 = lambda v: np.array(list(v), dtype=np.int64)  # noqa: E731
    in_rows, out_rows, counts, out_coords = _conv_kernel(
        coords, as_i64(spatial_shape), as_i64(out_shape), as_i64(ksize), as_i64(stride), as_i64(padding),
        as_i64(dilation), _max_outputs_per_site(ksize, stride, dilation))
    return torch.from_numpy(in_rows), torch.from_numpy(out_rows), torch.from_numpy(out_coords), counts.tolist()


# ----------------------------------------------------------------------------- compute
# FMA contraction only (no reassociation): one fixed summation order, so results are bit-identical
# from run to run; serial loops, so they do not depend on the thread count either.
_FASTMATH = {"contract"}


@njit(cache=True, fastmath=_FASTMATH)
def gather_gemm_scatter(x, w, src, dst, ptr, out):
    """out[dst[p]] += x[src[p]] @ w[k] for the pairs p of every offset k; x (N, Ci), w (K, Ci, Co).

    Pairs go four at a time: four independent accumulator rows keep the FMA units busy where a
    single row would wait on each previous add (a 4-row GEMM micro-kernel over gathered rows).
    """
    c_in, c_out = w.shape[1], w.shape[2]
    acc = np.empty((4, c_out), dtype=out.dtype)
    for k in range(w.shape[0]):
        w_k = w[k]
        p, end = ptr[k], ptr[k + 1]
        while p + 4 <= end:
            i0, i1, i2, i3 = src[p], src[p + 1], src[p + 2], src[p + 3]
            acc[:] = 0
            for ci in range(c_in):
                x0, x1, x2, x3 = x[i0, ci], x[i1, ci], x[i2, ci], x[i3, ci]
                w_row = w_k[ci]
                for co in range(c_out):
                    wv = w_row[co]
                    acc[0, co] += x0 * wv
                    acc[1, co] += x1 * wv
                    acc[2, co] += x2 * wv
                    acc[3, co] += x3 * wv
            for j in range(4):
                out_row = out[dst[p + j]]
                for co in range(c_out):
                    out_row[co] += acc[j, co]
            p += 4
        while p < end:  # the last 0-3 pairs of this offset
            x_row = x[src[p]]
            acc[0] = 0
            for ci in range(c_in):
                xv = x_row[ci]
                w_row = w_k[ci]
                for co in range(c_out):
                    acc[0, co] += xv * w_row[co]
            out_row = out[dst[p]]
            for co in range(c_out):
                out_row[co] += acc[0, co]
            p += 1


@njit(cache=True, fastmath=_FASTMATH)
def weight_grad(x, g, src, dst, ptr, gw):
    """gw[k] += x[src[p]]^T g[dst[p]] over the pairs of every offset k; gw (K, Ci, Co).

    Four pairs per update of a gw row, so each row is loaded and stored once per four pairs.
    """
    c_in, c_out = gw.shape[1], gw.shape[2]
    for k in range(gw.shape[0]):
        gw_k = gw[k]
        p, end = ptr[k], ptr[k + 1]
        while p + 4 <= end:
            i0, i1, i2, i3 = src[p], src[p + 1], src[p + 2], src[p + 3]
            g0, g1, g2, g3 = g[dst[p]], g[dst[p + 1]], g[dst[p + 2]], g[dst[p + 3]]
            for ci in range(c_in):
                x0, x1, x2, x3 = x[i0, ci], x[i1, ci], x[i2, ci], x[i3, ci]
                gw_row = gw_k[ci]
                for co in range(c_out):
                    gw_row[co] += x0 * g0[co] + x1 * g1[co] + x2 * g2[co] + x3 * g3[co]
            p += 4
        while p < end:  # the last 0-3 pairs of this offset
            x_row = x[src[p]]
            g_row = g[dst[p]]
            for ci in range(c_in):
                xv = x_row[ci]
                gw_row = gw_k[ci]
                for co in range(c_out):
                    gw_row[co] += xv * g_row[co]
            p += 1


@njit(cache=True)
def gather_rows(x, rows, start, end, buf):
    """buf[j] = x[rows[start + j]] for j < end - start."""
    for p in range(start, end):
        x_row = x[rows[p]]
        buf_row = buf[p - start]
        for c in range(x_row.shape[0]):
            buf_row[c] = x_row[c]


@njit(cache=True)
def scatter_add_rows(y, rows, start, end, out):
    """out[rows[start + j]] += y[j] for j < end - start, in order."""
    for p in range(start, end):
        out_row = out[rows[p]]
        y_row = y[p - start]
        for c in range(out_row.shape[0]):
            out_row[c] += y_row[c]


@njit(cache=True)
def scatter_add_bf16_rows(y16, rows, start, end, out):
    """out[rows[start + j]] += float32(y[j]) for j < end - start, in order; y16 holds bfloat16 values as their int16
    bit patterns (a bf16 tensor viewed as int16: numba has no bf16), out is float32. A bf16 value is the top half
    of a float32, so widening it is exact: the sums equal `scatter_add_rows` over the same values in float32."""
    c_out = out.shape[1]
    bits = np.empty(c_out, dtype=np.uint32)
    vals = bits.view(np.float32)
    for p in range(start, end):
        y_row = y16[p - start]
        for c in range(c_out):
            bits[c] = np.uint32(np.int64(y_row[c]) & 0xFFFF) << np.uint32(16)
        out_row = out[rows[p]]
        for c in range(c_out):
            out_row[c] += vals[c]


@njit(cache=True, fastmath=_FASTMATH)
def conv_grads(x, g, w_t, src, dst, ptr, grad_x, gw, want_x, want_w):
    """Both gradients of out[dst[p]] += x[src[p]] @ w[k] in one walk over the pairs (narrow layers).

    grad_x[src[p]] += g[dst[p]] @ w_t[k] when `want_x`, gw[k] += x[src[p]]^T g[dst[p]] when `want_w`;
    x (N, Ci), g (M, Co), w_t (K, Co, Ci) (the weight transposed), gw (K, Ci, Co). Each g row is gathered
    once for both products. Four pairs at a time, with the summation order of `gather_gemm_scatter`
    (grad_x) and `weight_grad` (gw), so the results equal those two kernels run one after the other.
    """
    c_out, c_in = w_t.shape[1], w_t.shape[2]
    acc = np.empty((4, c_in), dtype=grad_x.dtype)
    for k in range(w_t.shape[0]):
        wt_k, gw_k = w_t[k], gw[k]
        p, end = ptr[k], ptr[k + 1]
        while p + 4 <= end:
            i0, i1, i2, i3 = src[p], src[p + 1], src[p + 2], src[p + 3]
            g0, g1, g2, g3 = g[dst[p]], g[dst[p + 1]], g[dst[p + 2]], g[dst[p + 3]]
            if want_x:
                acc[:] = 0
                for co in range(c_out):
                    v0, v1, v2, v3 = g0[co], g1[co], g2[co], g3[co]
                    wt_row = wt_k[co]
                    for ci in range(c_in):
                        wv = wt_row[ci]
                        acc[0, ci] += v0 * wv
                        acc[1, ci] += v1 * wv
                        acc[2, ci] += v2 * wv
                        acc[3, ci] += v3 * wv
                for j in range(4):
                    gx_row = grad_x[src[p + j]]
                    for ci in range(c_in):
                        gx_row[ci] += acc[j, ci]
            if want_w:
                for ci in range(c_in):
                    x0, x1, x2, x3 = x[i0, ci], x[i1, ci], x[i2, ci], x[i3, ci]
                    gw_row = gw_k[ci]
                    for co in range(c_out):
                        gw_row[co] += x0 * g0[co] + x1 * g1[co] + x2 * g2[co] + x3 * g3[co]
            p += 4
        while p < end:  # the last 0-3 pairs of this offset
            i0 = src[p]
            g0 = g[dst[p]]
            if want_x:
                acc[0] = 0
                for co in range(c_out):
                    v0 = g0[co]
                    wt_row = wt_k[co]
                    for ci in range(c_in):
                        acc[0, ci] += v0 * wt_row[ci]
                gx_row = grad_x[i0]
                for ci in range(c_in):
                    gx_row[ci] += acc[0, ci]
            if want_w:
                x_row = x[i0]
                for ci in range(c_in):
                    xv = x_row[ci]
                    gw_row = gw_k[ci]
                    for co in range(c_out):
                        gw_row[co] += xv * g0[co]
            p += 1


@njit(cache=True, parallel=True)
def move_rows_parallel(y, y_rows, y_start, y_end, out, x, x_rows, x_start, x_end, x_buf, g, g_rows, g_start,
                       g_end, g_buf, num_parts):
    """One parallel region for the row moves between two GEMMs of the wide layers:
    out[y_rows[y_start + j]] += y[j] (a scatter-add, as `scatter_add_rows`), then
    x_buf[j] = x[x_rows[x_start + j]] and g_buf[j] = g[g_rows[g_start + j]] (gathers; empty ranges skip).

    Task t of `num_parts` adds into the t-th range of out rows, in pair order, and copies the t-th slice of
    each gather: the same result for any `num_parts` and thread count.
    """
    num_out = out.shape[0]
    num_x, num_g = x_end - x_start, g_end - g_start
    for t in prange(num_parts):
        lo, hi = t * num_out // num_parts, (t + 1) * num_out // num_parts
        for p in range(y_start, y_end):
            r = y_rows[p]
            if r >= lo and r < hi:
                out_row = out[r]
                y_row = y[p - y_start]
                for c in range(out_row.shape[0]):
                    out_row[c] += y_row[c]
        for j in range(t * num_x // num_parts, (t + 1) * num_x // num_parts):
            x_row = x[x_rows[x_start + j]]
            buf_row = x_buf[j]
            for c in range(x_row.shape[0]):
                buf_row[c] = x_row[c]
        for j in range(t * num_g // num_parts, (t + 1) * num_g // num_parts):
            g_row = g[g_rows[g_start + j]]
            buf_row = g_buf[j]
            for c in range(g_row.shape[0]):
                buf_row[c] = g_row[c]
