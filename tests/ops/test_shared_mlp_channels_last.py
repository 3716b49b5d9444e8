"""Channels-last PointNet++ MLPs (`ops.pointnet2.shared_mlp`) against OpenPCDet's Conv2d + BatchNorm2d + ReLU
path on (B, C, npoint, nsample) tensors: forward, backward and BN running statistics, train and eval mode;
the per-point first-layer projection, eval chunking and the small-frame ball-query scan."""
import copy

import numpy as np
import pytest
import torch
import torch.nn as nn

from pcdet_trail.ops import _numba, neighbors
from pcdet_trail.ops.pointnet2 import ball_query_scan, sampling, shared_mlp
from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_modules as batch_modules
from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_utils as batch_utils
from pcdet_trail.ops.pointnet2.pointnet2_stack import pointnet2_modules as stack_modules
from pcdet_trail.ops.pointnet2.pointnet2_stack import pointnet2_utils as stack_utils

TOL = 1e-5
needs_numba = pytest.mark.skipif(not _numba.AVAILABLE, reason="compares a numba kernel with the path it replaces "
                                 f"({_numba.UNAVAILABLE_REASON})")


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).norm() / b.norm().clamp(min=1e-30))


def randomize_bn(module: nn.Module, seed: int) -> nn.Module:
    gen = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen))
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen))
    return module


def conv_batch_sa(sa, xyz, features):
    """OpenPCDet's SA computation: (B, C, npoint, nsample) grouping, the nn.Sequential of Conv2d, max_pool2d."""
    idx = batch_utils.farthest_point_sample(xyz, sa.npoint)
    new_xyz = batch_utils.gather_operation(xyz.transpose(1, 2).contiguous(), idx).transpose(1, 2).contiguous()
    pooled = [batch_modules.pool_samples(mlp(grouper(xyz, new_xyz, features)), sa.pool_method)
              for grouper, mlp in zip(sa.groupers, sa.mlps)]
    return new_xyz, torch.cat(pooled, dim=1)


def conv_stack_sa(sa, xyz, cnt, new_xyz, new_cnt, features):
    pooled = []
    for grouper, mlp in zip(sa.groupers, sa.mlps):
        grouped, _ = grouper(xyz, cnt, new_xyz, new_cnt, features)  # (M, C, nsample)
        out = batch_modules.pool_samples(mlp(grouped.permute(1, 0, 2).unsqueeze(0)), sa.pool_method)
        pooled.append(out.squeeze(0).permute(1, 0))
    return torch.cat(pooled, dim=1)


def check_pair(ours_fn, ref_fn, ours_mod, ref_mod, inputs, train: bool):
    """Forward, input and parameter gradients and BN buffers of the two paths agree to TOL."""
    ours_mod.train(train), ref_mod.train(train)
    a_in = [t.clone().requires_grad_(t.is_floating_point() and i == 0) for i, t in enumerate(inputs)]
    b_in = [t.clone().requires_grad_(t.is_floating_point() and i == 0) for i, t in enumerate(inputs)]
    out_a, out_b = ours_fn(*a_in), ref_fn(*b_in)
    assert out_a.shape == out_b.shape and rel(out_a, out_b) < TOL
    grad = torch.randn(out_b.shape, generator=torch.Generator().manual_seed(5), dtype=out_b.dtype)
    out_a.backward(grad), out_b.backward(grad)
    assert rel(a_in[0].grad, b_in[0].grad) < TOL
    for (name, p), q in zip(ours_mod.named_parameters(), ref_mod.parameters()):
        assert rel(p.grad, q.grad) < TOL, name
    for (name, p), q in zip(ours_mod.named_buffers(), ref_mod.buffers()):
        assert torch.allclose(p.double(), q.double(), rtol=TOL, atol=1e-12), name


def padded_points(dtype):
    gen = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 300, 3, generator=gen, dtype=dtype) * 3
    xyz[1, 150:] = xyz[1, :1]  # many copies of one point: padded balls, ties in the max pool
    return xyz


