"""Sparse convolution compute over a rule book: per kernel offset, gather -> GEMM -> scatter-add.

Two paths with the same maths:
* CPU (float32/float64), behind an autograd.Function: for small channel counts a fused numba
  gather-GEMM-scatter micro-kernel (serial: no OpenMP region to stall on a busy core); for large ones
  numba gathers the rows of each offset, oneDNN's linear (`ops.onednn`, torch.mm's bits; torch.mm where it is
  missing) multiplies them and numba scatter-adds them in pair order
  (at more than one torch thread the scatter-add and the next offset's gathers run as one numba parallel
  region, split by output row / by pair, see `_RowMover`).
  Either way the summation order is fixed, so results are bit-identical from run to run and at any
  thread count.
  The backward walks the forward's rule book the other way (dst -> src) with the forward's kernel-major
  weight: per offset, the gradient rows g[dst] are gathered once and give both grad_x (g_k @ W_k^T,
  scattered to src) and grad_w[k] (x[src]^T g_k); narrow layers do both in one numba walk over the pairs.
* any other device (and `backend="torch"`, or a CPU without numba, see `ops._numba`): plain torch ops,
  autograd for free; on CUDA `index_add_` uses float atomics, so results match to rounding but their
  summation order is not fixed.
Under autocast (fp16 on CUDA, bf16 on CPU) the GEMMs run in the low dtype and their sums over kernel offsets
in the features' float32; the output stays float32.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch

from .. import _numba, onednn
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


def _mm_into(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor, low: Optional[torch.dtype]) -> None:
    """out = a @ b (out: a contiguous buffer of a's dtype), the GEMM in `low` when given."""
    if low is None:
        torch.mm(a, b, out=out)
    else:
        out.copy_(_mm(a, b, low))


# float32 GEMMs of the wide layers through oneDNN's linear (`ops.onednn`: 2-4x faster than torch.mm's MKL for
# these (rows, 64) @ (64, 64) products on an AMD EPYC, same bits). Row counts are bucketed as in bf16 (`ROW_BUCKET`),
# so oneDNN's primitive cache hits.
ONEDNN_FP32 = True


def _use_onednn(x: torch.Tensor, low: Optional[torch.dtype]) -> bool:
    return ONEDNN_FP32 and low is None and onednn.available(x)


def _rows_times(a: torch.Tensor, w_t: torch.Tensor) -> torch.Tensor:
    return onednn.rows_times(a, w_t)


Gather = Tuple[torch.Tensor, np.ndarray, int, int, torch.Tensor]  # buf[:b - a] = x[rows[a:b]]: (x, rows, a, b, buf)


class _RowMover:
    """The row moves between the GEMMs of the wide layers: scatter-add one offset's products, gather the
    next offset's rows.

    At one torch thread: serial numba loops (no parallel region). At more: one numba parallel region per move,
    each thread adding into its own range of output rows in pair order and copying a slice of each gather;
    so the result is the serial loops', bit for bit, at any thread count. One region per move (not one per
    gather / scatter) keeps the count of thread wake-ups per offset at GEMMs + 1."""

    def __init__(self, dtype: torch.dtype) -> None:
        self.threads = min(torch.get_num_threads(), _numba.numba.config.NUMBA_NUM_THREADS)
        if self.threads > 1:
            _numba.numba.set_num_threads(self.threads)
        self._none = np.empty((0, 0), dtype=np.float32 if dtype == torch.float32 else np.float64)  # no rows
        self._no_rows = np.empty(0, dtype=np.int64)

    def move(self, scatter: Optional[Tuple[torch.Tensor, np.ndarray, int, int, torch.Tensor]] = None,
             gathers: Sequence[Gather] = ()) -> None:
        """scatter = (y, rows, a, b, out): out[rows[a:b]] += y[:b - a]; then every gather (at most two)."""
        from . import _cpu_kernels as kernels
        if self.threads == 1:
            if scatter is not None:
                y, rows, a, b, out = scatter
                kernels.scatter_add_rows(y.numpy(), rows, a, b, out.numpy())
            for x, rows, a, b, buf in gathers:
                kernels.gather_rows(x.numpy(), rows, a, b, buf.numpy())
            return
        none, no_rows = self._none, self._no_rows
        y_args = ((scatter[0].numpy(), scatter[1], scatter[2], scatter[3], scatter[4].numpy()) if scatter is not None
                  else (none, no_rows, 0, 0, none))
        g_args = [(x.numpy(), rows, a, b, buf.numpy()) for x, rows, a, b, buf in gathers]
        g_args += [(none, no_rows, 0, 0, none)] * (2 - len(g_args))
        kernels.move_rows_parallel(*y_args, *g_args[0], *g_args[1], self.threads)


def _apply_pairs(x: torch.Tensor, w: torch.Tensor, src: np.ndarray, dst: np.ndarray, ptr: np.ndarray,
                 centre: Optional[int], num_out: int, low: Optional[torch.dtype] = None) -> torch.Tensor:
    """out (num_out, Co) = x @ w[centre] (SubM) + sum over offsets k of out[dst] += x[src] @ w[k]; x (N, Ci),
    w (K, Ci, Co).

    `low` (bf16 under CPU autocast): the torch.mm GEMMs of wide layers run in bf16, the sums over offsets stay in
    `out`'s float32; the fused numba kernel of narrow layers always runs in float32."""
    from . import _cpu_kernels as kernels
    if w.shape[1] * w.shape[2] <= _FUSED_MAX_WEIGHTS:
        out = _zeros((num_out, w.shape[2]), x.dtype)
        if centre is not None:
            rows, centre_ptr = _identity_pairs(x.shape[0], centre, w.shape[0])
            kernels.gather_gemm_scatter(x.numpy(), w.numpy(), rows, rows, centre_ptr, out.numpy())
        kernels.gather_gemm_scatter(x.numpy(), w.numpy(), src, dst, ptr, out.numpy())
        return out
    w_low = w.to(low) if low is not None else w
    if low is not None and BF16_ROWS:
        return _apply_pairs_bf16_rows(x, w_low, src, dst, ptr, centre, num_out)
    if _use_onednn(x, low):
        return _apply_pairs_onednn(x, w, src, dst, ptr, centre, num_out)
    if centre is not None:  # SubM: the identity term starts the sum (no zero fill)
        out = _mm(x, w_low[centre], low).to(x.dtype)
    else:
        out = _zeros((num_out, w.shape[2]), x.dtype)
    counts = np.diff(ptr)
    if counts.max(initial=0) == 0:
        return out
    offsets = [int(k) for k in np.flatnonzero(counts)]
    x_buf = x.new_empty(int(counts.max()), w.shape[1])
    y_buf = x.new_empty(int(counts.max()), w.shape[2])
    mover = _RowMover(x.dtype)
    mover.move(gathers=[(x, src, int(ptr[offsets[0]]), int(ptr[offsets[0] + 1]), x_buf)])
    for i, k in enumerate(offsets):
        a, b = int(ptr[k]), int(ptr[k + 1])
        _mm_into(x_buf[: b - a], w_low[k], y_buf[: b - a], low)
        following = offsets[i + 1:i + 2]
        mover.move((y_buf, dst, a, b, out), [(x, src, int(ptr[j]), int(ptr[j + 1]), x_buf) for j in following])
    return out


def _apply_pairs_onednn(x: torch.Tensor, w: torch.Tensor, src: np.ndarray, dst: np.ndarray, ptr: np.ndarray,
                        centre: Optional[int], num_out: int) -> torch.Tensor:
    """`_apply_pairs`' wide-layer loop (float32) with oneDNN GEMMs over bucketed row counts; the rows past an
    offset's count hold earlier offsets' (finite) rows and are never scattered."""
    w_t = w.transpose(1, 2).contiguous()  # (K, Co, Ci), a few KB
    out = _rows_times(x, w_t[centre]) if centre is not None else _zeros((num_out, w.shape[2]), x.dtype)
    counts = np.diff(ptr)
    if counts.max(initial=0) == 0:
        return out
    offsets = [int(k) for k in np.flatnonzero(counts)]
    x_buf = x.new_zeros(_bucket(int(counts.max())), w.shape[1])
    mover = _RowMover(x.dtype)
    mover.move(gathers=[(x, src, int(ptr[offsets[0]]), int(ptr[offsets[0] + 1]), x_buf)])
    for i, k in enumerate(offsets):
        a, b = int(ptr[k]), int(ptr[k + 1])
        y = _rows_times(x_buf[: _bucket(b - a)], w_t[k])  # (bucket, Co)
        following = offsets[i + 1:i + 2]
        mover.move((y, dst, a, b, out), [(x, src, int(ptr[j]), int(ptr[j + 1]), x_buf) for j in following])
    return out


# Under CPU bf16 autocast the wide layers cast their input to bf16 once and move bf16 rows (half the bytes, no
# per-offset casts). Each offset's GEMM runs over its row count rounded up to a multiple of `ROW_BUCKET`: oneDNN
# builds (JIT-compiles) a bf16 GEMM per distinct shape, and every training batch brings new row counts, which cost
# 4-6x the GEMM itself when each is new; with buckets the shapes repeat and stay in oneDNN's primitive cache. The
# padded rows are never scattered (forward, grad_x: each output row is its own input row's product) and are zeros
# in the weight gradient's sum.
BF16_ROWS = True
ROW_BUCKET = 256


def _int16(t: torch.Tensor) -> np.ndarray:
    """A bf16 tensor's storage as int16 (numba has no bf16: its kernels move the bit patterns)."""
    return t.view(torch.int16).numpy()


def _bucket(n: int) -> int:
    return -(-n // ROW_BUCKET) * ROW_BUCKET


def _apply_pairs_bf16_rows(x: torch.Tensor, w_low: torch.Tensor, src: np.ndarray, dst: np.ndarray, ptr: np.ndarray,
                           centre: Optional[int], num_out: int) -> torch.Tensor:
    """`_apply_pairs`' wide-layer loop with bf16 rows: x (N, Ci) float32 is cast once, each offset's rows are gathered
    in bf16, multiplied in bf16 (over a bucketed row count) and widened to float32 as they are scatter-added (in
    pair order)."""
    from . import _cpu_kernels as kernels
    x16 = x.to(torch.bfloat16)
    out = (torch.mm(x16, w_low[centre]).to(x.dtype) if centre is not None
           else _zeros((num_out, w_low.shape[2]), x.dtype))
    counts = np.diff(ptr)
    if counts.max(initial=0) == 0:
        return out
    rows = _bucket(int(counts.max()))
    x_buf = x16.new_zeros(rows, w_low.shape[1])  # zeros: the padded rows hold finite values
    y_buf = x16.new_empty(rows, w_low.shape[2])
    x16_np, x_buf_np, y_buf_np, out_np = _int16(x16), _int16(x_buf), _int16(y_buf), out.numpy()
    for k in np.flatnonzero(counts):
        a, b = int(ptr[k]), int(ptr[k + 1])
        n = _bucket(b - a)
        kernels.gather_rows(x16_np, src, a, b, x_buf_np)
        torch.mm(x_buf[:n], w_low[k], out=y_buf[:n])
        kernels.scatter_add_bf16_rows(y_buf_np, dst, a, b, out_np)
    return out


def _grads_bf16_rows(x: torch.Tensor, g: torch.Tensor, w_low: torch.Tensor, src: np.ndarray, dst: np.ndarray,
                     ptr: np.ndarray, centre: Optional[int], want_x: bool,
                     want_w: bool) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """`_grads_gemm` with bf16 rows (see `_apply_pairs_bf16_rows`): g and x cast once, rows moved in bf16, grad_x
    summed in float32, each gw[k] the bf16 GEMM's result widened (the padded rows of g zeroed first)."""
    from . import _cpu_kernels as kernels
    num_k, c_in, c_out = w_low.shape
    g16 = g.to(torch.bfloat16)
    x16 = x.to(torch.bfloat16) if want_w else None
    counts = np.diff(ptr)
    grad_x = gw = None
    if want_x:
        grad_x = (torch.mm(g16, w_low[centre].t()).to(x.dtype) if centre is not None
                  else _zeros(tuple(x.shape), x.dtype))
    if want_w:
        gw = x.new_empty((num_k, c_in, c_out))
        for k in np.flatnonzero(counts == 0):
            if k == centre:
                gw[k].copy_(torch.mm(x16.t(), g16))
            else:
                gw[k].zero_()
    if counts.max(initial=0) == 0:
        return grad_x, gw
    rows = _bucket(int(counts.max()))
    g_buf, y_buf = g16.new_zeros(rows, c_out), g16.new_empty(rows, c_in)
    g16_np, g_buf_np, y_buf_np = _int16(g16), _int16(g_buf), _int16(y_buf)
    if want_w:
        x_buf = x16.new_zeros(rows, c_in)
        x16_np, x_buf_np = _int16(x16), _int16(x_buf)
    for k in np.flatnonzero(counts):
        a, b = int(ptr[k]), int(ptr[k + 1])
        n = _bucket(b - a)
        kernels.gather_rows(g16_np, dst, a, b, g_buf_np)
        if want_w:
            kernels.gather_rows(x16_np, src, a, b, x_buf_np)
            g_buf[b - a:n].zero_()  # the padded rows add nothing to x^T g
            gw[k].copy_(torch.mm(x_buf[:n].t(), g_buf[:n]))
        if want_x:
            torch.mm(g_buf[:n], w_low[k].t(), out=y_buf[:n])
            kernels.scatter_add_bf16_rows(y_buf_np, src, a, b, grad_x.numpy())
    return grad_x, gw


def _grads_fused(x: torch.Tensor, g: torch.Tensor, w: torch.Tensor, src: np.ndarray, dst: np.ndarray,
                 ptr: np.ndarray, centre: Optional[int], want_x: bool,
                 want_w: bool) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """Narrow layers: (grad_x (N, Ci) or None, gw (K, Ci, Co) or None) in one numba walk over the pairs
    (the SubM identity first, as in the forward); x (N, Ci), g (M, Co), w (K, Ci, Co)."""
    from . import _cpu_kernels as kernels
    num_k, c_in, c_out = w.shape
    w_t = w.transpose(1, 2).contiguous()  # (K, Co, Ci), a few KB
    grad_x = _zeros((x.shape[0] if want_x else 0, c_in), x.dtype)
    gw = _zeros((num_k, c_in, c_out) if want_w else (num_k, 0, 0), w.dtype)
    arrays = (x.numpy(), g.numpy(), w_t.numpy())
    if centre is not None:
        rows, centre_ptr = _identity_pairs(x.shape[0], centre, num_k)
        kernels.conv_grads(*arrays, rows, rows, centre_ptr, grad_x.numpy(), gw.numpy(), want_x, want_w)
    kernels.conv_grads(*arrays, src, dst, ptr, grad_x.numpy(), gw.numpy(), want_x, want_w)
    return (grad_x if want_x else None), (gw if want_w else None)


def _grads_gemm(x: torch.Tensor, g: torch.Tensor, w: torch.Tensor, src: np.ndarray, dst: np.ndarray,
                ptr: np.ndarray, centre: Optional[int], want_x: bool, want_w: bool,
                low: Optional[torch.dtype]) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """Wide layers: (grad_x (N, Ci) or None, gw (K, Ci, Co) or None); x (N, Ci), g (M, Co), w (K, Ci, Co).

    One pass per kernel offset k: g_k = g[dst] is gathered once (and x_k = x[src] when gw is wanted), then
    gw[k] = x_k^T g_k and grad_x[src] += g_k @ w[k]^T (scattered in pair order while the next offset's rows are
    gathered). The SubM identity starts both sums (grad_x = g @ w[c]^T, gw[c] = x^T g): no zero fill of grad_x,
    each gw[k] written once. GEMMs in `low` when given, as in `_apply_pairs`."""
    num_k, c_in, c_out = w.shape
    w_low = w.to(low) if low is not None else w
    if low is not None and BF16_ROWS:
        return _grads_bf16_rows(x, g, w_low, src, dst, ptr, centre, want_x, want_w)
    counts = np.diff(ptr)
    grad_x = gw = None
    dnn = _use_onednn(g, low)  # grad_x's GEMMs g_k @ w[k]^T through oneDNN (w[k] itself is its (Ci, Co) weight)
    if want_x:
        if centre is None:
            grad_x = _zeros(tuple(x.shape), x.dtype)
        else:
            grad_x = _rows_times(g, w[centre]) if dnn else _mm(g, w_low[centre].t(), low).to(x.dtype)
    if want_w:
        gw = x.new_empty((num_k, c_in, c_out))
        for k in np.flatnonzero(counts == 0):
            if k == centre:
                _mm_into(x.t(), g, gw[k], low)
            else:
                gw[k].zero_()
    if counts.max(initial=0) == 0:
        return grad_x, gw
    offsets = [int(k) for k in np.flatnonzero(counts)]
    rows = _bucket(int(counts.max())) if dnn else int(counts.max())
    x_buf, g_buf, y_buf = x.new_empty(rows, c_in), g.new_zeros(rows, c_out), x.new_empty(rows, c_in)

    def gathers(k: int) -> List[Gather]:
        a, b = int(ptr[k]), int(ptr[k + 1])
        return [(g, dst, a, b, g_buf)] + ([(x, src, a, b, x_buf)] if want_w else [])

    mover = _RowMover(x.dtype)
    mover.move(gathers=gathers(offsets[0]))
    for i, k in enumerate(offsets):
        a, b = int(ptr[k]), int(ptr[k + 1])
        g_k = g_buf[: b - a]
        if want_w:
            _mm_into(x_buf[: b - a].t(), g_k, gw[k], low)
        y = y_buf
        if want_x and dnn:
            y = _rows_times(g_buf[: _bucket(b - a)], w[k])  # (bucket, Ci); rows past b - a never scattered
        elif want_x:
            _mm_into(g_k, w_low[k].t(), y_buf[: b - a], low)
        following = [row for j in offsets[i + 1:i + 2] for row in gathers(j)]
        mover.move((y, src, a, b, grad_x) if want_x else None, following)
    return grad_x, gw


class _SparseConvCPU(torch.autograd.Function):
    """out[dst] += features[src] @ W_k over the pairs of each offset k (+ identity at `centre`).

    The backward reuses the forward's pair lists (walked dst -> src) and kernel-major weight."""

    @staticmethod
    def forward(ctx, features, weight, src, dst, ptr, centre, num_out):
        x = features.detach().contiguous()
        low = _cpu_autocast_dtype() if features.dtype == torch.float32 else None
        w = _kernel_major(weight)  # (K, C_in, C_out)
        out = _apply_pairs(x, w, src, dst, ptr, centre, num_out, low)
        ctx.save_for_backward(x, weight)  # autograd's in-place check on `weight` also covers its copy `w`
        ctx.w = w
        ctx.pairs = (src, dst, ptr, centre)
        ctx.low = low  # the backward GEMMs in the forward's precision
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        src, dst, ptr, centre = ctx.pairs
        want_x, want_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_x = grad_w = None
        if want_x or want_w:
            g = grad_out.detach().contiguous()
            w = ctx.w
            if w.shape[1] * w.shape[2] <= _FUSED_MAX_WEIGHTS:
                grad_x, gw = _grads_fused(x, g, w, src, dst, ptr, centre, want_x, want_w)
            else:
                grad_x, gw = _grads_gemm(x, g, w, src, dst, ptr, centre, want_x, want_w, ctx.low)
            if gw is not None:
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
