"""The CPU sparse conv backward (pcdet_trail.ops.spconv.functional): grad_x and grad_w of SubMConv3d,
SparseConv3d and SparseInverseConv3d against the torch path (autograd through index_add_) in float64, for
narrow layers (fused numba walk) and wide ones (gathered rows + torch.mm + scatter), with the input or the
weight not needing a gradient, with empty kernel offsets and empty inputs; the kernels it is built from
against their serial counterparts, bit for bit at any thread count."""
import numpy as np
import pytest
import torch

import pcdet_trail.ops.spconv as spconv
from pcdet_trail.ops import _numba
from pcdet_trail.ops.spconv import functional
from pcdet_trail.ops.spconv.functional import sparse_conv_features

pytestmark = pytest.mark.skipif(not _numba.AVAILABLE, reason="tests the numba backward, which is off here "
                                "(PCDET_TRAIL_NO_NUMBA or no numba); test_no_numba.py covers the torch path")

SHAPE = [6, 7, 6]
NARROW, WIDE = (3, 5), (24, 40)  # 15 and 960 weights per offset: either side of _FUSED_MAX_WEIGHTS
assert NARROW[0] * NARROW[1] <= functional._FUSED_MAX_WEIGHTS < WIDE[0] * WIDE[1]


def _sites(num: int, seed: int, shape=SHAPE) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    keys = rng.choice(int(np.prod(shape)), size=num, replace=False)
    z, rest = np.divmod(keys, shape[1] * shape[2])
    y, x = np.divmod(rest, shape[2])
    return torch.from_numpy(np.stack([np.zeros_like(z), z, y, x], 1).astype(np.int32))


def _case(layer: str, channels, num: int = 40, seed: int = 0, sites=None):
    """(conv, rule book, input features (N, C_in) float64, inverse flag) for one layer kind."""
    c_in, c_out = channels
    gen = torch.Generator().manual_seed(seed)
    indices = _sites(num, seed) if sites is None else sites
    x = spconv.SparseConvTensor(torch.zeros(indices.shape[0], c_in, dtype=torch.float64), indices, SHAPE, 1)
    if layer == "subm":
        conv = spconv.SubMConv3d(c_in, c_out, 3, bias=False)
    elif layer == "conv":
        conv = spconv.SparseConv3d(c_in, c_out, 3, 2, 1, bias=False)
    else:  # the inverse of a stride-2 conv: its rule book walked backwards
        down = spconv.SparseConv3d(c_in, c_in, 3, 2, 1, bias=False, indice_key="d").double()
        x = down(x)
        conv = spconv.SparseInverseConv3d(c_in, c_out, 3, indice_key="d", bias=False)
    conv = conv.double()
    with torch.no_grad():
        conv.weight.copy_(torch.randn(conv.weight.shape, generator=gen, dtype=torch.float64))
    book = conv._rulebook(x, dict(x.indice_dict))
    features = torch.randn(x.features.shape[0], c_in, generator=gen, dtype=torch.float64)
    return conv, book, features, conv.inverse


def _grads(conv, book, features, inverse, backend, want_x=True, want_w=True):
    """(out, grad_x, grad_w) of sum(out * fixed projection) through `backend`."""
    f = features.clone().requires_grad_(want_x)
    w = conv.weight.detach().clone().requires_grad_(want_w)
    out = sparse_conv_features(f, w, book, inverse, backend=backend)
    proj = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
    if want_x or want_w:
        (out * proj).sum().backward()
    return out.detach(), f.grad, w.grad


def _assert_same_grads(conv, book, features, inverse, want_x=True, want_w=True):
    ours = _grads(conv, book, features, inverse, "numba", want_x, want_w)
    ref = _grads(conv, book, features, inverse, "torch", want_x, want_w)
    for a, b in zip(ours, ref):
        if b is None:
            assert a is None
        else:
            torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)
    return ours


@pytest.mark.parametrize("channels", [NARROW, WIDE], ids=["narrow", "wide"])
@pytest.mark.parametrize("layer", ["subm", "conv", "inverse"])
def test_grads_equal_torch_path_float64(layer, channels):
    conv, book, features, inverse = _case(layer, channels)
    out, grad_x, grad_w = _assert_same_grads(conv, book, features, inverse)
    assert grad_x.abs().sum() > 0 and grad_w.abs().sum() > 0  # a real gradient, not zeros on both sides