def batch_sa(channels: int, dtype: torch.dtype):
    sa = batch_modules.PointnetSAModuleMSG(npoint=48, radii=[0.3, 1.0], nsamples=[8, 16],
                                           mlps=[[channels, 16, 24], [channels, 8]]).to(dtype)
    return randomize_bn(sa, 2)


@pytest.mark.parametrize("train", [False, True])
@pytest.mark.parametrize("channels", [2, 12])  # 12 >= PROJECT_MIN_CHANNELS: the first conv runs per point
def test_batch_sa_equals_conv2d_path(train, channels):
    torch.manual_seed(1)
    xyz, features = padded_points(torch.float64), torch.randn(2, channels, 300, dtype=torch.float64)
    sa = batch_sa(channels, torch.float64)
    ref = copy.deepcopy(sa)
    check_pair(lambda f, x: sa(x, f)[1], lambda f, x: conv_batch_sa(ref, x, f)[1], sa, ref, [features, xyz], train)


@pytest.mark.parametrize("channels", [2, 12])
def test_batch_sa_float32_eval_and_channels_last_entry(channels):
    torch.manual_seed(1)
    xyz, features = padded_points(torch.float32), torch.randn(2, channels, 300)
    sa = batch_sa(channels, torch.float32).eval()
    with torch.no_grad():
        new_xyz, ours = sa(xyz, features)
        ref_xyz, ref = conv_batch_sa(sa, xyz, features)
        cl_xyz, ours_cl = sa.forward_channels_last(xyz, features.transpose(1, 2).contiguous())
    assert torch.equal(new_xyz, ref_xyz) and torch.equal(cl_xyz, ref_xyz) and rel(ours, ref) < TOL
    assert torch.equal(ours_cl.transpose(1, 2), ours)


@pytest.mark.parametrize("train", [False, True])
def test_group_all_and_avg_pool_equal_conv2d_path(train):
    torch.manual_seed(2)
    xyz, features = padded_points(torch.float64), torch.randn(2, 10, 300, dtype=torch.float64)
    sa = randomize_bn(batch_modules.PointnetSAModule(mlp=[10, 16, 8], npoint=None, pool_method="avg_pool").double(), 3)
    ref = copy.deepcopy(sa)

    def conv_path(f, x):
        return batch_modules.pool_samples(ref.mlps[0](ref.groupers[0](x, None, f)), "avg_pool")
    check_pair(lambda f, x: sa(x, f)[1], conv_path, sa, ref, [features, xyz], train)


@pytest.mark.parametrize("train", [False, True])
@pytest.mark.parametrize("channels", [4, 20])
def test_batch_fp_equals_conv2d_path(train, channels):
    torch.manual_seed(3)
    unknown = padded_points(torch.float64)
    known = unknown[:, :40] + 0.01
    known_feats, unknow_feats = torch.randn(2, channels, 40, dtype=torch.float64), torch.randn(2, 3, 300).double()
    fp = randomize_bn(batch_modules.PointnetFPModule(mlp=[channels + 3, 16, 8]).double(), 4)
    ref = copy.deepcopy(fp)

    def conv_path(kf, uf):
        dist, idx = batch_utils.three_nn(unknown, known)
        recip = 1.0 / (dist + 1e-8)
        weight = recip / recip.sum(dim=2, keepdim=True)
        interpolated = torch.cat([batch_utils.three_interpolate(kf, idx, weight), uf], dim=1)
        return ref.mlp(interpolated.unsqueeze(-1)).squeeze(-1)
    check_pair(lambda kf, uf: fp(unknown, known, uf, kf), conv_path, fp, ref, [known_feats, unknow_feats], train)


def stack_inputs(channels):
    gen = torch.Generator().manual_seed(6)
    xyz = torch.rand(500, 3, generator=gen, dtype=torch.float64) * 3
    new_xyz = torch.rand(60, 3, generator=gen, dtype=torch.float64) * 3
    new_xyz[50:] += 20.0  # frame 2's balls are all empty
    cnt, new_cnt = torch.tensor([350, 0, 150], dtype=torch.int32), torch.tensor([30, 10, 20], dtype=torch.int32)
    return torch.randn(500, channels, generator=gen, dtype=torch.float64), xyz, cnt, new_xyz, new_cnt


