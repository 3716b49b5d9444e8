"""Ball query and kNN backends: hand cases, brute-force oracles, CPU backend == device (torch) backend."""
import numpy as np
import pytest
import torch

from pcdet_trail.ops import neighbors

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def kitti_scale_points(seed: int, num: int) -> torch.Tensor:
    """Points spread over a KITTI-sized range, with a dense blob so that some balls overflow nsample."""
    rng = np.random.default_rng(seed)
    sparse = rng.uniform([0, -40, -3], [70.4, 40, 1], (num // 2, 3))
    dense = rng.normal([35, 10, -1], [1.0, 1.0, 0.3], (num - num // 2, 3))
    return torch.from_numpy(np.concatenate([sparse, dense]).astype(np.float32)[rng.permutation(num)])


def brute_force_ball_query(points: np.ndarray, centres: np.ndarray, radius: float, nsample: int):
    idx = np.zeros((len(centres), nsample), dtype=np.int64)
    count = np.zeros(len(centres), dtype=np.int64)
    r2 = np.float32(radius) * np.float32(radius)
    for m, c in enumerate(centres):
        d = c[None, :] - points
        hits = np.nonzero(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2] < r2)[0][:nsample]
        if len(hits):
            idx[m] = hits[0]
            idx[m, :len(hits)] = hits
        count[m] = len(hits)
    return idx, count


def test_ball_query_hand_case():
    points = torch.tensor([[5.0, 0, 0], [0.1, 0, 0], [9, 9, 9], [0, 0.2, 0], [0, 0, -0.3], [0, 0, 0.4],
                           [1.0, 0, 0]])
    centres = torch.tensor([[0.0, 0, 0], [20.0, 20, 20], [5.0, 0, 0.5]])
    for backend in (neighbors.ball_query_cpu, neighbors.ball_query_torch, neighbors.ball_query):
        idx, count = backend(points, centres, 1.0, 6)
        # point 6 lies at d^2 = r^2 exactly: outside (strict inequality), as in OpenPCDet
        assert idx[0].tolist() == [1, 3, 4, 5, 1, 1]  # index order, padded with the first found
        assert idx[1].tolist() == [0] * 6 and count[1] == 0  # empty ball: all zeros
        assert idx[2].tolist() == [0] * 6 and count[2] == 1  # one point, index 0, repeated
        assert count[0] == 4
        idx, count = backend(points, centres[:1], 1.0, 2)
        assert idx[0].tolist() == [1, 3] and count[0] == 2  # the first nsample in index order


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("radius,nsample", [(0.4, 16), (1.2, 64)])
def test_ball_query_backends_match_brute_force(seed, radius, nsample):
    points = kitti_scale_points(seed, 3000)
    centres = points[torch.randperm(3000, generator=torch.Generator().manual_seed(seed))[:300]] + 0.05
    ref_idx, ref_count = brute_force_ball_query(points.numpy(), centres.numpy(), radius, nsample)
    assert (ref_count == nsample).any() and (ref_count < nsample).any()
    for backend in (neighbors.ball_query_cpu, neighbors.ball_query_torch):
        idx, count = backend(points, centres, radius, nsample)
        assert idx.dtype == torch.long and idx.shape == (300, nsample)
        np.testing.assert_array_equal(idx.numpy(), ref_idx)
        np.testing.assert_array_equal(count.numpy(), ref_count)


def test_ball_query_empty_inputs():
    pts, ctr = torch.zeros((0, 3)), torch.zeros((4, 3))
    for backend in (neighbors.ball_query_cpu, neighbors.ball_query_torch):
        idx, count = backend(pts, ctr, 1.0, 8)
        assert idx.shape == (4, 8) and idx.abs().sum() == 0 and count.sum() == 0
        idx, count = backend(ctr, pts, 1.0, 8)
        assert idx.shape == (0, 8) and count.shape == (0,)


def brute_force_knn(points: np.ndarray, queries: np.ndarray, k: int):
    d = queries[:, None, :] - points[None, :, :]
    d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]  # ties: lower index first
    return np.take_along_axis(d2, order, 1), order


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_knn_backends_match_brute_force(seed):
    points = kitti_scale_points(seed, 2000)
    queries = kitti_scale_points(seed + 10, 400)
    ref_d2, ref_idx = brute_force_knn(points.numpy(), queries.numpy(), 5)
    for backend in (neighbors.knn_cpu, neighbors.knn_torch, neighbors.knn):
        d2, idx = backend(points, queries, 5)
        np.testing.assert_array_equal(idx.numpy(), ref_idx)
        np.testing.assert_array_equal(d2.numpy(), ref_d2)


def test_knn_ties_and_padding():
    points = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0], [0, 0, 3.0]])  # 0 and 2 coincide
    query = torch.zeros((1, 3))
    for backend in (neighbors.knn_cpu, neighbors.knn_torch):
        d2, idx = backend(points, query, 3)
        assert idx[0].tolist() == [0, 1, 2] and d2[0].tolist() == [1.0, 1.0, 1.0]
        d2, idx = backend(points[:2], query, 3)  # fewer points than k
        assert idx[0].tolist() == [0, 1, 0] and torch.isinf(d2[0, 2])
        d2, idx = backend(points[:0], query, 3)
        assert idx.tolist() == [[0, 0, 0]] and torch.isinf(d2).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("k", [3, 8])
