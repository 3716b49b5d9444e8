"""Sparse convolution compute over a rule book: per kernel offset, gather -> GEMM -> scatter-add.

Two paths with the same maths:
* CPU (float32/float64), behind an autograd.Function: for small channel counts a fused numba
  gather-GEMM-scatter micro-kernel (serial: no OpenMP region to stall on a busy core); for large ones
  numba gathers rows per offset, torch.mm multiplies them and numba scatter-adds them in pair order.
  Either way the summation order is fixed, so results are bit-identical from run to run.
* any other device (and `backend="torch"`, or a CPU without numba, see `ops._numba`): plain torch ops,
  autograd for free; on CUDA `index_add_` uses float atomics, so results match to rounding but their
  summation order is not fixed.
Under autocast (fp16 on CUDA, bf16 on CPU) the GEMMs run in the low dtype and their sums over kernel offsets
in the features' float32; the output stays float32.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from .. import _numba
from .rulebook import IndiceData


def _kernel_major(weight: torch.Tensor) -> torch.Tensor:
    """(C_out, kD, kH, kW, C_in) -> (K, C_in, C_out) contiguous."""
    c_out, c_in = weight.shape[0], weight.shape[-1]
    return weight.detach().reshape(c_out, -1, c_in).permute(1, 2, 0).contiguous()


# Up to this many weights per kernel offset (C_in * C_out, e.g. 16 x 32) the fused numba micro-kernel
# runs: as fast as torch.mm there on KITTI-size inputs, and single-threaded, so it never waits for a
# busy core. Wider layers go to torch.mm on gathered rows, up to ~1.7x faster for 64 x 64.
_FUSED_MAX_WEIGHTS = 512


def _zeros(shape, dtype: torch.dtype) -> torch.Tensor:
    """CPU zeros filled by numpy: a torch fill this large opens an OpenMP region, whose spinning
    worker would then compete with the serial kernels for the second core."""
    return torch.from_numpy(np.zeros(shape, dtype=np.float32 if dtype == torch.float32 else np.float64))


def _identity_pairs(num: int, centre: int, num_offsets: int):
    """SubM centre as an explicit pair list: every row with itself, at offset `centre` only."""
    rows = np.arange(num, dtype=np.int64)
    ptr = np.zeros(num_offsets + 1, dtype=np.int64)
    ptr[centre + 1:] = num
    return rows, ptr


def _cpu_autocast_dtype() -> Optional[torch.dtype]:
    """bfloat16 inside `torch.autocast('cpu', dtype=torch.bfloat16)`, else None."""
    if torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16:
        return torch.bfloat16
    return None


def _mm(a: torch.Tensor, b: torch.Tensor, low: Optional[torch.dtype]) -> torch.Tensor:
    """a @ b; with `low` (bf16) the GEMM runs in it (oneDNN accumulates in float32) and its result is rounded
    to `low` (the caller adds it to a float32 buffer)."""
    return torch.mm(a.to(low), b.to(low)) if low is not None else torch.mm(a, b)


def _apply_pairs(x: torch.Tensor, w: torch.Tensor, src: np.ndarray, dst: np.ndarray, ptr: np.ndarray,
                 centre: Optional[int], out: torch.Tensor, low: Optional[torch.dtype] = None) -> None:
    """out[dst] += x[src] @ w[k] over every offset's pairs, plus out += x @ w[centre]; w (K, Ci, Co).

    `low` (bf16 under CPU autocast): the torch.mm GEMMs of wide layers run in bf16, the sums over offsets stay in
    `out`'s float32; the fused numba kernel of narrow layers always runs in float32."""
    from . import _cpu_kernels as kernels
    if w.shape[1] * w.shape[2] <= _FUSED_MAX_WEIGHTS:
        if centre is not None:
            rows, centre_ptr = _identity_pairs(x.shape[0], centre, w.shape[0])
            kernels.gather_gemm_scatter(x.numpy(), w.numpy(), rows, rows, centre_ptr, out.numpy())
        kernels.gather_gemm_scatter(x.numpy(), w.numpy(), src, dst, ptr, out.numpy())
        return
    w_low = w.to(low) if low is not None else None
    if centre is not None:
        if low is None:
            out.addmm_(x, w[centre])
        else:
            out.add_(_mm(x, w_low[centre], low))
    counts = np.diff(ptr)
    if counts.max(initial=0) == 0:
        return
    x_buf = x.new_empty(int(counts.max()), w.shape[1])
    y_buf = x.new_empty(int(counts.max()), w.shape[2])
    for k in np.flatnonzero(counts):
        a, b = int(ptr[k]), int(ptr[k + 1])
        kernels.gather_rows(x.numpy(), src, a, b, x_buf.numpy())
        if low is None:
            torch.mm(x_buf[: b - a], w[k], out=y_buf[: b - a])
        else:
            y_buf[: b - a].copy_(_mm(x_buf[: b - a], w_low[k], low))
        kernels.scatter_add_rows(y_buf.numpy(), dst, a, b, out.numpy())