@pytest.mark.parametrize("train", [False, True])
@pytest.mark.parametrize("channels", [3, 16])
def test_stack_sa_equals_conv2d_path(train, channels):
    features, xyz, cnt, new_xyz, new_cnt = stack_inputs(channels)
    sa = stack_modules.StackSAModuleMSG(radii=[0.3, 0.8], nsamples=[8, 16], mlps=[[channels, 16, 16], [channels, 8]])
    sa = randomize_bn(sa.double(), 7)
    ref = copy.deepcopy(sa)
    check_pair(lambda f: sa(xyz, cnt, new_xyz, new_cnt, f)[1],
               lambda f: conv_stack_sa(ref, xyz, cnt, new_xyz, new_cnt, f), sa, ref, [features], train)


@pytest.mark.parametrize("channels", [3, 16])
def test_stack_sa_eval_skips_empty_balls_and_chunks(channels, monkeypatch):
    """No gradients, eval: empty balls computed once, rows made chunk by chunk; the same numbers in float32."""
    features, xyz, cnt, new_xyz, new_cnt = (t.float() if t.is_floating_point() else t for t in stack_inputs(channels))
    sa = stack_modules.StackSAModuleMSG(radii=[0.3, 0.8], nsamples=[8, 16], mlps=[[channels, 16, 16], [channels, 8]])
    sa = randomize_bn(sa, 7).eval()
    monkeypatch.setattr(shared_mlp, "CHUNK_ELEMENTS", 2000)
    with torch.no_grad():
        ours = sa(xyz, cnt, new_xyz, new_cnt, features)[1]
        ref = conv_stack_sa(sa, xyz, cnt, new_xyz, new_cnt, features)
    assert rel(ours, ref) < TOL
    assert torch.equal(ours[30:40], ours[30:31].expand(10, -1))  # frame 1 has no points: all balls empty


@pytest.mark.parametrize("train", [False, True])
def test_stack_fp_equals_conv2d_path(train):
    features, xyz, cnt, new_xyz, new_cnt = stack_inputs(6)
    known, known_cnt = xyz[:100], torch.tensor([60, 0, 40], dtype=torch.int32)
    unknown, unknown_cnt = new_xyz[:50], torch.tensor([30, 0, 20], dtype=torch.int32)
    fp = randomize_bn(stack_modules.StackPointnetFPModule(mlp=[6 + 6, 8]).double(), 8)
    ref = copy.deepcopy(fp)

    def conv_path(kf):
        dist, idx = stack_utils.three_nn(unknown, unknown_cnt, known, known_cnt)
        recip = 1.0 / (dist + 1e-8)
        interp = stack_utils.three_interpolate(kf, idx, recip / recip.sum(dim=-1, keepdim=True))
        rows = torch.cat([interp, features[:50]], dim=1)
        return ref.mlp(rows.permute(1, 0)[None, :, :, None]).squeeze(0).squeeze(-1).permute(1, 0)
    check_pair(lambda kf: fp(unknown, unknown_cnt, known, known_cnt, features[:50], kf), conv_path, fp, ref,
               [features[:100]], train)


