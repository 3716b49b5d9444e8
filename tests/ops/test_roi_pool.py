"""Points-in-boxes, RoI-aware pooling and RoI point pooling: OpenPCDet's inequalities and sampling rules."""
import math

import numpy as np
import pytest
import torch

from pcdet_trail.ops.roiaware_pool3d import roiaware_pool3d_utils as roiaware
from pcdet_trail.ops.roipoint_pool3d import roipoint_pool3d_utils as roipoint
from pcdet_trail.utils import box_utils

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def box_frame_points(box, local: np.ndarray) -> np.ndarray:
    """Points given in the box frame (K, 3) -> LiDAR frame."""
    c, s = math.cos(box[6]), math.sin(box[6])
    x = box[0] + local[:, 0] * c - local[:, 1] * s
    y = box[1] + local[:, 0] * s + local[:, 1] * c
    return np.stack([x, y, box[2] + local[:, 2]], 1).astype(np.float32)


BOX = np.array([[10.0, -4.0, -1.0, 4.0, 2.0, 1.6, 0.6]], dtype=np.float32)


def test_points_in_boxes_cpu_margins_and_types():
    local = np.array([[0.0, 0.0, 0.0], [1.995, 0.0, 0.0], [2.005, 0.0, 0.0], [2.02, 0.0, 0.0],
                      [0.0, 0.0, 0.79], [0.0, 0.0, 0.81], [0.0, 0.999, 0.0]])
    points = box_frame_points(BOX[0], local)
    mask = roiaware.points_in_boxes_cpu(points, BOX)
    assert isinstance(mask, np.ndarray) and mask.dtype == np.int32 and mask.shape == (1, 7)
    # CPU kernel margin 1e-2 in x/y: 2.005 is inside, 2.02 is not; z has no margin
    assert mask[0].tolist() == [1, 1, 1, 0, 1, 0, 1]
    as_tensor = roiaware.points_in_boxes_cpu(torch.from_numpy(points), torch.from_numpy(BOX))
    assert isinstance(as_tensor, torch.Tensor) and as_tensor.tolist() == mask.tolist()
    gpu_rule = roiaware.points_in_boxes_gpu(torch.from_numpy(points)[None], torch.from_numpy(BOX)[None])
    assert gpu_rule[0].tolist() == [0, 0, -1, -1, 0, -1, 0]  # CUDA kernel margin 1e-5


def test_points_in_boxes_z_boundary_is_inclusive():
    box = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]], dtype=np.float32)
    points = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0001]], dtype=np.float32)
    assert roiaware.points_in_boxes_cpu(points, box)[0].tolist() == [1, 1, 0]


def test_points_in_boxes_gpu_first_box_wins_and_heading_pi():
    boxes = torch.tensor([[[0.0, 0, 0, 4, 2, 2, math.pi], [1.0, 0, 0, 4, 2, 2, -math.pi],
                           [0.0, 0, 0, 0, 0, 0, 0]]])  # the last box is zero padding
    points = torch.tensor([[[0.5, 0, 0], [2.5, 0.5, 0], [10, 10, 0], [-1.9, -0.9, 0.9]]])
    idx = roiaware.points_in_boxes_gpu(points, boxes)
    assert idx.dtype == torch.int32 and idx.tolist() == [[0, 1, -1, 0]]
    two_frames = roiaware.points_in_boxes_gpu(points.repeat(2, 1, 1), torch.cat([boxes, boxes.flip(1)]))
    assert two_frames[1].tolist() == [1, 1, -1, 2]  # order of boxes decides (padding box last -> first)
    assert roiaware.points_in_boxes_gpu(torch.zeros((1, 0, 3)), boxes).shape == (1, 0)


@pytest.mark.parametrize("seed", [0, 1])
def test_points_in_boxes_random_against_numpy(seed):
    rng = np.random.default_rng(seed)
    boxes = np.concatenate([rng.uniform(-5, 5, (6, 3)), rng.uniform(1, 4, (6, 3)),
                            rng.uniform(-math.pi, math.pi, (6, 1))], 1).astype(np.float32)
    points = rng.uniform(-6, 6, (6000, 3)).astype(np.float32)
    shift = points[None] - boxes[:, None, :3]
    c, s = np.cos(-boxes[:, 6:7]), np.sin(-boxes[:, 6:7])
    lx, ly = shift[..., 0] * c - shift[..., 1] * s, shift[..., 0] * s + shift[..., 1] * c
    ref = ((np.abs(shift[..., 2]) <= boxes[:, 5:6] / 2) & (np.abs(lx) < boxes[:, 3:4] / 2 + 1e-2)
           & (np.abs(ly) < boxes[:, 4:5] / 2 + 1e-2))
    got = roiaware.points_in_boxes_cpu(points, boxes)
    assert (got != ref).sum() <= 2 and ref.sum() > 100  # equal but for float32 rounding at the faces


