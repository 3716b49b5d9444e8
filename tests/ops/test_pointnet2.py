"""PointNet++ ops (batch and stack APIs): semantics, gradients, module layouts, CPU == device path."""
import importlib
import os
import sys
import types

import numpy as np
import pytest
import torch
import yaml
from easydict import EasyDict

from pcdet_trail.ops.pointnet2 import sampling
from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_modules as batch_modules
from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_utils as batch_utils
from pcdet_trail.ops.pointnet2.pointnet2_stack import pointnet2_modules as stack_modules
from pcdet_trail.ops.pointnet2.pointnet2_stack import pointnet2_utils as stack_utils

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def random_xyz(seed: int, *shape: int, scale: float = 10.0) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(0, scale, (*shape, 3)).astype(np.float32))


def reference_fps(xyz: np.ndarray, npoint: int) -> list:
    """The plain loop: start at 0, then repeatedly the point farthest from the picked set (float32)."""
    min_d2 = np.full(len(xyz), 1e10, dtype=np.float32)
    picked = [0]
    for _ in range(1, npoint):
        d = xyz - xyz[picked[-1]]
        min_d2 = np.minimum(min_d2, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        picked.append(int(np.argmax(min_d2)))
    return picked


# ---------------------------------------------------------------------------------------------- sampling
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fps_equals_reference_loop(seed):
    xyz = random_xyz(seed, 2, 700) + torch.tensor([30.0, -20.0, 0.0])
    idx = batch_utils.furthest_point_sample(xyz, 64)
    assert idx.dtype == torch.int32 and idx.shape == (2, 64)
    for b in range(2):
        assert idx[b].tolist() == reference_fps(xyz[b].numpy(), 64)
    assert torch.equal(sampling.fps_torch(xyz, 64), idx)  # the device path, run on CPU
    assert torch.equal(stack_utils.farthest_point_sample(xyz, 64), idx)


def test_fps_edge_cases():
    xyz = random_xyz(3, 1, 5)
    idx = batch_utils.furthest_point_sample(xyz, 8)  # fewer points than samples: the kernel repeats 0
    assert idx[0, :5].sort().values.tolist() == [0, 1, 2, 3, 4] and idx[0, 5:].tolist() == [0, 0, 0]
    assert torch.equal(sampling.fps_torch(xyz, 8), idx)
    assert batch_utils.furthest_point_sample(xyz, 0).shape == (1, 0)
    with pytest.raises(ValueError, match="no points"):
        batch_utils.furthest_point_sample(torch.zeros((1, 0, 3)), 4)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        batch_utils.furthest_point_sample(torch.zeros((10, 3)), 4)


def test_stack_fps_three_frames_of_different_sizes():
    sizes, npoints = [300, 120, 57], [40, 16, 9]
    frames = [random_xyz(10 + i, n) for i, n in enumerate(sizes)]
    xyz, counts = torch.cat(frames), torch.tensor(sizes, dtype=torch.int32)
    idx = stack_utils.stack_farthest_point_sample(xyz, counts, torch.tensor(npoints, dtype=torch.int32))
    assert idx.dtype == torch.int32 and idx.shape == (sum(npoints),)
    start, pos = 0, 0
    for frame, m in zip(frames, npoints):
        assert (idx[pos:pos + m] - start).tolist() == reference_fps(frame.numpy(), m)  # global indices
        start, pos = start + len(frame), pos + m
    same = stack_utils.stack_farthest_point_sample(xyz, counts, 9)  # an int applies to every frame
    assert same.shape == (27,)


# ---------------------------------------------------------------------------------------------- batch ops
def test_batch_ball_query_hand_case():
    xyz = torch.tensor([[[0.1, 0, 0], [5, 5, 5], [0, 0.2, 0], [0.9, 0, 0]]])
    new_xyz = torch.tensor([[[0.0, 0, 0], [20, 20, 20]]])
    idx = batch_utils.ball_query(0.5, 4, xyz, new_xyz)
    assert idx.dtype == torch.int32 and idx.shape == (1, 2, 4)
    assert idx[0, 0].tolist() == [0, 2, 0, 0] and idx[0, 1].tolist() == [0, 0, 0, 0]


def test_query_and_group_and_group_all():
    xyz = random_xyz(4, 2, 200, scale=3.0)
    features = torch.randn(2, 5, 200, generator=torch.Generator().manual_seed(0))
    new_xyz = xyz[:, :10]
    grouped = batch_utils.QueryAndGroup(0.8, 8, use_xyz=True)(xyz, new_xyz, features)
    assert grouped.shape == (2, 8, 10, 8)
    idx = batch_utils.ball_query(0.8, 8, xyz, new_xyz).long()
    expected_xyz = torch.stack([xyz[b][idx[b]] for b in range(2)]) - new_xyz[:, :, None]  # (B, 10, 8, 3)
    torch.testing.assert_close(grouped[:, :3], expected_xyz.permute(0, 3, 1, 2))
    torch.testing.assert_close(grouped[:, 3:], torch.stack([features[b][:, idx[b]] for b in range(2)]))
    assert batch_utils.QueryAndGroup(0.8, 8, use_xyz=False)(xyz, new_xyz, features).shape == (2, 5, 10, 8)
    everything = batch_utils.GroupAll()(xyz, None, features)
    assert everything.shape == (2, 8, 1, 200)
    torch.testing.assert_close(everything[:, :3, 0], xyz.transpose(1, 2))


def test_three_nn_returns_distances_not_squared():
    unknown, known = random_xyz(5, 2, 50), random_xyz(6, 2, 30)
    dist, idx = batch_utils.three_nn(unknown, known)
    assert dist.shape == idx.shape == (2, 50, 3) and idx.dtype == torch.int32
    ref = torch.cdist(unknown.double(), known.double())
    ref_dist, ref_idx = torch.sort(ref, dim=2)
    assert torch.equal(idx.long(), ref_idx[..., :3])
    torch.testing.assert_close(dist.double(), ref_dist[..., :3], atol=1e-5, rtol=1e-5)


def test_batch_gradients_float64():
    gen = torch.Generator().manual_seed(1)
    features = torch.randn(2, 3, 9, dtype=torch.float64, generator=gen, requires_grad=True)
    group_idx = torch.randint(0, 9, (2, 4, 5), generator=gen).int()  # repeats exercise accumulation
    gather_idx = torch.randint(0, 9, (2, 6), generator=gen).int()
    interp_idx = torch.randint(0, 9, (2, 7, 3), generator=gen).int()
    weight = torch.rand(2, 7, 3, dtype=torch.float64, generator=gen)
    assert torch.autograd.gradcheck(lambda f: batch_utils.grouping_operation(f, group_idx), (features,))
    assert torch.autograd.gradcheck(lambda f: batch_utils.gather_operation(f, gather_idx), (features,))
    assert torch.autograd.gradcheck(lambda f: batch_utils.three_interpolate(f, interp_idx, weight), (features,))
    out = batch_utils.three_interpolate(features, interp_idx, weight)
    manual = (features[0][:, interp_idx[0].long()] * weight[0][None]).sum(-1)
    torch.testing.assert_close(out[0], manual)


POINTRCNN_SA = EasyDict(NPOINTS=[64, 32, 16, 8], RADIUS=[[0.1, 0.5], [0.5, 1.0], [1.0, 2.0], [2.0, 4.0]],
                        NSAMPLE=[[16, 32], [16, 32], [16, 32], [16, 32]],
                        MLPS=[[[16, 16, 32], [32, 32, 64]], [[64, 64, 128], [64, 96, 128]],
                              [[128, 196, 256], [128, 196, 256]], [[256, 256, 512], [256, 384, 512]]])


def reference_keys(reference_dir: str, model: str, prefix: str) -> list:
    """(key without prefix, shape) rows of one model's OpenPCDet state_dict dump."""
    rows, inside = [], False
    with open(f"{reference_dir}/openpcdet_state_dict_keys.txt") as f:
        for line in f:
            if line.startswith("====="):
                inside = model in line
            elif inside and line.startswith(prefix):
                key, rest = line.split(" ", 1)
                rows.append((key[len(prefix):], rest.rsplit(" ", 1)[0]))
    return rows


def module_keys(module: torch.nn.Module) -> list:
    return [(k, str(tuple(v.shape))) for k, v in module.state_dict().items()]


def test_pointnet2msg_sa_and_fp_layouts_match_openpcdet(reference_dir):
    channel_in = 1  # PointRCNN: 4 point features -> 1 besides xyz
    for k, npoint in enumerate(POINTRCNN_SA.NPOINTS):
        mlps = [[channel_in] + spec for spec in POINTRCNN_SA.MLPS[k]]
        module = batch_modules.PointnetSAModuleMSG(npoint=npoint, radii=POINTRCNN_SA.RADIUS[k],
                                                   nsamples=POINTRCNN_SA.NSAMPLE[k], mlps=mlps, use_xyz=True)
        assert mlps[0][0] == channel_in  # the caller's lists are left alone
        assert module_keys(module) == reference_keys(reference_dir, "kitti_models/pointrcnn.yaml",
                                                     f"backbone_3d.SA_modules.{k}.")
        channel_in = sum(spec[-1] for spec in mlps)
    fp = batch_modules.PointnetFPModule(mlp=[257, 128, 128])
    assert module_keys(fp) == reference_keys(reference_dir, "kitti_models/pointrcnn.yaml", "backbone_3d.FP_modules.0.")


def test_sa_and_fp_modules_forward():
    torch.manual_seed(0)
    xyz = random_xyz(7, 2, 256, scale=4.0)
    features = torch.randn(2, 1, 256)
    sa = batch_modules.PointnetSAModuleMSG(npoint=32, radii=[0.5, 1.0], nsamples=[8, 16], mlps=[[1, 8], [1, 16]])
    new_xyz, new_features = sa(xyz, features)
    assert new_xyz.shape == (2, 32, 3) and new_features.shape == (2, 24, 32)
    idx = batch_utils.furthest_point_sample(xyz, 32).long()
    torch.testing.assert_close(new_xyz, torch.stack([xyz[b][idx[b]] for b in range(2)]))
    single = batch_modules.PointnetSAModule(mlp=[24, 32], npoint=None)  # group all
    global_xyz, global_features = single(new_xyz, new_features)
    assert global_xyz is None and global_features.shape == (2, 32, 1)
    fp = batch_modules.PointnetFPModule(mlp=[24 + 1, 16])
    assert fp(xyz, new_xyz, features, new_features).shape == (2, 16, 256)
    with pytest.raises(ValueError, match="one entry per scale"):
        batch_modules.PointnetSAModuleMSG(npoint=4, radii=[0.5], nsamples=[8, 8], mlps=[[1, 8]])


# ---------------------------------------------------------------------------------------------- stack ops
def three_frames():
    sizes, centres = [400, 150, 60], [30, 12, 7]
    frames = [random_xyz(20 + i, n, scale=3.0) for i, n in enumerate(sizes)]
    new_frames = [f[:m] + 0.05 for f, m in zip(frames, centres)]
    new_frames[2] = new_frames[2] + torch.tensor([50.0, 0, 0])  # frame 3: every ball empty
    as_cnt = lambda counts: torch.tensor(counts, dtype=torch.int32)  # noqa: E731
    return frames, new_frames, as_cnt(sizes), as_cnt(centres)


def test_stack_ball_query_matches_batch_per_frame():
    frames, new_frames, cnt, new_cnt = three_frames()
    idx, empty = stack_utils.ball_query(0.6, 16, torch.cat(frames), cnt, torch.cat(new_frames), new_cnt)
    assert idx.dtype == torch.int32 and idx.shape == (49, 16) and empty.dtype == torch.bool
    pos = 0
    for frame, new in zip(frames, new_frames):
        ref = batch_utils.ball_query(0.6, 16, frame[None], new[None])[0]
        assert torch.equal(idx[pos:pos + len(new)], ref)  # local indices, as OpenPCDet
        pos += len(new)
    assert empty[-7:].all() and not empty[:42].any()


def test_stack_query_and_group_zeros_empty_balls():
    frames, new_frames, cnt, new_cnt = three_frames()
    xyz, new_xyz = torch.cat(frames), torch.cat(new_frames)
    features = torch.randn(len(xyz), 4, generator=torch.Generator().manual_seed(2))
    grouped, idx = stack_utils.QueryAndGroup(0.6, 16)(xyz, cnt, new_xyz, new_cnt, features)
    assert grouped.shape == (49, 7, 16)
    assert grouped[-7:].abs().sum() == 0
    global_idx = idx[30:42].long() + 400  # frame 2 rows
    torch.testing.assert_close(grouped[30:42, 3:], features[global_idx].permute(0, 2, 1))
    torch.testing.assert_close(grouped[30:42, :3], (xyz[global_idx] - new_xyz[30:42, None]).permute(0, 2, 1))


def test_stack_three_nn_and_interpolate():
    frames, new_frames, cnt, new_cnt = three_frames()
    dist, idx = stack_utils.three_nn(torch.cat(frames), cnt, torch.cat(new_frames), new_cnt)
    assert dist.shape == idx.shape == (610, 3) and idx.dtype == torch.int32
    offsets = [0, 30, 42]
    for f, (frame, new) in enumerate(zip(frames, new_frames)):
        rows = slice(sum(len(x) for x in frames[:f]), sum(len(x) for x in frames[:f + 1]))
        ref_dist, ref_idx = batch_utils.three_nn(frame[None], new[None])
        assert torch.equal(idx[rows], ref_idx[0] + offsets[f])  # global indices into known
        torch.testing.assert_close(dist[rows], ref_dist[0])


def test_stack_ops_with_an_empty_frame_in_the_middle():
    """Frame 2 of 3 has no points: its balls are empty (all-zero rows, mask set), its 3-NN padded."""
    frames = [random_xyz(40, 80, scale=2.0), random_xyz(41, 0), random_xyz(42, 50, scale=2.0)]
    new_frames = [frames[0][:6] + 0.05, random_xyz(43, 4, scale=2.0), frames[2][:5] + 0.05]
    cnt = torch.tensor([80, 0, 50], dtype=torch.int32)
    new_cnt = torch.tensor([6, 4, 5], dtype=torch.int32)
    xyz, new_xyz = torch.cat(frames), torch.cat(new_frames)
    features = torch.randn(130, 2, generator=torch.Generator().manual_seed(4))
    grouped, idx = stack_utils.QueryAndGroup(0.5, 8)(xyz, cnt, new_xyz, new_cnt, features)
    _, empty = stack_utils.ball_query(0.5, 8, xyz, cnt, new_xyz, new_cnt)
    assert empty.tolist() == [False] * 6 + [True] * 4 + [False] * 5
    assert idx[6:10].abs().sum() == 0 and grouped[6:10].abs().sum() == 0
    third = batch_utils.ball_query(0.5, 8, frames[2][None], new_frames[2][None])[0]
    assert torch.equal(idx[10:], third)  # local indices of frame 3, unaffected by the empty frame
    torch.testing.assert_close(grouped[10:, 3:], features[80 + third.long()].permute(0, 2, 1))
    dist, nn_idx = stack_utils.three_nn(new_xyz, new_cnt, xyz, cnt)
    assert torch.isinf(dist[6:10]).all() and nn_idx[6:10].tolist() == [[80, 80, 80]] * 4  # as the kernel: 0 + start
    ref_dist, ref_idx = batch_utils.three_nn(new_frames[2][None], frames[2][None])
    assert torch.equal(nn_idx[10:], ref_idx[0] + 80)
    with pytest.raises(ValueError, match="no points"):
        stack_utils.stack_farthest_point_sample(xyz, cnt, 2)
    with pytest.raises(ValueError, match="frames"):
        stack_utils.ball_query(0.5, 8, xyz, cnt, new_xyz, torch.tensor([6, 9], dtype=torch.int32))


def lattice_frame(seed: int):
    """Known points on a lattice, unknown points at cell centres / on nodes: distances tie in bulk."""
    rng = np.random.default_rng(seed)
    lattice = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    known = torch.from_numpy((lattice[rng.permutation(len(lattice))] * 0.1).astype(np.float32))
    unknown = torch.from_numpy(((rng.integers(0, 5, (120, 3)) + rng.integers(0, 2, (120, 1)) * 0.5) * 0.1)
                               .astype(np.float32))
    return unknown, known


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_three_nn_ties_match_the_kernel_scan(seed):
    """OpenPCDet's three_nn keeps the lowest index among equal distances (strict < in index order)."""
    unknown, known = lattice_frame(seed)
    d = unknown[:, None, :] - known[None, :, :]
    d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    ref_idx = torch.from_numpy(np.argsort(d2.numpy(), axis=1, kind="stable")[:, :3])
    dist, idx = batch_utils.three_nn(unknown[None], known[None])
    assert torch.equal(idx[0].long(), ref_idx)
    torch.testing.assert_close(dist[0], torch.sqrt(d2.gather(1, ref_idx)))
    cnt = torch.tensor([len(unknown)], dtype=torch.int32)
    _, stack_idx = stack_utils.three_nn(unknown, cnt, known, torch.tensor([len(known)], dtype=torch.int32))
    assert torch.equal(stack_idx.long(), ref_idx)


def test_fps_and_ball_query_two_threads_are_identical(torch_threads):
    xyz = random_xyz(44, 2, 2000, scale=20.0)
    single = (batch_utils.furthest_point_sample(xyz, 128), sampling.fps_torch(xyz, 128))
    new_xyz = xyz[:, :100] + 0.1
    single_bq = batch_utils.ball_query(1.5, 16, xyz, new_xyz)
    with torch_threads(2):
        runs = [(batch_utils.furthest_point_sample(xyz, 128), sampling.fps_torch(xyz, 128),
                 batch_utils.ball_query(1.5, 16, xyz, new_xyz)) for _ in range(2)]
    for run in runs:
        assert torch.equal(run[0], single[0]) and torch.equal(run[1], single[0]) and torch.equal(run[2], single_bq)


def test_stack_gradients_float64():
    gen = torch.Generator().manual_seed(3)
    features = torch.randn(12, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    feat_cnt, idx_cnt = torch.tensor([5, 7], dtype=torch.int32), torch.tensor([2, 3], dtype=torch.int32)
    local_idx = torch.cat([torch.randint(0, 5, (2, 4), generator=gen), torch.randint(0, 7, (3, 4), generator=gen)])
    assert torch.autograd.gradcheck(
        lambda f: stack_utils.grouping_operation(f, feat_cnt, local_idx.int(), idx_cnt), (features,))
    interp_idx = torch.randint(0, 12, (6, 3), generator=gen).int()
    weight = torch.rand(6, 3, dtype=torch.float64, generator=gen)
    assert torch.autograd.gradcheck(lambda f: stack_utils.three_interpolate(f, interp_idx, weight), (features,))
    grouped = stack_utils.grouping_operation(features, feat_cnt, local_idx.int(), idx_cnt)
    torch.testing.assert_close(grouped[2], features[local_idx[2] + 5].t())  # frame 2 offset added


def test_stack_sa_layout_matches_pv_rcnn(reference_dir):
    config = EasyDict(MLPS=[[16, 16], [16, 16]], POOL_RADIUS=[0.4, 0.8], NSAMPLE=[16, 16])
    layer, c_out = stack_modules.build_local_aggregation_module(input_channels=16, config=config)
    assert c_out == 32 and config.MLPS == [[16, 16], [16, 16]]  # cfg not modified in place
    assert module_keys(layer) == reference_keys(reference_dir, "kitti_models/pv_rcnn.yaml", "pfe.SA_layers.0.")
    roi_cfg = EasyDict(MLPS=[[64, 64], [64, 64]], POOL_RADIUS=[0.8, 1.6], NSAMPLE=[16, 16])
    roi_layer, _ = stack_modules.build_local_aggregation_module(input_channels=128, config=roi_cfg)
    assert module_keys(roi_layer) == reference_keys(reference_dir, "kitti_models/pv_rcnn.yaml",
                                                    "roi_head.roi_grid_pool_layer.")
    with pytest.raises(ValueError, match="StackSAModuleMSG"):
        stack_modules.build_local_aggregation_module(16, EasyDict(NAME="VectorPoolAggregationModuleMSG"))


def test_stack_modules_forward():
    torch.manual_seed(1)
    frames, new_frames, cnt, new_cnt = three_frames()
    xyz, new_xyz = torch.cat(frames), torch.cat(new_frames)
    features = torch.randn(len(xyz), 4)
    sa = stack_modules.StackSAModuleMSG(radii=[0.4, 0.8], nsamples=[8, 16], mlps=[[4, 8], [4, 16]])
    out_xyz, out_features = sa(xyz, cnt, new_xyz, new_cnt, features)
    assert out_xyz is new_xyz and out_features.shape == (49, 24)
    fp = stack_modules.StackPointnetFPModule(mlp=[24 + 4, 8])
    assert fp(xyz, cnt, new_xyz, new_cnt, features, out_features).shape == (610, 8)


@requires_cuda
@pytest.mark.cuda
def test_cuda_matches_cpu():
    xyz = random_xyz(30, 2, 3000, scale=20.0)
    assert torch.equal(batch_utils.furthest_point_sample(xyz.cuda(), 256).cpu(),
                       batch_utils.furthest_point_sample(xyz, 256))
    new_xyz = xyz[:, :200] + 0.1
    assert torch.equal(batch_utils.ball_query(1.0, 32, xyz.cuda(), new_xyz.cuda()).cpu(),
                       batch_utils.ball_query(1.0, 32, xyz, new_xyz))
    dist_gpu, idx_gpu = batch_utils.three_nn(new_xyz.cuda(), xyz.cuda())
    dist_cpu, idx_cpu = batch_utils.three_nn(new_xyz, xyz)
    assert torch.equal(idx_gpu.cpu(), idx_cpu)
    torch.testing.assert_close(dist_gpu.cpu(), dist_cpu)
    frames, new_frames, cnt, new_cnt = three_frames()
    args = (torch.cat(frames), cnt, torch.cat(new_frames), new_cnt)
    idx_cpu, empty_cpu = stack_utils.ball_query(0.6, 16, *args)
    idx_gpu, empty_gpu = stack_utils.ball_query(0.6, 16, *(a.cuda() for a in args))
    assert torch.equal(idx_gpu.cpu(), idx_cpu) and torch.equal(empty_gpu.cpu(), empty_cpu)
    stack_cpu = stack_utils.stack_farthest_point_sample(args[0], cnt, 7)
    stack_gpu = stack_utils.stack_farthest_point_sample(args[0].cuda(), cnt.cuda(), 7)
    assert torch.equal(stack_gpu.cpu(), stack_cpu)


# ---------------------------------------------------------------------------------------------- drop-in
OPENPCDET_ROOT = os.environ.get("OPENPCDET_ROOT", "")  # an OpenPCDet checkout (the folder holding pcdet/)


def _point_pcdet_ops_at_ours(monkeypatch) -> None:
    """Make `import pcdet...` load OpenPCDet's model code, with every `pcdet.ops` module replaced by ours."""
    root = os.path.join(OPENPCDET_ROOT, "pcdet")
    packages = ["", "models", "models/backbones_3d", "models/backbones_3d/pfe", "models/roi_heads",
                "models/roi_heads/target_assigner", "models/dense_heads", "models/dense_heads/target_assigner",
                "models/model_utils", "utils"]
    for sub in packages:  # bare packages: their __init__ would import spconv and the CUDA extensions
        module = types.ModuleType("pcdet" + ("." + sub.replace("/", ".") if sub else ""))
        module.__path__ = [os.path.join(root, sub)]
        monkeypatch.setitem(sys.modules, module.__name__, module)
    ops = ["", ".pointnet2", ".pointnet2.pointnet2_batch", ".pointnet2.pointnet2_batch.pointnet2_utils",
           ".pointnet2.pointnet2_batch.pointnet2_modules", ".pointnet2.pointnet2_stack",
           ".pointnet2.pointnet2_stack.pointnet2_utils", ".pointnet2.pointnet2_stack.pointnet2_modules",
           ".iou3d_nms", ".iou3d_nms.iou3d_nms_utils", ".roiaware_pool3d", ".roiaware_pool3d.roiaware_pool3d_utils",
           ".roipoint_pool3d", ".roipoint_pool3d.roipoint_pool3d_utils"]
    for name in ops:
        monkeypatch.setitem(sys.modules, "pcdet.ops" + name, importlib.import_module("pcdet_trail.ops" + name))
    monkeypatch.setitem(sys.modules, "SharedArray", types.ModuleType("SharedArray"))
    monkeypatch.setattr(torch.Tensor, "cuda", lambda self, *args, **kwargs: self)  # OpenPCDet hard-codes .cuda()


@pytest.mark.skipif(not (OPENPCDET_ROOT and os.path.isdir(os.path.join(OPENPCDET_ROOT, "pcdet"))),
                    reason="set OPENPCDET_ROOT to an OpenPCDet checkout to run its model code on these ops")
def test_openpcdet_model_code_runs_on_these_ops(monkeypatch):
    before = set(sys.modules)
    _point_pcdet_ops_at_ours(monkeypatch)
    try:
        _run_openpcdet_point_models()
    finally:
        for name in set(sys.modules) - before:
            if name.startswith("pcdet."):
                del sys.modules[name]  # OpenPCDet's model modules, imported against the stubs


def _run_openpcdet_point_models() -> None:
    """PointRCNN's backbone + heads (train) and PV-RCNN's VSA + RoI head (eval), from OpenPCDet's source."""
    cfg_dir = os.path.join(os.path.dirname(__file__), "..", "..", "cfgs", "kitti_models")
    pointrcnn = EasyDict(yaml.safe_load(open(os.path.join(cfg_dir, "pointrcnn.yaml"))))
    pv_rcnn = EasyDict(yaml.safe_load(open(os.path.join(cfg_dir, "pv_rcnn.yaml"))))
    backbone_mod = importlib.import_module("pcdet.models.backbones_3d.pointnet2_backbone")
    point_head_mod = importlib.import_module("pcdet.models.dense_heads.point_head_box")
    rcnn_head_mod = importlib.import_module("pcdet.models.roi_heads.pointrcnn_head")
    vsa_mod = importlib.import_module("pcdet.models.backbones_3d.pfe.voxel_set_abstraction")
    pv_head_mod = importlib.import_module("pcdet.models.roi_heads.pvrcnn_head")
    torch.manual_seed(0)
    batch, num_points = 2, 1024
    xyz = torch.rand(batch * num_points, 3) * torch.tensor([40.0, 40.0, 3.0]) + torch.tensor([0.0, -20.0, -2.0])
    points = torch.cat([torch.arange(batch).repeat_interleave(num_points)[:, None].float(), xyz,
                        torch.rand(batch * num_points, 1)], dim=1)
    rois = torch.cat([torch.rand(batch, 16, 2) * 40 - torch.tensor([0.0, 20.0]), torch.full((batch, 16, 1), -1.0),
                      torch.tensor([3.9, 1.6, 1.56]).expand(batch, 16, 3), torch.rand(batch, 16, 1) * 6 - 3], dim=2)
    gt_boxes = torch.cat([rois[:, :4], torch.ones(batch, 4, 1)], dim=2)

    backbone = backbone_mod.PointNet2MSG(pointrcnn.MODEL.BACKBONE_3D, input_channels=4)
    batch_dict = backbone({"points": points, "batch_size": batch})
    assert batch_dict["point_features"].shape == (batch * num_points, 128)
    point_head = point_head_mod.PointHeadBox(num_class=3, input_channels=128, model_cfg=pointrcnn.MODEL.POINT_HEAD,
                                             predict_boxes_when_training=True)
    batch_dict = point_head(dict(batch_dict, gt_boxes=gt_boxes))  # targets: points_in_boxes_gpu
    assert torch.isfinite(point_head.get_loss()[0])
    rcnn_head = rcnn_head_mod.PointRCNNHead(input_channels=128, model_cfg=pointrcnn.MODEL.ROI_HEAD, num_class=1)
    # proposals by rotated NMS, targets by 3D IoU, features by RoI point pooling
    rcnn_dict = rcnn_head(dict(batch_dict, gt_boxes=gt_boxes, cls_preds_normalized=False))
    assert torch.isfinite(rcnn_head.get_loss()[0])
    rois_per_image = pointrcnn.MODEL.ROI_HEAD.TARGET_CONFIG.ROI_PER_IMAGE
    assert rcnn_head.forward_ret_dict["rcnn_cls"].shape[0] == batch * rois_per_image
    assert rcnn_dict["rois"].shape == (batch, rois_per_image, 7)

    vsa = vsa_mod.VoxelSetAbstraction(pv_rcnn.MODEL.PFE, voxel_size=[0.05, 0.05, 0.1],
                                      point_cloud_range=[0, -40, -3, 70.4, 40, 1], num_bev_features=256,
                                      num_rawpoint_features=4).eval()
    sparse = {}
    for name, (channels, stride) in {"x_conv1": (16, 1), "x_conv2": (32, 2), "x_conv3": (64, 4),
                                     "x_conv4": (64, 8)}.items():
        indices = torch.stack([torch.randint(0, batch, (800,)), torch.randint(0, 40 // stride, (800,)),
                               torch.randint(0, 1600 // stride, (800,)), torch.randint(0, 1408 // stride, (800,))], 1)
        sparse[name] = types.SimpleNamespace(features=torch.rand(800, channels), indices=indices.int())
    with torch.no_grad():
        pv_dict = vsa({"points": points, "batch_size": batch, "multi_scale_3d_features": sparse,
                       "spatial_features": torch.rand(batch, 256, 200, 176), "spatial_features_stride": 8})
        assert pv_dict["point_features"].shape == (batch * pv_rcnn.MODEL.PFE.NUM_KEYPOINTS, 128)
        pv_head = pv_head_mod.PVRCNNHead(input_channels=128, model_cfg=pv_rcnn.MODEL.ROI_HEAD, num_class=1,
                                         backbone_channels=None, point_cloud_range=[0, -40, -3, 70.4, 40, 1]).eval()
        pv_dict = pv_head(dict(pv_dict, rois=rois, roi_scores=torch.rand(batch, 16), has_class_labels=False,
                               roi_labels=torch.ones(batch, 16, dtype=torch.long),
                               point_cls_scores=torch.rand(pv_dict["point_features"].shape[0])))
    assert pv_dict["batch_cls_preds"].shape == (batch, 16, 1)