@pytest.mark.parametrize("momentum", [0.1, None])
def test_batch_norm_rows_bookkeeping_matches_batchnorm2d(momentum):
    rows = torch.randn(64, 5, dtype=torch.float64)
    bn = nn.BatchNorm2d(5, momentum=momentum).double()
    ref = copy.deepcopy(bn)
    for _ in range(3):
        ours = shared_mlp.batch_norm_rows(bn, rows)
        theirs = ref(rows.t().reshape(1, 5, 8, 8)).reshape(5, 64).t()
        assert rel(ours, theirs) < 1e-12
    assert int(bn.num_batches_tracked) == int(ref.num_batches_tracked) == 3
    assert torch.allclose(bn.running_var, ref.running_var) and torch.allclose(bn.running_mean, ref.running_mean)
    bn.eval(), ref.eval()
    out = shared_mlp.batch_norm_rows(bn, rows.clone(), in_place=True)
    assert rel(out, ref(rows.t().reshape(1, 5, 8, 8)).reshape(5, 64).t()) < 1e-12
    no_stats = nn.BatchNorm2d(5, track_running_stats=False).double().eval()  # batch statistics even in eval
    assert not shared_mlp.can_chunk(nn.Sequential(no_stats))
    expected = no_stats(rows.t().reshape(1, 5, 8, 8)).reshape(5, 64).t()
    assert rel(shared_mlp.batch_norm_rows(no_stats, rows), expected) < 1e-12


def test_conv_with_bias_stack_and_unsupported_layers():
    layers = nn.Sequential(nn.Conv2d(5, 8, 1), nn.ReLU(), nn.Conv2d(8, 4, 1), nn.ReLU()).double()
    x = torch.randn(3, 5, 7, 1, dtype=torch.float64)
    rows = x.permute(0, 2, 3, 1).reshape(-1, 5)
    expected = layers(x).permute(0, 2, 3, 1).reshape(-1, 4)
    assert rel(shared_mlp.apply_layers(layers, rows), expected) < 1e-12
    assert torch.equal(rows, x.permute(0, 2, 3, 1).reshape(-1, 5))  # the caller's rows are left alone
    with pytest.raises(TypeError, match="Dropout"):
        shared_mlp.apply_layers(nn.Sequential(nn.Dropout(0.5)), rows)
    with pytest.raises(ValueError, match="1x1"):
        shared_mlp.apply_layers(nn.Sequential(nn.Conv2d(5, 4, 3)), rows)


def test_eval_chunks_equal_one_piece(monkeypatch):
    torch.manual_seed(4)
    xyz, features = padded_points(torch.float32), torch.randn(2, 12, 300)
    sa = randomize_bn(batch_modules.PointnetSAModuleMSG(npoint=64, radii=[0.4, 1.0], nsamples=[8, 16],
                                                        mlps=[[12, 16, 32], [12, 8]]), 9).eval()
    with torch.no_grad():
        whole = sa(xyz, features)[1]
        monkeypatch.setattr(shared_mlp, "CHUNK_ELEMENTS", 300)  # a few groups per chunk, a ragged last chunk
        chunked = sa(xyz, features)[1]
    assert torch.equal(whole, chunked)
    with torch.enable_grad():  # gradients wanted: one piece, the same numbers
        assert torch.allclose(sa(xyz, features)[1], whole, rtol=1e-6, atol=1e-6)


@needs_numba
def test_ball_query_scan_equals_grid_search():
    gen = torch.Generator().manual_seed(10)
    xyz = torch.rand(6, 400, 3, generator=gen) * 2
    xyz[0] = 0.0  # an empty RoI: every point at the origin
    xyz[1, 100:] = xyz[1, 5]
    new_xyz = torch.cat([xyz[:, :20], torch.rand(6, 10, 3, generator=gen) * 4 - 1], dim=1)
    for radius, nsample in [(0.2, 16), (0.5, 32), (0.0, 4), (5.0, 8)]:
        scan = ball_query_scan.ball_query_scan(radius, nsample, xyz, new_xyz)
        grid = torch.stack([neighbors.ball_query(xyz[b], new_xyz[b], radius, nsample)[0] for b in range(6)])
        assert scan.dtype == torch.int32 and torch.equal(scan, grid.int())
    assert torch.equal(batch_utils.ball_query(0.3, 8, xyz, new_xyz),
                       torch.stack([neighbors.ball_query(xyz[b], new_xyz[b], 0.3, 8)[0] for b in range(6)]).int())
    with pytest.raises(ValueError, match="xyz"):
        batch_utils.ball_query(0.3, 8, xyz[..., :2], new_xyz)
    with pytest.raises(ValueError, match="nsample"):
        ball_query_scan.ball_query_scan(0.3, 0, xyz, new_xyz)