def reference_roiaware(rois, pts, feats, out, cap, method):
    """Direct transcription of the pooling rule with Python loops (small inputs only)."""
    pooled = np.zeros((len(rois), out, out, out, feats.shape[1]), dtype=np.float32)
    inside = roiaware.points_in_boxes_mask(torch.from_numpy(pts), torch.from_numpy(rois)).numpy()
    for r, roi in enumerate(rois):
        cells = {}
        for p in np.nonzero(inside[r])[0]:
            c, s = math.cos(-roi[6]), math.sin(-roi[6])
            sx, sy = pts[p, 0] - roi[0], pts[p, 1] - roi[1]
            local = (sx * c - sy * s, sx * s + sy * c, pts[p, 2] - roi[2])
            key = tuple(min(max(int((local[a] + roi[3 + a] / 2) / (roi[3 + a] / out)), 0), out - 1)
                        for a in range(3))
            if len(cells.setdefault(key, [])) < cap - 1:
                cells[key].append(p)
        for key, members in cells.items():
            values = feats[members]
            pooled[(r, *key)] = values.max(0) if method == "max" else values.mean(0)
    return pooled


@pytest.mark.parametrize("method", ["max", "avg"])
def test_roiaware_pool_matches_reference(method):
    rng = np.random.default_rng(2)
    rois = np.array([[0.0, 0, 0, 4, 3, 2, 0.4], [1.0, 1, 0.2, 2, 2, 1, -2.0]], dtype=np.float32)
    pts = rng.uniform(-2.5, 2.5, (600, 3)).astype(np.float32)
    feats = rng.normal(size=(600, 5)).astype(np.float32)
    pool = roiaware.RoIAwarePool3d(out_size=3, max_pts_each_voxel=6)  # small cap: the cap matters
    got = pool(torch.from_numpy(rois), torch.from_numpy(pts), torch.from_numpy(feats), pool_method=method)
    assert got.shape == (2, 3, 3, 3, 5)
    np.testing.assert_allclose(got.numpy(), reference_roiaware(rois, pts, feats, 3, 6, method), atol=1e-6)
    non_cubic = roiaware.RoIAwarePool3d(out_size=(4, 3, 2))(torch.from_numpy(rois), torch.from_numpy(pts),
                                                             torch.from_numpy(feats), method)
    assert non_cubic.shape == (2, 4, 3, 2, 5)


@pytest.mark.parametrize("method", ["max", "avg"])
def test_roiaware_pool_gradcheck(method):
    rng = np.random.default_rng(3)
    rois = torch.tensor([[0.0, 0, 0, 2, 2, 2, 0.3]])
    pts = torch.from_numpy(rng.uniform(-1.2, 1.2, (40, 3)).astype(np.float32))
    feats = torch.from_numpy(rng.permutation(80).reshape(40, 2) / 10.0).requires_grad_(True)  # distinct: no ties
    fn = lambda f: roiaware.RoIAwarePool3d(2, 8)(rois, pts, f, method)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (feats,))


def test_roiaware_pool_bad_method():
    with pytest.raises(ValueError, match="pool_method"):
        roiaware.RoIAwarePool3d(2)(torch.zeros((1, 7)), torch.zeros((3, 3)), torch.zeros((3, 2)), "sum")


def test_roipoint_pool_sampling_semantics():
    box = np.array([5.0, 5.0, 0.0, 2.0, 2.0, 2.0, 0.0], dtype=np.float32)
    points = np.array([[20, 20, 0], [5.1, 5, 0], [30, 0, 0], [5, 4.5, 0.5], [6.4, 5, 0], [4.9, 5.2, -0.2]],
                      dtype=np.float32)  # point 4 lies in the box only after enlarging by 1.0
    features = np.arange(12, dtype=np.float32).reshape(6, 2)
    boxes = torch.from_numpy(np.stack([box, box + np.array([40, 0, 0, 0, 0, 0, 0], dtype=np.float32)]))[None]
    pool = roipoint.RoIPointPool3d(num_sampled_points=7, pool_extra_width=1.0)
    pooled, empty = pool(torch.from_numpy(points)[None], torch.from_numpy(features)[None], boxes)
    assert pooled.shape == (1, 2, 7, 5) and empty.dtype == torch.int32 and empty.tolist() == [[0, 1]]
    expected_order = [1, 3, 4, 5, 1, 3, 4]  # index order, then cyclic repetition
    expected = np.concatenate([points, features], 1)[expected_order]
    np.testing.assert_array_equal(pooled[0, 0].numpy(), expected)
    assert pooled[0, 1].abs().sum() == 0
    tight, _ = roipoint.RoIPointPool3d(num_sampled_points=3, pool_extra_width=[0.0, 0.0, 0.0])(
        torch.from_numpy(points)[None], torch.from_numpy(features)[None], boxes)
    assert tight[0, 0, :, 0:3].tolist() == points[[1, 3, 5]].tolist()  # first 3 of the 3 inside