def _weight_grad(x: torch.Tensor, g: torch.Tensor, src: np.ndarray, dst: np.ndarray, ptr: np.ndarray,
                 centre: Optional[int], gw: torch.Tensor, low: Optional[torch.dtype] = None) -> None:
    """gw[k] += x[src]^T g[dst] over every offset's pairs, plus gw[centre] += x^T g; gw (K, Ci, Co)
    (the GEMMs of wide layers in `low` when given, as in `_apply_pairs`)."""
    from . import _cpu_kernels as kernels
    if gw.shape[1] * gw.shape[2] <= _FUSED_MAX_WEIGHTS:
        if centre is not None:
            rows, centre_ptr = _identity_pairs(x.shape[0], centre, gw.shape[0])
            kernels.weight_grad(x.numpy(), g.numpy(), rows, rows, centre_ptr, gw.numpy())
        kernels.weight_grad(x.numpy(), g.numpy(), src, dst, ptr, gw.numpy())
        return
    if centre is not None:
        if low is None:
            gw[centre].addmm_(x.t(), g)
        else:
            gw[centre].add_(_mm(x.t(), g, low))
    counts = np.diff(ptr)
    if counts.max(initial=0) == 0:
        return
    x_buf = x.new_empty(int(counts.max()), gw.shape[1])
    g_buf = g.new_empty(int(counts.max()), gw.shape[2])
    for k in np.flatnonzero(counts):
        a, b = int(ptr[k]), int(ptr[k + 1])
        kernels.gather_rows(x.numpy(), src, a, b, x_buf.numpy())
        kernels.gather_rows(g.numpy(), dst, a, b, g_buf.numpy())
        if low is None:
            gw[k].addmm_(x_buf[: b - a].t(), g_buf[: b - a])
        else:
            gw[k].add_(_mm(x_buf[: b - a].t(), g_buf[: b - a], low))


class _SparseConvCPU(torch.autograd.Function):
    """out[dst] += features[src] @ W_k over the pairs of each offset k (+ identity at `centre`)."""

    @staticmethod
    def forward(ctx, features, weight, src, dst, ptr, centre, num_out):
        x = features.detach().contiguous()
        out = _zeros((num_out, weight.shape[0]), features.dtype)
        low = _cpu_autocast_dtype() if features.dtype == torch.float32 else None
        _apply_pairs(x, _kernel_major(weight), src, dst, ptr, centre, out, low)
        ctx.save_for_backward(x, weight)
        ctx.pairs = (src, dst, ptr, centre)
        ctx.low = low  # the backward GEMMs in the forward's precision
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        src, dst, ptr, centre = ctx.pairs
        g = grad_out.detach().contiguous()
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            w_t = _kernel_major(weight).transpose(1, 2).contiguous()  # (K, C_out, C_in)
            grad_x = _zeros(tuple(x.shape), x.dtype)
            _apply_pairs(g, w_t, dst, src, ptr, centre, grad_x, ctx.low)
        if ctx.needs_input_grad[1]:
            c_out, c_in = weight.shape[0], weight.shape[-1]
            gw = _zeros((len(ptr) - 1, c_in, c_out), weight.dtype)  # (K, C_in, C_out)
            _weight_grad(x, g, src, dst, ptr, centre, gw, ctx.low)
            grad_w = gw.permute(2, 0, 1).reshape(weight.shape)
        return grad_x, grad_w, None, None, None, None, None


def _torch_path(features: torch.Tensor, weight: torch.Tensor, book: IndiceData, inverse: bool,
                num_out: int) -> torch.Tensor:
    c_out, c_in = weight.shape[0], weight.shape[-1]
    w = weight.reshape(c_out, -1, c_in)  # (C_out, K, C_in)
    out = features.new_zeros(num_out, c_out)
    for k, pair in enumerate(book.pairs):
        w_k = w[:, k, :].t()  # (C_in, C_out)
        if pair is None:  # SubM centre: every site with itself
            out = out + (features @ w_k).to(out.dtype)
            continue
        src, dst = (pair[1], pair[0]) if inverse else pair
        if src.shape[0] == 0:
            continue
        # under autocast the product is fp16/bf16: summed into the features' (float32) dtype
        out.index_add_(0, dst, (features.index_select(0, src) @ w_k).to(out.dtype))
    return out


def sparse_conv_features(features: torch.Tensor, weight: torch.Tensor, book: IndiceData,
                         inverse: bool = False, backend: Optional[str] = None) -> torch.Tensor:
    """Output features (N_out, C_out) of a sparse conv.

    features: (N_in, C_in); weight: (C_out, kD, kH, kW, C_in) (spconv >= 2.2 layout).
    inverse=True runs the rule book backwards (SparseInverseConv3d): outputs at `book.indices`.
    backend: None (numba on CPU float32/64, torch elsewhere), "numba" or "torch".
    """
    if backend not in (None, "numba", "torch"):
        raise ValueError(f"sparse conv backend must be None, 'numba' or 'torch', got {backend!r}")
    if features.dtype != weight.dtype or features.device != weight.device:
        raise ValueError(f"sparse conv: features are {features.dtype} on {features.device} but the weight is "
                         f"{weight.dtype} on {weight.device}")
    num_out = (book.indices if inverse else book.out_indices).shape[0]
    numba_ok = features.device.type == "cpu" and features.dtype in (torch.float32, torch.float64)
    if backend == "numba" and not numba_ok:
        raise ValueError(f"the numba sparse conv runs on CPU float32/float64, got {features.dtype} on "
                         f"{features.device}")
    if backend == "numba":
        _numba.require("sparse conv")
    elif backend is None and numba_ok:
        numba_ok = _numba.use_kernels(features.device)
    if backend == "torch" or (backend is None and not numba_ok):
        return _torch_path(features, weight, book, inverse, num_out)
    src, dst = (book.out_rows, book.in_rows) if inverse else (book.in_rows, book.out_rows)
    src, dst, ptr = src.numpy(), dst.numpy(), np.asarray(book.pair_ptr, dtype=np.int64)
    return _SparseConvCPU.apply(features, weight, src, dst, ptr, book.centre, num_out)