@pytest.mark.parametrize("channels", [NARROW, WIDE], ids=["narrow", "wide"])
@pytest.mark.parametrize("layer", ["subm", "conv", "inverse"])
def test_input_or_weight_without_grad(layer, channels, monkeypatch):
    """needs_input_grad False for the features (a first layer) or the weight (frozen): the other gradient is
    the same as with both, the torch path's, and the unneeded one is not computed (narrow: the fused walk is
    told so; wide: no grad_x scatter without grad_x)."""
    from pcdet_trail.ops.spconv import _cpu_kernels as kernels
    conv, book, features, inverse = _case(layer, channels, seed=3)
    full = _grads(conv, book, features, inverse, "numba")
    calls = []
    real_walk, real_move = kernels.conv_grads, functional._RowMover.move
    monkeypatch.setattr(kernels, "conv_grads", lambda *a: (calls.append(a[-2:]), real_walk(*a))[1])
    monkeypatch.setattr(functional._RowMover, "move", lambda self, scatter=None, gathers=(): (
        calls.append("scatter") if scatter is not None else None, real_move(self, scatter, gathers))[1])

    def backward_calls(want_x: bool, want_w: bool):
        f = features.clone().requires_grad_(want_x)
        w = conv.weight.detach().clone().requires_grad_(want_w)
        out = sparse_conv_features(f, w, book, inverse, backend="numba")
        calls.clear()
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum().backward()
        return list(calls), f.grad, w.grad

    walks, gx, gw = backward_calls(False, True)
    assert gx is None and torch.equal(gw, full[2])
    walks_x, gx, gw = backward_calls(True, False)
    assert gw is None and torch.equal(gx, full[1])
    if channels == NARROW:  # SubM: the identity walk, then the pairs'
        passes = 2 if layer == "subm" else 1
        assert walks == [(False, True)] * passes and walks_x == [(True, False)] * passes
    else:
        assert walks == [] and walks_x == ["scatter"] * int((np.diff(book.pair_ptr) > 0).sum())
    _assert_same_grads(conv, book, features, inverse, want_x=False)
    _assert_same_grads(conv, book, features, inverse, want_w=False)


def test_gradcheck_wide_layer_float64():
    """torch.autograd.gradcheck through the wide (GEMM) backward without lowering _FUSED_MAX_WEIGHTS:
    few sites, so the numerical Jacobian stays small."""
    conv, book, features, inverse = _case("subm", (17, 31), num=5, seed=5)

    def run(f, w):
        return sparse_conv_features(f, w, book, inverse, backend="numba")

    inputs = (features.clone().requires_grad_(), conv.weight.detach().clone().requires_grad_())
    assert torch.autograd.gradcheck(run, inputs, eps=1e-6, atol=1e-6, fast_mode=True)


@pytest.mark.parametrize("channels", [NARROW, WIDE], ids=["narrow", "wide"])
@pytest.mark.parametrize("layer", ["subm", "conv"])
def test_empty_offsets_and_empty_inputs(layer, channels):
    """Sites on a line along x: most kernel offsets hold no pair (their grad_w slices must be zeros, the SubM
    centre one x^T g); a lone site (SubM: the centre only); no sites at all."""
    line = torch.tensor([[0, 2, 3, x] for x in range(3)], dtype=torch.int32)
    conv, book, features, inverse = _case(layer, channels, sites=line)
    counts = np.diff(book.pair_ptr)
    assert (counts == 0).sum() >= 20
    _, _, grad_w = _assert_same_grads(conv, book, features, inverse)
    empty = [k for k in np.flatnonzero(counts == 0) if k != book.centre]
    assert torch.equal(grad_w.reshape(grad_w.shape[0], -1, grad_w.shape[-1])[:, empty],
                       torch.zeros_like(grad_w.reshape(grad_w.shape[0], -1, grad_w.shape[-1])[:, empty]))
    conv, book, features, inverse = _case(layer, channels, sites=line[:1])
    _, grad_x, grad_w = _assert_same_grads(conv, book, features, inverse)
    assert grad_x.abs().sum() > 0 and grad_w.abs().sum() > 0
    conv, book, features, inverse = _case(layer, channels, sites=line[:0])
    out, grad_x, grad_w = _grads(conv, book, features, inverse, "numba")
    assert out.shape == (0, channels[1]) and grad_x.shape == (0, channels[0])
    assert torch.equal(grad_w, torch.zeros_like(conv.weight))


