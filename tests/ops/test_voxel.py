"""pcdet_trail.ops.voxel.PointToVoxel against a plain sequential reference, its own torch path (the one
CUDA runs), spconv 2.3.8 when installed, and CUDA when there is one."""
import numpy as np
import pytest
import torch

from pcdet_trail.ops import voxel as voxel_ops
from pcdet_trail.ops.voxel import PointToVoxel

VSIZE = [0.5, 0.5, 0.25]
RANGE = [0.0, -4.0, -1.0, 8.0, 4.0, 1.0]  # grid (z, y, x) = (8, 16, 16)


def sequential_reference(points: np.ndarray, vsize, coors_range, max_voxels: int, max_points: int):
    """The specification, one point at a time (float32 arithmetic, as spconv's CPU loop)."""
    vsize = np.asarray(vsize, np.float32)
    lower = np.asarray(coors_range[:3], np.float32)
    grid = [int(np.floor((np.float32(coors_range[3 + i]) - lower[i]) / vsize[i] + np.float32(0.5))) for i in range(3)]
    voxel_of_cell, coords, voxels, counts, point_voxel = {}, [], [], [], []
    for p in points:
        cell = [int(np.floor((p[i] - lower[i]) / vsize[i])) for i in range(3)]  # x, y, z
        if any(c < 0 or c >= g for c, g in zip(cell, grid)):
            point_voxel.append(-1)
            continue
        key = tuple(cell[::-1])  # z, y, x
        if key not in voxel_of_cell:
            if len(coords) >= max_voxels:
                point_voxel.append(-1)
                continue
            voxel_of_cell[key] = len(coords)
            coords.append(key)
            voxels.append(np.zeros((max_points, points.shape[1]), np.float32))
            counts.append(0)
        v = voxel_of_cell[key]
        point_voxel.append(v)
        if counts[v] < max_points:
            voxels[v][counts[v]] = p
            counts[v] += 1
    voxels = np.stack(voxels) if voxels else np.zeros((0, max_points, points.shape[1]), np.float32)
    return voxels, np.array(coords, np.int32).reshape(-1, 3), np.array(counts, np.int32), np.array(point_voxel)