def test_knn_lattice_ties_resolve_by_index(seed, k):
    """Points on a lattice (voxel centres) tie in bulk: 8 cell corners, 6 face neighbours, 12 edge ones.

    OpenPCDet's three_nn scan keeps the lowest index among equal distances; a kd-tree returns any of
    them, so the CPU backend must widen its candidate list until the ties are settled.
    """
    rng = np.random.default_rng(seed)
    lattice = np.stack(np.meshgrid(*[np.arange(7.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    points = torch.from_numpy((lattice[rng.permutation(len(lattice))] * 0.2 + [10.0, -20.0, 1.0]).astype(np.float32))
    cells = rng.integers(1, 5, (300, 3)).astype(np.float64)
    offsets = np.array([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])[rng.integers(0, 3, 300)]
    queries = torch.from_numpy(((cells + offsets) * 0.2 + [10.0, -20.0, 1.0]).astype(np.float32))
    duplicated = torch.cat([points, points[:40]])  # exact duplicates: d^2 ties at 0 as well
    for pts in (points, duplicated):
        ref_d2, ref_idx = brute_force_knn(pts.numpy(), queries.numpy(), k)
        for backend in (neighbors.knn_cpu, neighbors.knn_torch):
            d2, idx = backend(pts, queries, k)
            np.testing.assert_array_equal(idx.numpy(), ref_idx)
            np.testing.assert_array_equal(d2.numpy(), ref_d2)


def test_knn_two_threads_and_float64(torch_threads):
    points, queries = kitti_scale_points(4, 3000), kitti_scale_points(5, 500)
    single = neighbors.knn(points, queries, 6)
    with torch_threads(2):
        runs = [neighbors.knn(points, queries, 6) for _ in range(2)] + [neighbors.ball_query(points, queries, 1.5, 16)
                                                                        for _ in range(2)]
    for a, b in zip(runs[0] + runs[2], single + neighbors.ball_query(points, queries, 1.5, 16)):
        assert torch.equal(a, b)
    assert all(torch.equal(a, b) for a, b in zip(runs[0] + runs[2], runs[1] + runs[3]))
    d2, idx = neighbors.knn(points.double(), queries.double(), 6)  # float64 in: float64 math, same neighbours
    assert d2.dtype == torch.float64 and torch.equal(idx, single[1])


def test_bad_input_is_a_one_line_value_error():
    with pytest.raises(ValueError, match="points"):
        neighbors.ball_query(torch.zeros((5, 2)), torch.zeros((1, 3)), 1.0, 4)
    with pytest.raises(ValueError, match="nsample"):
        neighbors.ball_query(torch.zeros((5, 3)), torch.zeros((1, 3)), 1.0, 0)
    with pytest.raises(ValueError, match="k:"):
        neighbors.knn(torch.zeros((5, 3)), torch.zeros((1, 3)), 0)


@requires_cuda
@pytest.mark.cuda
def test_cuda_matches_cpu():
    points = kitti_scale_points(3, 5000)
    centres = points[:700] + 0.1
    idx_cpu, count_cpu = neighbors.ball_query(points, centres, 0.8, 32)
    idx_gpu, count_gpu = neighbors.ball_query(points.cuda(), centres.cuda(), 0.8, 32)
    assert idx_gpu.is_cuda and torch.equal(idx_gpu.cpu(), idx_cpu) and torch.equal(count_gpu.cpu(), count_cpu)
    d2_cpu, knn_cpu = neighbors.knn(points, centres, 8)
    d2_gpu, knn_gpu = neighbors.knn(points.cuda(), centres.cuda(), 8)
    assert torch.equal(knn_gpu.cpu(), knn_cpu) and torch.equal(d2_gpu.cpu(), d2_cpu)
