"""pcdet_trail.ops.spconv against a dense conv3d, against itself (CPU numba vs torch rule books, threads,
CUDA) and, when installed, against spconv 2.3.8 (run at 1 thread: its CPU build races at 2)."""
from collections import OrderedDict

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import pcdet_trail.ops.spconv as spconv
from pcdet_trail.ops import _numba, onednn
from pcdet_trail.ops.spconv import functional, rulebook
from pcdet_trail.ops.spconv.functional import sparse_conv_features
from pcdet_trail.ops.spconv.rulebook import build_conv_rulebook, build_subm_rulebook

SHAPE = [7, 9, 8]
requires_numba = pytest.mark.skipif(not _numba.AVAILABLE, reason="compares with the numba kernels, which are "
                                    "off here (PCDET_TRAIL_NO_NUMBA or no numba); test_no_numba.py covers this")


def random_sites(num: int, shape, batch_size: int = 1, seed: int = 0) -> torch.Tensor:
    """`num` distinct active sites (num, 4) int32 [b, z, y, x], in random order."""
    rng = np.random.default_rng(seed)
    cells = int(np.prod(shape))
    keys = rng.choice(batch_size * cells, size=num, replace=False)
    b, rest = np.divmod(keys, cells)
    z, rest = np.divmod(rest, shape[1] * shape[2])
    y, x = np.divmod(rest, shape[2])
    return torch.from_numpy(np.stack([b, z, y, x], 1).astype(np.int32))


def random_tensor(num: int, channels: int, shape=SHAPE, batch_size: int = 1, seed: int = 0,
                  dtype=torch.float32) -> spconv.SparseConvTensor:
    gen = torch.Generator().manual_seed(seed)
    features = torch.randn(num, channels, generator=gen, dtype=dtype)
    return spconv.SparseConvTensor(features, random_sites(num, shape, batch_size, seed), shape, batch_size)