@needs_numba
def test_blocked_fps_equals_plain_loop():
    rng = np.random.default_rng(0)
    cases = [(rng.uniform(0, 40, (6000, 3)), 1024),  # KITTI-like spread
             (np.repeat(rng.uniform(0, 1, (600, 3)), 4, axis=0), 700),  # duplicates: ties and zero distances
             (rng.integers(0, 4, (4000, 3)), 300),  # a lattice: many equal distances
             (np.zeros((2500, 3)), 20), (rng.uniform(0, 1, (2100, 3)), 2200)]  # more picks than points
    for points, npoint in cases:
        points = np.ascontiguousarray(points, dtype=np.float32)
        blocked = sampling.fps_frame_cpu(torch.from_numpy(points), npoint)
        assert torch.equal(blocked, torch.from_numpy(sampling._fps_numba(points, npoint)))
        assert torch.equal(blocked.long(), sampling.fps_torch(torch.from_numpy(points)[None], npoint)[0].long())


@needs_numba
def test_roipoint_scan_equals_mask_path():
    from pcdet_trail.ops.roiaware_pool3d.roiaware_pool3d_utils import GPU_MARGIN, points_in_boxes_mask
    from pcdet_trail.ops.roipoint_pool3d import roipoint_pool3d_utils as roipoint
    gen = torch.Generator().manual_seed(11)
    points = torch.rand(3000, 3, generator=gen) * torch.tensor([40.0, 40.0, 4.0]) - torch.tensor([0.0, 20.0, 3.0])
    boxes = torch.cat([torch.rand(40, 2, generator=gen) * 40 - torch.tensor([0.0, 20.0]), torch.full((40, 1), -1.5),
                       torch.rand(40, 3, generator=gen) * 6 + 0.5, torch.rand(40, 1, generator=gen) * 6 - 3], dim=1)
    faces = torch.stack([boxes[:, 3] / 2, torch.zeros(40), boxes[:, 5] / 2], dim=1)
    points[:40] = boxes[:, 0:3] + faces  # points on the faces: the float32 boundary tests decide
    boxes[-1, 0] += 100.0  # a box without points
    for num_sampled in (64, 5, 1):
        scan = roipoint.first_points_in_boxes_cpu(points, boxes, num_sampled)
        mask = roipoint.first_points_cyclic(points_in_boxes_mask(points, boxes, GPU_MARGIN), num_sampled)
        assert torch.equal(scan[0], mask[0]) and torch.equal(scan[1], mask[1])
    assert int(scan[1][-1]) == 0


def test_max_pool_rows_gradient_goes_to_the_first_maximum_as_max_pool2d():
    """A padded ball repeats its first neighbour, so its rows tie: the pooled gradient goes to the first of them,
    as OpenPCDet's F.max_pool2d over (B, C, npoint, nsample) does (amax would split it between the ties)."""
    groups, size, channels = 5, 4, 3
    rows = torch.randn(groups, size, channels)
    rows[:, 2:] = rows[:, :1]  # samples 2 and 3 repeat sample 0
    rows[0, 0] = rows[0, 1] = 10.0  # and a tie between two distinct samples at the maximum
    ours = rows.reshape(-1, channels).clone().requires_grad_()
    theirs = rows.permute(2, 0, 1).unsqueeze(0).clone().requires_grad_()  # (1, C, G, S)
    grad = torch.randn(groups, channels)
    shared_mlp.pool_rows(ours, size, "max_pool").backward(grad)
    pooled = torch.nn.functional.max_pool2d(theirs, kernel_size=[1, size]).squeeze(-1)  # (1, C, G)
    pooled.backward(grad.t().unsqueeze(0))
    assert torch.equal(ours.grad.view(groups, size, channels), theirs.grad[0].permute(1, 2, 0))
    with torch.no_grad():
        assert torch.equal(shared_mlp.pool_rows(ours, size, "max_pool"), pooled[0].t())
