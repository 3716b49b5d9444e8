"""Dynamic voxelization by scatter-mean (`pcdet_trail.ops.dynamic_voxel`) and the DynMeanVFE module on crafted
points: cells, range masking, OpenPCDet's voxel order, per-frame separation, means of every point (no cap),
float64 sums (the same bits whatever the order of the points), and a CUDA-vs-CPU check."""
import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.models.backbones_3d import vfe
from pcdet_trail.ops.dynamic_voxel import dynamic_voxel_mean, point_voxel_cells

PCR = [0.0, -2.0, -1.0, 4.0, 2.0, 1.0]
VOXEL = [1.0, 1.0, 0.5]
GRID = [4, 4, 4]


def test_cells_are_floor_of_the_offset_and_outside_points_are_flagged():
    xyz = torch.tensor([[0.0, -2.0, -1.0], [3.99, 1.99, 0.99], [4.0, 0.0, 0.0], [-0.01, 0.0, 0.0], [1.5, -0.5, 0.25]])
    cells, inside = point_voxel_cells(xyz, PCR, VOXEL, GRID)
    assert inside.tolist() == [True, True, False, False, True]
    assert cells[inside].tolist() == [[0, 0, 0], [3, 3, 3], [1, 1, 2]]


def test_means_coords_and_openpcdet_order():
    points = torch.tensor([
        [1, 0.5, -1.5, -0.9, 1.0],  # frame 1, cell x0 y0 z0
        [0, 3.5, 1.5, 0.9, 2.0],    # frame 0, cell x3 y3 z3
        [0, 0.2, -1.8, -0.8, 4.0],  # frame 0, cell x0 y0 z0
        [0, 0.8, -1.2, -0.6, 6.0],  # frame 0, cell x0 y0 z0 (same voxel as the row above)
        [0, 0.5, 1.5, -0.9, 3.0],   # frame 0, cell x0 y3 z0
        [0, 9.0, 0.0, 0.0, 9.0],    # outside the range: dropped
    ])
    features, coords, counts = dynamic_voxel_mean(points, PCR, VOXEL, GRID)
    # ascending key ((b * X + x) * Y + y) * Z + z, coords [b, z, y, x]
    assert coords.dtype == torch.int32
    assert coords.tolist() == [[0, 0, 0, 0], [0, 0, 3, 0], [0, 3, 3, 3], [1, 0, 0, 0]]
    assert counts.tolist() == [2, 1, 1, 1]
    torch.testing.assert_close(features[0], torch.tensor([0.5, -1.5, -0.7, 5.0]))
    torch.testing.assert_close(features[1:], points[[4, 1, 0], 1:])


def test_every_point_counts_and_the_sums_do_not_depend_on_the_point_order():
    gen = torch.Generator().manual_seed(0)
    xyz = torch.rand(20000, 3, generator=gen) * torch.tensor([4.0, 4.0, 2.0]) + torch.tensor([0.0, -2.0, -1.0])
    points = torch.cat([torch.randint(0, 2, (20000, 1), generator=gen).float(), xyz,
                        torch.rand(20000, 2, generator=gen) * 1e3], dim=1)
    features, coords, counts = dynamic_voxel_mean(points, PCR, VOXEL, GRID)
    assert len(coords) == 2 * 64 and int(counts.sum()) == 20000  # every cell of both frames, no cap
    shuffled = points[torch.randperm(20000, generator=gen)]
    features2, coords2, _ = dynamic_voxel_mean(shuffled, PCR, VOXEL, GRID)
    assert torch.equal(coords, coords2) and torch.equal(features, features2)  # same bits
    reference = torch.zeros(len(coords), 5, dtype=torch.float64)
    cells, _ = point_voxel_cells(points[:, 1:4], PCR, VOXEL, GRID)
    key = ((points[:, 0].long() * 4 + cells[:, 0]) * 4 + cells[:, 1]) * 4 + cells[:, 2]
    reference.index_add_(0, torch.unique(key, return_inverse=True)[1], points[:, 1:].double())
    torch.testing.assert_close(features, (reference / counts[:, None].double()).float(), rtol=0, atol=0)


def _module(num_point_features=4):
    return vfe.__all__['DynMeanVFE'](model_cfg=EasyDict(NAME='DynMeanVFE'), num_point_features=num_point_features,
                                    voxel_size=VOXEL, grid_size=np.array(GRID), point_cloud_range=np.array(PCR))


def test_module_writes_voxel_features_and_coords_and_checks_its_input():
    module = _module()
    assert type(module).__name__ == 'DynamicMeanVFE' and module.get_output_feature_dim() == 4
    assert list(module.state_dict()) == []  # nothing to load, as in OpenPCDet
    points = torch.tensor([[0, 0.2, -1.8, -0.8, 4.0], [0, 0.8, -1.2, -0.6, 6.0], [1, 3.5, 1.5, 0.9, 2.0]])
    batch = module({'batch_size': 2, 'points': points})
    assert batch['voxel_coords'].tolist() == [[0, 0, 0, 0], [1, 3, 3, 3]]
    torch.testing.assert_close(batch['voxel_features'], torch.tensor([[0.5, -1.5, -0.7, 5.0], [3.5, 1.5, 0.9, 2.0]]))
    with pytest.raises(ValueError, match="points"):
        module({'batch_size': 1, 'points': points[:, :4]})
    with pytest.raises(ValueError, match="voxel grid"):
        vfe.__all__['DynMeanVFE'](model_cfg=EasyDict(), num_point_features=4, voxel_size=None, grid_size=None,
                                  point_cloud_range=PCR)


@pytest.mark.cuda
def test_cuda_matches_cpu():
    gen = torch.Generator().manual_seed(1)
    xyz = torch.rand(50000, 3, generator=gen) * torch.tensor([4.0, 4.0, 2.0]) + torch.tensor([0.0, -2.0, -1.0])
    points = torch.cat([torch.randint(0, 3, (50000, 1), generator=gen).float(), xyz,
                        torch.rand(50000, 1, generator=gen)], dim=1)
    cpu = dynamic_voxel_mean(points, PCR, VOXEL, GRID)
    gpu = dynamic_voxel_mean(points.cuda(), PCR, VOXEL, GRID)
    for a, b in zip(cpu, gpu):
        assert b.is_cuda and torch.equal(a, b.cpu())