def dense_at(x: spconv.SparseConvTensor, conv: spconv.SparseConvolution, sites: torch.Tensor) -> torch.Tensor:
    """Dense F.conv3d of x's dense tensor, read at `sites` (M, 4)."""
    weight = conv.weight.permute(0, 4, 1, 2, 3)  # (out, in, kD, kH, kW)
    padding = [k // 2 * d for k, d in zip(conv.kernel_size, conv.dilation)] if conv.subm else conv.padding
    stride = [1, 1, 1] if conv.subm else conv.stride
    y = F.conv3d(x.dense(), weight, conv.bias, stride, padding, conv.dilation)  # (B, C, D, H, W)
    return y.permute(0, 2, 3, 4, 1)[tuple(sites.long().unbind(1))]


def dense_active_sites(x: spconv.SparseConvTensor, conv: spconv.SparseConvolution) -> torch.Tensor:
    """Output sites whose receptive field holds an input site, row-major sorted (M, 4)."""
    occupancy = torch.zeros([x.batch_size, 1] + x.spatial_shape, dtype=torch.float64)
    occupancy[(x.indices[:, 0].long(), 0, *x.indices[:, 1:].long().unbind(1))] = 1.0
    ones = torch.ones([1, 1] + conv.kernel_size, dtype=torch.float64)
    hits = F.conv3d(occupancy, ones, None, conv.stride, conv.padding, conv.dilation)[:, 0]
    return hits.nonzero().int()


def sort_rows(sites: torch.Tensor) -> torch.Tensor:
    keys = sites.long()
    key = ((keys[:, 0] * 10_000 + keys[:, 1]) * 10_000 + keys[:, 2]) * 10_000 + keys[:, 3]
    return sites[torch.argsort(key)]


CONV_CASES = [  # kernel, stride, padding, dilation
    (3, 1, 1, 1),
    (3, 2, 1, 1),
    (3, 2, (0, 1, 1), 1),  # VoxelBackBone8x conv4
    ((3, 1, 1), (2, 1, 1), 0, 1),  # conv_out
    (3, 1, 0, 2),
    (2, 2, 0, 1),
    (3, 2, 1, 2),
]


# ----------------------------------------------------------------------------- SparseConvTensor


def test_sparse_tensor_fields_dense_and_replace_feature():
    x = random_tensor(20, 3, batch_size=2, seed=1)
    assert x.indices.dtype == torch.int32 and x.spatial_shape == SHAPE and x.batch_size == 2
    dense = x.dense()
    assert dense.shape == (2, 3, *SHAPE)
    idx = x.indices.long()
    torch.testing.assert_close(dense[idx[:, 0], :, idx[:, 1], idx[:, 2], idx[:, 3]], x.features)
    assert dense.abs().sum() == pytest.approx(x.features.abs().sum().item(), rel=1e-6)
    assert x.dense(channels_first=False).shape == (2, *SHAPE, 3)
    y = x.replace_feature(x.features * 2)
    assert y.indices is x.indices and y.indice_dict is x.indice_dict and y.spatial_shape == SHAPE
    back = spconv.SparseConvTensor.from_dense(x.dense(channels_first=False))
    assert torch.equal(sort_rows(back.indices), sort_rows(x.indices))


def test_sparse_tensor_bad_input_errors():
    features, sites = torch.zeros(4, 2), random_sites(4, SHAPE)
    with pytest.raises(ValueError, match="rows"):
        spconv.SparseConvTensor(features[:3], sites, SHAPE, 1)
    with pytest.raises(ValueError, match="int32"):
        spconv.SparseConvTensor(features, sites.float(), SHAPE, 1)
    with pytest.raises(ValueError, match="batch_size"):
        spconv.SparseConvTensor(features, sites, SHAPE, 0)
    with pytest.raises(ValueError, match="columns"):
        spconv.SparseConvTensor(features, sites, SHAPE[:2], 1)
    with pytest.raises(ValueError, match="replace_feature"):
        spconv.SparseConvTensor(features, sites, SHAPE, 1).features = features
    assert spconv.SparseConvTensor(features, sites.long(), SHAPE, 1).indices.dtype == torch.int32


# ----------------------------------------------------------------------------- against dense conv3d


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("kernel,dilation,bias", [(3, 1, False), (3, 2, True), ((3, 1, 3), 1, True), (5, 1, False)])
def test_subm_equals_dense_conv(seed, kernel, dilation, bias):
    x = random_tensor(60, 3, seed=seed)
    conv = spconv.SubMConv3d(3, 4, kernel, dilation=dilation, bias=bias)
    y = conv(x)
    assert torch.equal(y.indices, x.indices) and y.spatial_shape == x.spatial_shape
    torch.testing.assert_close(y.features, dense_at(x, conv, x.indices), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("kernel,stride,padding,dilation", CONV_CASES)
def test_sparse_conv_equals_dense_conv(seed, kernel, stride, padding, dilation):
    x = random_tensor(50, 3, seed=seed)
    conv = spconv.SparseConv3d(3, 5, kernel, stride, padding, dilation, bias=seed % 2 == 0)
    y = conv(x)
    expected_shape = [(n + 2 * p - d * (k - 1) - 1) // s + 1 for n, k, s, p, d in
                      zip(SHAPE, conv.kernel_size, conv.stride, conv.padding, conv.dilation)]
    assert y.spatial_shape == expected_shape
    assert torch.equal(sort_rows(y.indices), dense_active_sites(x, conv))
    torch.testing.assert_close(y.features, dense_at(x, conv, y.indices), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kernel,stride,padding,dilation", CONV_CASES)
def test_inverse_conv_goes_back_to_input_sites(kernel, stride, padding, dilation):
    x = random_tensor(50, 3, seed=5)
    down = spconv.SparseConv3d(3, 4, kernel, stride, padding, dilation, bias=False, indice_key="down")
    up = spconv.SparseInverseConv3d(4, 2, kernel, indice_key="down", bias=True)
    y = down(x)
    z = up(y)
    assert torch.equal(z.indices, x.indices) and z.spatial_shape == x.spatial_shape
    # inverse conv == conv_transpose3d of the downsampled grid, read at the original sites
    full = [(o - 1) * s - 2 * p + d * (k - 1) + 1 for o, k, s, p, d in
            zip(y.spatial_shape, down.kernel_size, down.stride, down.padding, down.dilation)]
    out_pad = [n - f for n, f in zip(SHAPE, full)]
    dense = F.conv_transpose3d(y.dense(), up.weight.permute(4, 0, 1, 2, 3), up.bias, down.stride, down.padding,
                               out_pad, 1, down.dilation)
    expected = dense.permute(0, 2, 3, 4, 1)[tuple(x.indices.long().unbind(1))]
    torch.testing.assert_close(z.features, expected, atol=1e-5, rtol=1e-5)


def test_batch_of_three_frames_of_different_sizes():
    parts, feats = [], []
    for b, num in enumerate([5, 40, 17]):
        sites = random_sites(num, SHAPE, seed=10 + b)
        sites[:, 0] = b
        parts.append(sites)
        feats.append(torch.randn(num, 2, generator=torch.Generator().manual_seed(b)))
    x = spconv.SparseConvTensor(torch.cat(feats), torch.cat(parts), SHAPE, 3)
    net = spconv.SparseSequential(spconv.SubMConv3d(2, 4, 3, bias=False, indice_key="subm1"),
                                  spconv.SparseConv3d(4, 3, 3, 2, 1, bias=True))
    y = net(x)
    h = net[0](x)
    torch.testing.assert_close(h.features, dense_at(x, net[0], x.indices), atol=1e-5, rtol=1e-5)
    assert torch.equal(sort_rows(y.indices), dense_active_sites(h, net[1]))
    torch.testing.assert_close(y.features, dense_at(h, net[1], y.indices), atol=1e-5, rtol=1e-5)
    assert set(y.indices[:, 0].tolist()) == {0, 1, 2}


# ----------------------------------------------------------------------------- edge cases


def test_empty_input_gives_empty_outputs():
    x = spconv.SparseConvTensor(torch.zeros(0, 4), torch.zeros(0, 4, dtype=torch.int32), SHAPE, 2)
    net = spconv.SparseSequential(spconv.SubMConv3d(4, 8, 3, indice_key="s"), nn.BatchNorm1d(8), nn.ReLU(),
                                  spconv.SparseConv3d(8, 6, 3, 2, 1, indice_key="d"),
                                  spconv.SparseInverseConv3d(6, 5, 3, indice_key="d"))
    y = net(x)
    assert y.features.shape == (0, 5) and y.indices.shape == (0, 4) and y.spatial_shape == SHAPE
    assert y.dense().shape == (2, 5, *SHAPE) and y.dense().abs().sum() == 0


def test_one_voxel_and_grid_border_sites():
    corners = torch.tensor([[0, 0, 0, 0], [0, 6, 8, 7], [0, 0, 8, 0], [0, 6, 0, 7], [0, 3, 4, 7]], dtype=torch.int32)
    for sites in (corners[:1], corners[1:2], corners):
        x = spconv.SparseConvTensor(torch.randn(sites.shape[0], 2), sites, SHAPE, 1)
        for conv in (spconv.SubMConv3d(2, 3, 3, bias=True), spconv.SparseConv3d(2, 3, 3, 2, 1),
                     spconv.SparseConv3d(2, 3, 3, 1, 0), spconv.SparseConv3d(2, 3, (3, 1, 1), (2, 1, 1), 0)):
            y = conv(x)
            if conv.subm:
                assert torch.equal(y.indices, sites)
            else:
                assert torch.equal(sort_rows(y.indices), dense_active_sites(x, conv))
            torch.testing.assert_close(y.features, dense_at(x, conv, y.indices), atol=1e-5, rtol=1e-5)


def test_empty_output_grid_and_outside_sites_are_clear_errors():
    x = random_tensor(3, 2, shape=[2, 9, 9])
    with pytest.raises(ValueError, match="empty output grid"):
        spconv.SparseConv3d(2, 2, 3, 1, 0)(x)
    outside = spconv.SparseConvTensor(torch.randn(2, 2), torch.tensor([[0, 1, 1, 1], [0, 1, 9, 1]]), [2, 9, 9], 1)
    for conv in (spconv.SubMConv3d(2, 2, 3), spconv.SparseConv3d(2, 2, 3, 2, 1)):
        with pytest.raises(ValueError, match="outside"):
            conv(outside)


# ----------------------------------------------------------------------------- rule books


def _both_backends(build, *args):
    return [build(*args, backend=backend) for backend in ("numba", "torch")]


@requires_numba
@pytest.mark.parametrize("seed", [0, 1])
def test_numba_and_torch_rulebooks_are_identical(seed):
    sites = random_sites(80, SHAPE, batch_size=2, seed=seed)
    cases = [_both_backends(build_subm_rulebook, sites, SHAPE, [3, 3, 3], [1, 1, 1]),
             _both_backends(build_subm_rulebook, sites, SHAPE, [3, 1, 5], [2, 1, 1])]
    for case in CONV_CASES:
        k, s, p, d = (spconv.conv._expand("arg", v) for v in case)
        cases.append(_both_backends(build_conv_rulebook, sites, SHAPE, k, s, p, d))
    for fast, ref in cases:
        assert torch.equal(fast.out_indices, ref.out_indices)
        assert len(fast.pairs) == len(ref.pairs)
        for a, b in zip(fast.pairs, ref.pairs):
            assert (a is None) == (b is None)
            if a is not None:
                assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and a[0].dtype == torch.int64


def test_indice_key_reuses_rulebook(monkeypatch):
    x = random_tensor(40, 4, seed=3)
    calls = []
    real = rulebook.build_subm_rulebook

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(spconv.conv, "build_subm_rulebook", counting)
    net = spconv.SparseSequential(spconv.SubMConv3d(4, 4, 3, indice_key="subm1"), nn.ReLU(),
                                  spconv.SubMConv3d(4, 4, 3, indice_key="subm1"))
    y = net(x)
    assert len(calls) == 1
    assert "subm1" in y.indice_dict and "subm1" not in x.indice_dict
    book = y.indice_dict["subm1"]
    assert book.is_subm and book.indice_pair_num.shape == (27,) and book.indice_pair_num[13] == 40
    h = net[0](x)
    torch.testing.assert_close(y.features, dense_at(h.replace_feature(F.relu(h.features)), net[2], x.indices),
                               atol=1e-5, rtol=1e-5)


def test_indice_key_misuse_errors():
    x = random_tensor(30, 2, seed=4)
    y = spconv.SubMConv3d(2, 2, 3, indice_key="k")(x)
    with pytest.raises(ValueError, match="only SubMConv3d"):
        spconv.SparseConv3d(2, 2, 3, 2, 1, indice_key="k")(y)
    with pytest.raises(ValueError, match="same kernel_size"):
        spconv.SubMConv3d(2, 2, 5, indice_key="k")(y)
    with pytest.raises(ValueError, match="not found"):
        spconv.SparseInverseConv3d(2, 2, 3, indice_key="missing")(y)
    with pytest.raises(ValueError, match="SubMConv3d"):
        spconv.SparseInverseConv3d(2, 2, 3, indice_key="k")(y)
    z = spconv.SparseConv3d(2, 2, 3, 2, 1, indice_key="d")(x)
    with pytest.raises(ValueError, match="kernel_size"):
        spconv.SparseInverseConv3d(2, 2, 5, indice_key="d")(z)
    with pytest.raises(ValueError, match="input channels"):
        spconv.SubMConv3d(3, 2, 3)(x)
    with pytest.raises(ValueError, match="stride"):
        spconv.SubMConv3d(2, 2, 3, stride=2)
    with pytest.raises(ValueError, match="groups"):
        spconv.SparseConv3d(2, 2, 3, groups=2)


# ----------------------------------------------------------------------------- threads, autograd


def test_two_threads_are_bit_identical_and_exact(torch_threads):
    shape = [12, 48, 48]
    x = random_tensor(3000, 16, shape=shape, seed=7)
    subm = spconv.SubMConv3d(16, 16, 3, bias=False)  # <= 512 weights per offset: fused micro-kernel
    down = spconv.SparseConv3d(16, 32, 3, 2, 1, bias=False)
    wide = spconv.SubMConv3d(16, 96, 3, bias=False)  # torch.mm path
    with torch_threads(2), torch.no_grad():
        runs = [(subm(x), down(x), wide(x)) for _ in range(2)]
    for a, b in zip(*runs):
        assert torch.equal(a.indices, b.indices) and torch.equal(a.features, b.features)
    with torch.no_grad():
        for conv, y in zip((subm, down, wide), runs[0]):
            torch.testing.assert_close(y.features, dense_at(x, conv, y.indices), atol=1e-5, rtol=1e-5)


def test_two_threads_backward_is_bit_identical(torch_threads, blas_thread_invariant):
    """The same bits run to run at 2 threads, and at 1 vs 2 threads wherever this CPU's BLAS keeps a grad_w-like
    reduction's bits at both thread counts (else to float32 rounding of that reduction)."""
    x = random_tensor(1500, 16, shape=[10, 40, 40], seed=11)
    net = spconv.SparseSequential(spconv.SubMConv3d(16, 16, 3, indice_key="s"),
                                  spconv.SparseConv3d(16, 48, 3, 2, 1, indice_key="d"),  # torch.mm path
                                  spconv.SparseInverseConv3d(48, 8, 3, indice_key="d"))
    weights = torch.linspace(-1, 1, 1500 * 8).view(1500, 8)

    def grads():
        features = x.features.clone().requires_grad_()
        net.zero_grad()
        (net(x.replace_feature(features)).features * weights).sum().backward()
        return [features.grad] + [p.grad.clone() for p in net.parameters()]

    with torch_threads(1):
        single = grads()
    with torch_threads(2):
        runs = [grads(), grads()]
    exact = blas_thread_invariant(1500, 16, 48) and blas_thread_invariant(800, 48, 8)
    for a, b, c in zip(single, *runs):
        assert torch.equal(b, c)
        if exact:
            assert torch.equal(a, b)
        else:
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)


def _torch_path_only(monkeypatch) -> None:
    """Route every layer through the rule books and compute that non-CPU devices run (CUDA's code)."""
    monkeypatch.setattr(rulebook, "_use_numba", lambda device, backend: False)
    monkeypatch.setattr(spconv.conv, "sparse_conv_features",
                        lambda *args, **kwargs: sparse_conv_features(*args, **kwargs, backend="torch"))


def _backbone_like_net() -> spconv.SparseSequential:
    """conv_input, subm, spconv s2, conv4 padding (0, 1, 1), dilated subm, conv_out and an inverse conv."""
    return spconv.SparseSequential(
        spconv.SubMConv3d(3, 8, 3, bias=False, indice_key="subm1"), nn.ReLU(),
        spconv.SparseConv3d(8, 8, 3, 2, 1, bias=True, indice_key="spconv2"),
        spconv.SubMConv3d(8, 8, 3, dilation=2, indice_key="subm2"),
        spconv.SparseConv3d(8, 8, 3, 2, (0, 1, 1), bias=False, indice_key="spconv4"),
        spconv.SparseInverseConv3d(8, 6, 3, indice_key="spconv4"),
        spconv.SparseConv3d(6, 4, (3, 1, 1), (2, 1, 1), bias=False, indice_key="spconv_down2"))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cpu_backend_equals_torch_path_end_to_end(seed, monkeypatch):
    """The CUDA code path, run on CPU tensors, against the numba CPU backend: same sites, same order,
    features to rounding; over a batch of three frames of different sizes, and for an empty input."""
    shape = [13, 21, 19]
    parts, feats = [], []
    for b, num in enumerate([3, 90 + 20 * seed, 41]):
        sites = random_sites(num, shape, seed=100 * seed + b)
        sites[:, 0] = b
        parts.append(sites)
        feats.append(torch.randn(num, 3, generator=torch.Generator().manual_seed(seed * 10 + b)))
    frames = spconv.SparseConvTensor(torch.cat(feats), torch.cat(parts), shape, 3)
    empty = spconv.SparseConvTensor(torch.zeros(0, 3), torch.zeros(0, 4, dtype=torch.int32), shape, 2)
    torch.manual_seed(seed)
    net = _backbone_like_net()
    with torch.no_grad():
        cpu = [net(frames), net(empty)]
        _torch_path_only(monkeypatch)
        device_path = [net(frames), net(empty)]
    for a, b in zip(cpu, device_path):
        assert a.spatial_shape == b.spatial_shape and torch.equal(a.indices, b.indices)
        torch.testing.assert_close(a.features, b.features, atol=1e-5, rtol=1e-5)
        for key in ("subm1", "spconv2", "subm2", "spconv4", "spconv_down2"):
            assert torch.equal(a.indice_dict[key].out_indices, b.indice_dict[key].out_indices)
    assert cpu[1].features.shape == (0, 4)


def _layer_and_input(layer: str, dtype=torch.float64):
    x = random_tensor(12, 2, shape=[4, 5, 4], seed=8, dtype=dtype)
    if layer == "subm":
        return spconv.SubMConv3d(2, 3, 3, bias=True).to(dtype), x
    if layer == "conv":
        return spconv.SparseConv3d(2, 3, 3, 2, 1, bias=True).to(dtype), x
    down = spconv.SparseConv3d(2, 2, 3, 2, 1, indice_key="d").to(dtype)
    source = down(x)
    inverse = spconv.SparseInverseConv3d(2, 3, 3, indice_key="d", bias=True).to(dtype)
    return inverse, source.replace_feature(source.features.detach())


@pytest.mark.parametrize("backend", ["numba", "numba-gemm", "torch"])
@pytest.mark.parametrize("layer", ["subm", "conv", "inverse"])
def test_gradcheck_float64(layer, backend, monkeypatch):
    if backend != "torch" and not _numba.AVAILABLE:
        pytest.skip("numba backend: numba is off here (PCDET_TRAIL_NO_NUMBA or no numba)")
    if backend == "numba-gemm":  # the torch.mm path the CPU takes for large channel counts
        monkeypatch.setattr(functional, "_FUSED_MAX_WEIGHTS", 0)
        backend = "numba"
    conv, source = _layer_and_input(layer)
    book = conv._rulebook(source, dict(source.indice_dict))

    def run(features, weight, bias):
        return sparse_conv_features(features, weight, book, conv.inverse, backend=backend) + bias

    inputs = (source.features.clone().requires_grad_(), conv.weight.detach().clone().requires_grad_(),
              conv.bias.detach().clone().requires_grad_())
    assert torch.autograd.gradcheck(run, inputs, eps=1e-6, atol=1e-6)


@requires_numba
@pytest.mark.parametrize("channels", [(2, 3), (40, 32)])  # fused micro-kernel / torch.mm path
@pytest.mark.parametrize("layer", ["subm", "conv", "inverse"])
def test_numba_and_torch_compute_agree_with_grads(layer, channels):
    conv, source = _layer_and_input(layer, torch.float32)
    book = conv._rulebook(source, dict(source.indice_dict))
    c_in, c_out = channels
    gen = torch.Generator().manual_seed(1)
    source = source.replace_feature(torch.randn(source.features.shape[0], c_in, generator=gen))
    conv.weight = nn.Parameter(torch.randn(c_out, *conv.kernel_size, c_in, generator=gen) * 0.1)
    results = []
    for backend in ("numba", "torch"):
        features = source.features.clone().requires_grad_()
        weight = conv.weight.detach().clone().requires_grad_()
        out = sparse_conv_features(features, weight, book, conv.inverse, backend=backend)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        results.append((out, features.grad, weight.grad))
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="backend"):
        sparse_conv_features(source.features, conv.weight, book, conv.inverse, backend="cuda")


# ----------------------------------------------------------------------------- modules, state_dict


class SparseBasicBlock(spconv.SparseModule):
    """OpenPCDet's residual block shape: conv-bn-relu-conv-bn + identity, relu."""

    def __init__(self, channels: int, indice_key: str):
        super().__init__()
        self.conv1 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=True, indice_key=indice_key)
        self.bn1 = nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)
        self.conv2 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=True, indice_key=indice_key)
        self.bn2 = nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)

    def forward(self, x):
        out = self.conv1(x)
        out = out.replace_feature(F.relu(self.bn1(out.features)))
        out = self.conv2(out)
        out = out.replace_feature(F.relu(self.bn2(out.features) + x.features))
        return out