def random_points(num: int, seed: int, on_edges: bool = False) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-1.0, -5.0, -1.5], [9.0, 5.0, 1.5], size=(num, 3))
    if on_edges:  # many points exactly on cell borders and on the range limits
        xyz[: num // 2] = np.round(xyz[: num // 2] * 4) / 4
    pts = np.concatenate([xyz, rng.uniform(0, 1, (num, 1))], 1).astype(np.float32)
    return torch.from_numpy(pts)


def assert_outputs_equal(ours, ref):
    for a, b in zip(ours, ref):
        assert torch.equal(torch.as_tensor(a), torch.as_tensor(b).to(torch.as_tensor(a).dtype))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("max_voxels,max_points", [(10_000, 5), (40, 3), (500, 1)])
def test_matches_sequential_reference(seed, max_voxels, max_points):
    pts = random_points(1500, seed, on_edges=seed == 1)
    gen = PointToVoxel(VSIZE, RANGE, 4, max_voxels, max_points)
    voxels, coords, counts, point_voxel = gen.generate_voxel_with_id(pts)
    assert voxels.dtype == torch.float32 and coords.dtype == torch.int32 and counts.dtype == torch.int32
    assert voxels.shape[1:] == (max_points, 4) and coords.shape[1] == 3
    ref = sequential_reference(pts.numpy(), VSIZE, RANGE, max_voxels, max_points)
    assert_outputs_equal((voxels, coords, counts, point_voxel), ref)
    assert torch.equal(gen(pts)[1], coords)


def torch_path(gen: PointToVoxel, pts: torch.Tensor):
    """What a CUDA tensor runs (the sort-based torch path), here on CPU tensors."""
    return voxel_ops._voxelize_torch(pts, torch.tensor(gen.vsize), torch.tensor(gen.coors_range[:3]),
                                     gen.grid_size, gen.max_num_voxels, gen.max_num_points_per_voxel)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("max_voxels,max_points", [(150, 2), (10_000, 5)])
def test_torch_path_equals_cpu_kernel(seed, max_voxels, max_points):
    pts = random_points(2000, seed, on_edges=seed != 2)
    gen = PointToVoxel(VSIZE, RANGE, 4, max_voxels, max_points)
    assert_outputs_equal(gen.generate_voxel_with_id(pts), torch_path(gen, pts))


def test_one_voxel_caps_points_and_both_paths_agree():
    gen = PointToVoxel(VSIZE, RANGE, 4, 100, 3)
    inside_one = torch.tensor([[1.1, 0.1, 0.05, k] for k in range(6)])  # all in cell (z, y, x) = (4, 8, 2)
    outside = torch.tensor([[-3.0, 0.0, 0.0, 9.0], [50.0, 0.0, 0.0, 9.0]])
    pts = torch.cat([outside[:1], inside_one, outside[1:]])
    voxels, coords, counts, point_voxel = gen.generate_voxel_with_id(pts)
    assert coords.tolist() == [[4, 8, 2]] and counts.tolist() == [3]
    assert voxels[0, :, 3].tolist() == [0.0, 1.0, 2.0]  # the first three in input order; later ones dropped
    assert point_voxel.tolist() == [-1, 0, 0, 0, 0, 0, 0, -1]  # dropped points still name their voxel
    assert_outputs_equal((voxels, coords, counts, point_voxel), torch_path(gen, pts))
    for empty in (torch.zeros(0, 4), outside):
        ours, dev = gen.generate_voxel_with_id(empty), torch_path(gen, empty)
        assert ours[0].shape == (0, 3, 4) and ours[1].shape == (0, 3)
        assert_outputs_equal(ours, dev)


def test_grid_size_and_zyx_attributes():
    gen = PointToVoxel([0.05, 0.05, 0.1], [0, -40, -3, 70.4, 40, 1], 4, 16000, 5)
    assert gen.grid_size == [40, 1600, 1408]
    assert gen.vsize == pytest.approx([0.1, 0.05, 0.05]) and gen.coors_range[:3] == [-3.0, -40.0, 0.0]
    assert PointToVoxel([1, 1, 1], [0, 0, 0, 2.5, 3.5, 1.4], 3, 10, 1).grid_size == [1, 4, 3]  # halves go up


def test_edge_cases_empty_outside_and_borders():
    gen = PointToVoxel(VSIZE, RANGE, 4, 100, 4)
    voxels, coords, counts = gen(torch.zeros(0, 4))
    assert voxels.shape == (0, 4, 4) and coords.shape == (0, 3) and counts.shape == (0,)
    outside = torch.tensor([[-0.01, 0, 0, 1], [8.0, 0, 0, 1], [1, 4.0, 0, 1], [1, 0, 1.0, 1], [1, 0, -1.01, 1]])
    assert gen(outside)[0].shape[0] == 0
    border = torch.tensor([[0.0, -4.0, -1.0, 1], [7.999, 3.999, 0.999, 1], [0.5, 0.0, 0.0, 1]])
    _, coords, _ = gen(border)
    assert coords.tolist() == [[0, 0, 0], [7, 15, 15], [4, 8, 1]]


def test_float64_points_and_empty_mean():
    pts = random_points(800, 3).double()
    gen = PointToVoxel(VSIZE, RANGE, 4, 1000, 6)
    voxels, coords, counts = gen(pts, empty_mean=True)
    ref = sequential_reference(pts.numpy(), VSIZE, RANGE, 1000, 6)
    assert torch.equal(coords, torch.from_numpy(ref[1])) and torch.equal(counts, torch.from_numpy(ref[2]))
    plain = torch.from_numpy(ref[0])
    mean = plain.sum(1) / counts[:, None].float()
    for v in range(0, len(counts), 7):
        n = counts[v]
        torch.testing.assert_close(voxels[v, :n], plain[v, :n])
        torch.testing.assert_close(voxels[v, n:], mean[v].expand(6 - n, 4))


def test_bad_arguments_are_clear_errors():
    gen = PointToVoxel(VSIZE, RANGE, 4, 100, 4)
    with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
        gen(torch.zeros(10, 3))
    with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
        gen(torch.zeros(10))
    with pytest.raises(ValueError, match="NaN"):
        gen(torch.tensor([[1.0, float("nan"), 0, 0]]))
    with pytest.raises(ValueError, match="float32"):
        gen(torch.zeros(3, 4, dtype=torch.int32))
    with pytest.raises(ValueError, match="torch.Tensor"):
        gen(np.zeros((3, 4), np.float32))
    with pytest.raises(ValueError, match="vsize_xyz"):
        PointToVoxel([0.5, 0.5], RANGE, 4, 100, 4)
    with pytest.raises(ValueError, match="max > min"):
        PointToVoxel(VSIZE, [1, 0, 0, 0, 1, 1], 4, 100, 4)
    with pytest.raises(ValueError, match="max_num_voxels"):
        PointToVoxel(VSIZE, RANGE, 4, 0, 4)


def test_spconv_utils_location_reexports_it():
    from pcdet_trail.ops.spconv.utils import PointToVoxel as Reexported
    assert Reexported is PointToVoxel


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("max_voxels,max_points", [(16000, 5), (300, 2)])
def test_matches_spconv(seed, max_voxels, max_points):
    sp_utils = pytest.importorskip("spconv.pytorch.utils")
    pts = random_points(5000, seed, on_edges=True)
    ref = sp_utils.PointToVoxel(VSIZE, RANGE, 4, max_voxels, max_points).generate_voxel_with_id(pts)
    ours = PointToVoxel(VSIZE, RANGE, 4, max_voxels, max_points).generate_voxel_with_id(pts)
    assert_outputs_equal(ours, ref)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU; the CPU path it mirrors is tested")
def test_cuda_equals_cpu():
    pts = random_points(3000, 4, on_edges=True)
    gen = PointToVoxel(VSIZE, RANGE, 4, 200, 3)
    cpu = gen.generate_voxel_with_id(pts)
    gpu = gen.generate_voxel_with_id(pts.cuda())
    assert all(t.is_cuda for t in gpu)
    assert_outputs_equal(cpu, [t.cpu() for t in gpu])