def test_roipoint_pool_batch_and_bad_input():
    rng = np.random.default_rng(4)
    points = torch.from_numpy(rng.uniform(-3, 3, (2, 1500, 3)).astype(np.float32))
    features = torch.from_numpy(rng.normal(size=(2, 1500, 4)).astype(np.float32))
    boxes = torch.tensor([[[0.0, 0, 0, 3, 3, 3, 0.5]] * 3, [[1.0, 1, 0, 2, 2, 2, -0.5]] * 3])
    pooled, empty = roipoint.RoIPointPool3d(num_sampled_points=64)(points, features, boxes)
    assert pooled.shape == (2, 3, 64, 7) and not empty.any()
    inside = roiaware.points_in_boxes_mask(points[1], box_utils.enlarge_box3d(boxes[1], 1.0))[0]
    first = torch.nonzero(inside).squeeze(1)[:64]
    assert len(first) == 64
    torch.testing.assert_close(pooled[1, 0, :, :3], points[1, first])
    torch.testing.assert_close(pooled[1, 0, :, 3:], features[1, first])
    with pytest.raises(ValueError, match="boxes3d"):
        roipoint.RoIPointPool3d()(points, features, boxes[:1])


@requires_cuda
@pytest.mark.cuda
def test_cuda_matches_cpu():
    rng = np.random.default_rng(5)
    points = torch.from_numpy(rng.uniform(-5, 5, (2, 2000, 3)).astype(np.float32))
    features = torch.from_numpy(rng.normal(size=(2, 2000, 4)).astype(np.float32))
    boxes = torch.tensor([[[0.0, 0, 0, 3, 3, 3, 0.5], [2.0, 2, 0, 2, 2, 2, 1.0]]] * 2)
    assert torch.equal(roiaware.points_in_boxes_gpu(points.cuda(), boxes.cuda()).cpu(),
                       roiaware.points_in_boxes_gpu(points, boxes))
    cpu = roipoint.RoIPointPool3d(128)(points, features, boxes)
    gpu = roipoint.RoIPointPool3d(128)(points.cuda(), features.cuda(), boxes.cuda())
    assert torch.equal(gpu[0].cpu(), cpu[0]) and torch.equal(gpu[1].cpu(), cpu[1])
    pool = roiaware.RoIAwarePool3d(4, 32)
    for method in ("max", "avg"):
        ref = pool(boxes[0], points[0], features[0], method)
        torch.testing.assert_close(pool(boxes[0].cuda(), points[0].cuda(), features[0].cuda(), method).cpu(), ref)


def test_empty_inputs():
    pts, feats = torch.rand(50, 3), torch.rand(50, 4)
    assert roiaware.RoIAwarePool3d(3)(torch.zeros((0, 7)), pts, feats).shape == (0, 3, 3, 3, 4)
    far_roi = torch.tensor([[100.0, 0, 0, 1, 1, 1, 0]])
    assert roiaware.RoIAwarePool3d(3)(far_roi, pts, feats, "avg").abs().sum() == 0
    assert roiaware.points_in_boxes_cpu(np.zeros((0, 3), dtype=np.float32), np.zeros((2, 7))).shape == (2, 0)
    pooled, empty = roipoint.RoIPointPool3d(8)(torch.zeros((0, 5, 3)), torch.zeros((0, 5, 2)), torch.zeros((0, 3, 7)))
    assert pooled.shape == (0, 3, 8, 5) and empty.shape == (0, 3)
    pooled, empty = roipoint.RoIPointPool3d(8)(torch.zeros((1, 0, 3)), torch.zeros((1, 0, 2)), torch.rand(1, 2, 7))
    assert pooled.shape == (1, 2, 8, 5) and empty.tolist() == [[1, 1]]