def test_state_dict_layout_and_sequential_names():
    net = spconv.SparseSequential(
        spconv.SubMConv3d(4, 16, 3, padding=1, bias=False, indice_key="subm1", algo=None, fp32_accum=False),
        nn.BatchNorm1d(16), nn.ReLU(),
        spconv.SparseSequential(SparseBasicBlock(16, "res1")),
        spconv.SparseConv3d(16, 32, (3, 1, 1), (2, 1, 1), padding=0, bias=False, indice_key="spconv_down2"))
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert shapes["0.weight"] == (16, 3, 3, 3, 4) and "0.bias" not in shapes
    assert shapes["1.weight"] == (16,) and "1.running_var" in shapes
    assert shapes["3.0.conv1.weight"] == (16, 3, 3, 3, 16) and shapes["3.0.conv1.bias"] == (16,)
    assert shapes["4.weight"] == (32, 3, 1, 1, 16)
    conv = net[4]
    assert (conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation) == (
        16, 32, [3, 1, 1], [2, 1, 1], [0, 0, 0], [1, 1, 1])
    assert conv.subm is False and conv.inverse is False and conv.indice_key == "spconv_down2"
    assert net[0].subm is True and isinstance(net[0], spconv.conv.SparseConvolution)
    assert len(net) == 5 and isinstance(net[3], spconv.SparseModule)
    y = net.eval()(random_tensor(30, 4, seed=9))
    assert y.features.shape[1] == 32 and {"subm1", "res1", "spconv_down2"} <= set(y.indice_dict)
    named = spconv.SparseSequential(OrderedDict(conv=spconv.SubMConv3d(2, 2, 3)), relu=nn.ReLU())
    assert list(named.state_dict()) == ["conv.weight", "conv.bias"] and len(named) == 2


