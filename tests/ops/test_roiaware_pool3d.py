"""RoI-aware 3D pooling (`RoIAwarePool3d`, Part-A2's pooling) on hand-made inputs: a point lands in the voxel
of the RoI frame it lies in (heading included), max vs avg, empty voxels zero, points outside the box or above
the per-voxel cap ignored, RoIs that share a point, gradients; CUDA against CPU (skipped without a GPU)."""
import math

import pytest
import torch

from pcdet_trail.ops.roiaware_pool3d import roiaware_pool3d_utils as roiaware

CUBE = torch.tensor([[0.0, 0.0, 0.0, 3.0, 3.0, 3.0, 0.0]])  # 3 m cube at the origin: 1 m voxels with out_size 3


def pool(rois, pts, feats, method, out_size=3, cap=128):
    return roiaware.RoIAwarePool3d(out_size, max_pts_each_voxel=cap)(rois, pts, feats, pool_method=method)


def nonzero_voxels(pooled: torch.Tensor):
    return [tuple(v) for v in (pooled.abs().sum(dim=-1) > 0).nonzero().tolist()]


@pytest.mark.parametrize("method", ["max", "avg"])
def test_a_point_lands_in_its_voxel_and_every_other_voxel_is_zero(method):
    pts = torch.tensor([[1.2, -0.4, 0.3]])  # cells trunc((p + 1.5) / 1) = (2, 1, 1)
    feats = torch.tensor([[2.0, -3.0]])
    pooled = pool(CUBE, pts, feats, method)
    assert pooled.shape == (1, 3, 3, 3, 2)
    assert nonzero_voxels(pooled) == [(0, 2, 1, 1)]
    assert pooled[0, 2, 1, 1].tolist() == [2.0, -3.0]


def test_the_voxel_grid_is_in_the_rois_frame():
    roi = torch.tensor([[5.0, 2.0, -1.0, 3.0, 3.0, 3.0, math.pi / 2]])  # heading pi/2: box x axis = LiDAR y
    pts = torch.tensor([[5.0, 3.2, -1.0],   # local (+1.2, 0, 0) -> cell (2, 1, 1)
                        [5.0 + 1.2, 2.0, -1.0],  # local (0, -1.2, 0) -> cell (1, 0, 1)
                        [5.0, 2.0, -2.4]])  # local z -1.4 -> cell (1, 1, 0)
    feats = torch.tensor([[1.0], [2.0], [3.0]])
    pooled = pool(roi, pts, feats, "max")
    assert pooled[0, 2, 1, 1, 0] == 1.0 and pooled[0, 1, 0, 1, 0] == 2.0 and pooled[0, 1, 1, 0, 0] == 3.0
    assert sorted(nonzero_voxels(pooled)) == [(0, 1, 0, 1), (0, 1, 1, 0), (0, 2, 1, 1)]


def test_max_and_avg_of_points_sharing_a_voxel():
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.4, -0.2, 0.3], [-1.4, -1.4, -1.4]])  # two in the centre, one in a corner
    feats = torch.tensor([[1.0, 5.0, -4.0], [3.0, 2.0, -2.0], [7.0, 7.0, 7.0]])
    mx, avg = pool(CUBE, pts, feats, "max"), pool(CUBE, pts, feats, "avg")
    assert mx[0, 1, 1, 1].tolist() == [3.0, 5.0, -2.0]  # channel-wise max, negative values kept
    assert avg[0, 1, 1, 1].tolist() == [2.0, 3.5, -3.0]
    assert mx[0, 0, 0, 0].tolist() == avg[0, 0, 0, 0].tolist() == [7.0, 7.0, 7.0]
    assert sorted(nonzero_voxels(mx)) == sorted(nonzero_voxels(avg)) == [(0, 0, 0, 0), (0, 1, 1, 1)]


@pytest.mark.parametrize("method", ["max", "avg"])
def test_points_outside_the_box_are_ignored(method):
    inside = torch.tensor([[0.0, 0.0, 0.0]])
    outside = torch.tensor([[1.6, 0.0, 0.0], [0.0, -1.51, 0.0], [0.0, 0.0, 1.6], [0.0, 0.0, -1.6], [9.0, 9.0, 0.0]])
    feats = torch.cat([torch.ones(1, 2), torch.full((5, 2), 100.0)])
    pooled = pool(CUBE, torch.cat([inside, outside]), feats, method)
    assert nonzero_voxels(pooled) == [(0, 1, 1, 1)] and pooled[0, 1, 1, 1].tolist() == [1.0, 1.0]
    assert pooled.max() == 1.0  # no voxel saw a feature of 100