@pytest.mark.parametrize("channels", [NARROW, WIDE], ids=["narrow", "wide"])
def test_backward_bit_identical_at_one_and_two_threads(channels, torch_threads, blas_thread_invariant):
    """Float32 grads of a SubM -> SparseConv3d -> SparseInverseConv3d stack: the same bits run to run at 2
    threads, and at 1 vs 2 threads (the wide layers' parallel gathers and scatters split by rows) wherever the
    BLAS's own GEMM is thread-invariant on this CPU; where it is not, 1 vs 2 agree to float32 rounding of the
    GEMM's reduction. Not at 3 on a 2-core machine: MKL's GEMMs then change their blocking, before and after
    this backward alike."""
    c_in, c_out = channels
    torch.manual_seed(0)
    net = spconv.SparseSequential(spconv.SubMConv3d(c_in, c_out, 3, bias=False, indice_key="s"),
                                  spconv.SparseConv3d(c_out, c_out, 3, 2, 1, bias=False, indice_key="d"),
                                  spconv.SparseInverseConv3d(c_out, c_in, 3, indice_key="d", bias=False))
    shape = [10, 30, 30]
    sites = _sites(1200, 4, shape)
    x = spconv.SparseConvTensor(torch.randn(1200, c_in), sites, shape, 1)
    proj = torch.linspace(-1, 1, 1200 * c_in).view(1200, c_in)

    def grads():
        features = x.features.clone().requires_grad_()
        net.zero_grad()
        (net(x.replace_feature(features)).features * proj).sum().backward()
        return [features.grad] + [p.grad.clone() for p in net.parameters()]

    with torch_threads(1):
        single = grads()
    with torch_threads(2):
        runs = [grads(), grads()]
    assert all(torch.equal(a, b) for a, b in zip(*runs))
    fused = c_in * c_out <= functional._FUSED_MAX_WEIGHTS
    if fused or blas_thread_invariant(1200, c_in, c_out):
        assert all(torch.equal(a, b) for a, b in zip(single, runs[0]))
    else:
        for a, b in zip(single, runs[0]):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("num_parts", [1, 2, 3, 7])
def test_parallel_row_moves_equal_serial_loops(num_parts):
    """move_rows_parallel (scatter-add + two gathers in one region), rows repeated (as across offsets) and in
    random order: the serial loops' bits for any number of row ranges; empty parts skipped."""
    from pcdet_trail.ops.spconv import _cpu_kernels as kernels
    rng = np.random.default_rng(0)
    out = rng.standard_normal((50, 9)).astype(np.float32)
    rows = rng.integers(0, 50, 400)
    y = rng.standard_normal((300, 9)).astype(np.float32) * 1e3
    x, g = rng.standard_normal((40, 5)).astype(np.float32), rng.standard_normal((60, 7)).astype(np.float32)
    x_rows, g_rows = rng.integers(0, 40, 90), rng.integers(0, 60, 90)
    serial = [out.copy(), np.zeros((33, 5), np.float32), np.zeros((33, 7), np.float32)]
    kernels.scatter_add_rows(y, rows, 60, 360, serial[0])
    kernels.gather_rows(x, x_rows, 10, 43, serial[1])
    kernels.gather_rows(g, g_rows, 50, 83, serial[2])
    moved = [out.copy(), np.zeros((33, 5), np.float32), np.zeros((33, 7), np.float32)]
    kernels.move_rows_parallel(y, rows, 60, 360, moved[0], x, x_rows, 10, 43, moved[1], g, g_rows, 50, 83,
                               moved[2], num_parts)
    assert all(np.array_equal(a, b) for a, b in zip(serial, moved)) and not np.array_equal(serial[0], out)
    none, no_rows = np.empty((0, 0), np.float32), np.empty(0, np.int64)
    only_gather = np.zeros((33, 5), np.float32)
    kernels.move_rows_parallel(none, no_rows, 0, 0, none, x, x_rows, 10, 43, only_gather, none, no_rows, 0, 0,
                               none, num_parts)
    assert np.array_equal(only_gather, serial[1])


def test_fused_grads_kernel_equals_the_two_serial_kernels():
    """conv_grads (one walk for both gradients) against gather_gemm_scatter over the transposed weight
    (grad_x) and weight_grad (grad_w): the same summation order, so the same bits."""
    from pcdet_trail.ops.spconv import _cpu_kernels as kernels
    rng = np.random.default_rng(1)
    x = rng.standard_normal((30, 4)).astype(np.float32)
    g = rng.standard_normal((25, 6)).astype(np.float32)
    w = rng.standard_normal((3, 4, 6)).astype(np.float32)  # (K, Ci, Co)
    ptr = np.array([0, 7, 7, 18])  # offset 1 empty; 7 and 11 pairs: the 4-pair blocks and their tails
    src, dst = rng.integers(0, 30, 18), rng.integers(0, 25, 18)
    w_t = np.ascontiguousarray(w.transpose(0, 2, 1))
    grad_x, gw = np.zeros_like(x), np.zeros_like(w)
    kernels.conv_grads(x, g, w_t, src, dst, ptr, grad_x, gw, True, True)
    ref_x, ref_w = np.zeros_like(x), np.zeros_like(w)
    kernels.gather_gemm_scatter(g, w_t, dst, src, ptr, ref_x)
    kernels.weight_grad(x, g, src, dst, ptr, ref_w)
    assert np.array_equal(grad_x, ref_x) and np.array_equal(gw, ref_w)
    assert not gw[1].any() and gw[0].any()