def test_inverse_conv_signature():
    inv = spconv.SparseInverseConv3d(8, 4, 3, indice_key="spconv2", bias=False)
    assert inv.inverse and not inv.subm and inv.bias is None and tuple(inv.weight.shape) == (4, 3, 3, 3, 8)


# ----------------------------------------------------------------------------- spconv 2.3.8 oracle


def _spconv_oracle():
    sp = pytest.importorskip("spconv.pytorch")
    torch.set_num_threads(1)
    return sp


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("kernel,stride,padding,dilation", CONV_CASES)
def test_matches_spconv_coordinates_and_order(seed, kernel, stride, padding, dilation):
    sp = _spconv_oracle()
    shape = [11, 20, 17]
    x = random_tensor(300, 4, shape=shape, batch_size=2, seed=seed)
    ref = sp.SparseConv3d(4, 5, kernel, stride, padding, dilation, bias=False)
    ours = spconv.SparseConv3d(4, 5, kernel, stride, padding, dilation, bias=False)
    ours.weight.data.copy_(ref.weight.data)
    with torch.no_grad():
        y_ref = ref(sp.SparseConvTensor(x.features, x.indices, shape, 2))
        y = ours(x)
    assert y.spatial_shape == list(y_ref.spatial_shape)
    assert torch.equal(y.indices, y_ref.indices)
    torch.testing.assert_close(y.features, y_ref.features, atol=1e-5, rtol=1e-5)