def test_points_on_the_far_faces_clamp_into_the_last_voxel():
    pts = torch.tensor([[1.4999, 1.4999, 1.5]])  # z on the top face counts (|dz| <= h / 2), cell 3 -> 2
    pooled = pool(CUBE, pts, torch.ones(1, 1), "avg")
    assert nonzero_voxels(pooled) == [(0, 2, 2, 2)]


def test_rois_sharing_a_point_each_pool_it_and_rois_are_independent():
    rois = torch.tensor([[0.0, 0.0, 0.0, 3.0, 3.0, 3.0, 0.0], [1.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],
                         [20.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.3]])  # the last one is empty
    pts = torch.tensor([[0.5, 0.0, 0.0]])
    pooled = pool(rois, pts, torch.tensor([[4.0]]), "max", out_size=2)
    assert pooled.shape == (3, 2, 2, 2, 1)
    assert sorted(nonzero_voxels(pooled)) == [(0, 1, 1, 1), (1, 0, 1, 1)]  # 0.5 + 1.5 > 1.5; -0.5 + 1 < 1
    assert pooled[2].abs().sum() == 0


def test_non_cubic_out_size_indexes_x_y_z():
    roi = torch.tensor([[0.0, 0.0, 0.0, 4.0, 3.0, 2.0, 0.0]])  # (4, 3, 2) voxels of 1 m
    pts = torch.tensor([[1.5, -1.2, 0.5]])  # cells (3, 0, 1)
    pooled = pool(roi, pts, torch.ones(1, 1), "avg", out_size=(4, 3, 2))
    assert pooled.shape == (1, 4, 3, 2, 1) and nonzero_voxels(pooled) == [(0, 3, 0, 1)]


def test_each_voxel_keeps_at_most_max_pts_minus_one_points_in_point_order():
    pts = torch.tensor([[0.1, 0.0, 0.0]] * 4)
    feats = torch.tensor([[1.0], [2.0], [3.0], [100.0]])
    assert pool(CUBE, pts, feats, "avg", cap=3)[0, 1, 1, 1, 0] == 1.5  # the first two (OpenPCDet's cap - 1)
    assert pool(CUBE, pts, feats, "max", cap=3)[0, 1, 1, 1, 0] == 2.0
    assert pool(CUBE, pts, feats, "avg", cap=128)[0, 1, 1, 1, 0] == 26.5


def test_gradients_go_to_the_argmax_point_or_are_shared_equally():
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.4, -0.2, 0.3], [5.0, 0.0, 0.0]])  # the last one is outside
    feats = torch.tensor([[1.0, 5.0], [3.0, 2.0], [9.0, 9.0]], requires_grad=True)
    pool(CUBE, pts, feats, "max").sum().backward()
    assert feats.grad.tolist() == [[0.0, 1.0], [1.0, 0.0], [0.0, 0.0]]
    feats.grad = None
    pool(CUBE, pts, feats, "avg").sum().backward()
    assert feats.grad.tolist() == [[0.5, 0.5], [0.5, 0.5], [0.0, 0.0]]


def test_ties_in_max_pooling_pick_the_first_point():
    pts = torch.tensor([[0.1, 0.0, 0.0], [0.2, 0.0, 0.0]])
    feats = torch.tensor([[2.0], [2.0]], requires_grad=True)
    pool(CUBE, pts, feats, "max").sum().backward()
    assert feats.grad.tolist() == [[1.0], [0.0]]


@pytest.mark.cuda
def test_cuda_pooling_and_gradients_match_cpu():
    gen = torch.Generator().manual_seed(3)
    pts = torch.rand(3000, 3, generator=gen) * 10 - 5
    feats = torch.randn(3000, 16, generator=gen)
    rois = torch.cat([torch.rand(20, 3, generator=gen) * 6 - 3, torch.rand(20, 3, generator=gen) * 3 + 1,
                      torch.rand(20, 1, generator=gen) * 6 - 3], dim=1)
    layer = roiaware.RoIAwarePool3d(5, max_pts_each_voxel=16)
    for method in ("max", "avg"):
        f_cpu, f_gpu = feats.clone().requires_grad_(), feats.cuda().requires_grad_()
        cpu = layer(rois, pts, f_cpu, pool_method=method)
        gpu = layer(rois.cuda(), pts.cuda(), f_gpu, pool_method=method)
        torch.testing.assert_close(gpu.cpu(), cpu)
        weight = torch.randn(cpu.shape, generator=gen)
        (cpu * weight).sum().backward()
        (gpu * weight.cuda()).sum().backward()
        torch.testing.assert_close(f_gpu.grad.cpu(), f_cpu.grad)