def test_matches_spconv_subm_and_inverse():
    sp = _spconv_oracle()
    shape = [11, 20, 17]
    x = random_tensor(300, 4, shape=shape, batch_size=2, seed=3)
    ref_net = sp.SparseSequential(sp.SubMConv3d(4, 6, 3, bias=False, indice_key="s"),
                                  sp.SparseConv3d(6, 8, 3, 2, 1, bias=False, indice_key="d"),
                                  sp.SparseInverseConv3d(8, 5, 3, indice_key="d", bias=False))
    net = spconv.SparseSequential(spconv.SubMConv3d(4, 6, 3, bias=False, indice_key="s"),
                                  spconv.SparseConv3d(6, 8, 3, 2, 1, bias=False, indice_key="d"),
                                  spconv.SparseInverseConv3d(8, 5, 3, indice_key="d", bias=False))
    net.load_state_dict(ref_net.state_dict())
    with torch.no_grad():
        y_ref = ref_net(sp.SparseConvTensor(x.features, x.indices, shape, 2))
        y = net(x)
    assert torch.equal(y.indices, y_ref.indices) and torch.equal(y.indices, x.indices)
    torch.testing.assert_close(y.features, y_ref.features, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- CUDA


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU; the CPU path it mirrors is tested")
def test_cuda_equals_cpu():
    x = random_tensor(200, 4, shape=[11, 20, 17], batch_size=2, seed=6)
    net = spconv.SparseSequential(spconv.SubMConv3d(4, 6, 3, indice_key="s"),
                                  spconv.SparseConv3d(6, 8, 3, 2, (0, 1, 1), indice_key="d"),
                                  spconv.SparseInverseConv3d(8, 5, 3, indice_key="d"))
    with torch.no_grad():
        y_cpu = net(x)
        x_gpu = spconv.SparseConvTensor(x.features.cuda(), x.indices.cuda(), x.spatial_shape, x.batch_size)
        y_gpu = net.cuda()(x_gpu)
    assert y_gpu.features.is_cuda and y_gpu.indices.is_cuda
    assert torch.equal(y_gpu.indices.cpu(), y_cpu.indices)
    torch.testing.assert_close(y_gpu.features.cpu(), y_cpu.features, atol=1e-5, rtol=1e-5)
    mid = y_gpu.indice_dict["d"]
    assert torch.equal(mid.out_indices.cpu(), y_cpu.indice_dict["d"].out_indices)


@requires_numba
def test_onednn_float32_gemms_equal_torch_mm(monkeypatch):
    """The wide layers' float32 GEMMs through oneDNN's linear (bucketed row counts, padded rows never scattered)
    give torch.mm's bits: forward, grad_x and grad_w, over SubM, strided and inverse convs."""
    if onednn.LINEAR is None:
        pytest.skip("this torch build has no torch.ops.mkldnn._linear_pointwise: torch.mm runs instead")
    x = random_tensor(2500, 48, shape=[12, 44, 40], seed=5)
    net = spconv.SparseSequential(spconv.SubMConv3d(48, 48, 3, indice_key="s"),
                                  spconv.SparseConv3d(48, 40, 3, 2, 1, indice_key="d"),
                                  spconv.SparseInverseConv3d(40, 24, 3, indice_key="d"))
    weights = torch.randn(1, 24)

    def run():
        features = x.features.clone().requires_grad_()
        net.zero_grad()
        out = net(x.replace_feature(features))
        (out.features * weights).sum().backward()
        return [out.features.detach(), features.grad] + [p.grad.clone() for p in net.parameters()]

    calls = []
    real = functional._rows_times
    monkeypatch.setattr(functional, "_rows_times", lambda a, w: calls.append(a.shape[0]) or real(a, w))
    monkeypatch.setattr(functional, "ONEDNN_FP32", True)
    ours = run()
    # every offset's GEMM over a bucketed row count; only the SubM identity (all 2500 sites) is not bucketed
    assert calls and all(n % functional.ROW_BUCKET == 0 or n == 2500 for n in calls)
    monkeypatch.setattr(functional, "ONEDNN_FP32", False)
    calls.clear()
    theirs = run()
    assert not calls
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)
