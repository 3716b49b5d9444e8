"""The exact mode (`exact=True`) of rotated BEV intersection / IoU / NMS against a float64 shapely oracle,
on both code paths. (The default, OpenPCDet's kernel semantics, is tested in test_iou3d_kernel_semantics.py.)

The CPU path is the numba kernel; the device path (what CUDA tensors run) is the vectorised torch
clipping of `rotated_geometry`, which is exercised here on CPU tensors too.
"""
import math

import numpy as np
import pytest
import torch

from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils as iou_utils
from pcdet_trail.ops.iou3d_nms import rotated_geometry
from pcdet_trail.ops.iou3d_nms._cpu_kernels import IOU_3D, IOU_BEV

shapely_geometry = pytest.importorskip("shapely.geometry")

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.fixture(autouse=True)
def exact_overlap():
    """Every test here runs the exact mode (the functions' default is OpenPCDet's kernel semantics)."""
    iou_utils.use_exact_overlap(True)
    yield
    iou_utils.use_exact_overlap(False)


def random_boxes(rng: np.random.Generator, num: int, centre=(40.0, -20.0), spread=3.0) -> np.ndarray:
    """(num, 7) float64 boxes clustered so that many pairs overlap, at KITTI-like coordinates."""
    boxes = np.zeros((num, 7))
    boxes[:, 0:2] = rng.uniform(-spread, spread, (num, 2)) + np.asarray(centre)
    boxes[:, 2] = rng.uniform(-1, 1, num)
    boxes[:, 3:6] = rng.uniform(0.3, 4.0, (num, 3))
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, num)
    return boxes


def shapely_polygon(box: np.ndarray):
    c, s = math.cos(box[6]), math.sin(box[6])
    local = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * box[3:5]
    corners = np.stack([box[0] + local[:, 0] * c - local[:, 1] * s, box[1] + local[:, 0] * s + local[:, 1] * c], 1)
    return shapely_geometry.Polygon(corners)


def shapely_intersection(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    polys_b = [shapely_polygon(b) for b in boxes_b]
    return np.array([[shapely_polygon(a).intersection(pb).area for pb in polys_b] for a in boxes_a]).reshape(
        len(boxes_a), len(boxes_b))


def shapely_iou_bev(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    inter = shapely_intersection(boxes_a, boxes_b)
    area_a = (boxes_a[:, 3] * boxes_a[:, 4])[:, None]
    area_b = (boxes_b[:, 3] * boxes_b[:, 4])[None, :]
    return inter / np.maximum(area_a + area_b - inter, 1e-8)


def greedy_nms_reference(boxes: np.ndarray, scores: np.ndarray, thresh: float) -> list:
    order = np.argsort(-scores, kind="stable")
    iou = shapely_iou_bev(boxes[order], boxes[order])
    keep, removed = [], np.zeros(len(order), dtype=bool)
    for i in range(len(order)):
        if removed[i]:
            continue
        keep.append(order[i])
        removed |= iou[i] > thresh
    return keep


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_intersection_matches_shapely_numpy_float64(seed):
    rng = np.random.default_rng(seed)
    boxes_a, boxes_b = random_boxes(rng, 40), random_boxes(rng, 30)
    got = iou_utils.boxes_bev_intersection(boxes_a, boxes_b)
    assert isinstance(got, np.ndarray) and got.dtype == np.float64 and got.shape == (40, 30)
    ref = shapely_intersection(boxes_a, boxes_b)
    assert (ref > 0).mean() > 0.2  # the fixture really overlaps
    np.testing.assert_allclose(got, ref, atol=1e-9)


@pytest.mark.parametrize("seed", [3, 4])
def test_intersection_tensor_paths_match_shapely(seed):
    rng = np.random.default_rng(seed)
    boxes_a, boxes_b = random_boxes(rng, 35), random_boxes(rng, 25)
    a32, b32 = torch.from_numpy(boxes_a).float(), torch.from_numpy(boxes_b).float()
    ref32 = shapely_intersection(a32.double().numpy(), b32.double().numpy())  # oracle on the fp32 boxes
    cpu = iou_utils.boxes_bev_intersection(a32, b32)
    assert cpu.dtype == torch.float32 and cpu.shape == (35, 25)
    np.testing.assert_allclose(cpu.numpy(), ref32, atol=1e-5)
    device_f64 = rotated_geometry.intersection_matrix(torch.from_numpy(boxes_a[:, [0, 1, 3, 4, 6]]),
                                                      torch.from_numpy(boxes_b[:, [0, 1, 3, 4, 6]]))
    np.testing.assert_allclose(device_f64.numpy(), shapely_intersection(boxes_a, boxes_b), atol=1e-9)
    device_f32 = rotated_geometry.intersection_matrix(a32[:, [0, 1, 3, 4, 6]], b32[:, [0, 1, 3, 4, 6]])
    np.testing.assert_allclose(device_f32.numpy(), ref32, atol=5e-5)  # fp32 corner math, centred per pair


def test_iou_edge_cases():
    base = np.array([[10.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    same = base.copy()
    flipped = base.copy()
    flipped[0, 6] += math.pi  # a rectangle turned by pi is the same rectangle
    minus_pi = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, -math.pi]])
    plus_pi = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi]])
    touching = np.array([[14.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    axis = np.array([[10.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    inner = np.array([[10.2, 5.1, 0.0, 1.0, 0.5, 1.5, 0.7]])
    iou = iou_utils.boxes_bev_iou_cpu
    np.testing.assert_allclose(iou(base, same), [[1.0]], atol=1e-6)
    np.testing.assert_allclose(iou(base, flipped), [[1.0]], atol=1e-6)
    np.testing.assert_allclose(iou(minus_pi, plus_pi), [[1.0]], atol=1e-6)
    np.testing.assert_allclose(iou(axis, touching), [[0.0]], atol=1e-7)  # share the edge x = 12
    np.testing.assert_allclose(iou(base, inner), [[0.5 / 8.0]], atol=1e-6)  # inner lies inside base
    np.testing.assert_allclose(iou_utils.boxes_bev_intersection(base, inner), [[0.5]], atol=1e-9)
    far = np.array([[100.0, 100.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    assert iou(base, far)[0, 0] == 0.0


def test_rotated_touching_and_corner_contact_have_zero_iou_on_both_paths():
    theta = 0.7
    axis_x, axis_y = np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])
    base = np.array([[30.0, -12.0, 0.0, 4.0, 2.0, 1.5, theta]])
    edge = base.copy()
    edge[0, 0:2] += 4.0 * axis_x  # shares the edge local x = +2
    corner = base.copy()
    corner[0, 0:2] += 4.0 * axis_x + 2.0 * axis_y  # meets base at one corner only
    overlap = base.copy()
    overlap[0, 0:2] += 3.0 * axis_x  # overlaps by 1 x 2 along the heading
    others = np.concatenate([edge, corner, overlap])
    expected = np.array([[0.0, 0.0, 2.0 / (8.0 + 8.0 - 2.0)]])
    np.testing.assert_allclose(iou_utils.boxes_bev_iou_cpu(base, others), expected, atol=1e-6)
    a, b = torch.from_numpy(base), torch.from_numpy(others)
    np.testing.assert_allclose(iou_utils.boxes_iou_bev(a, b).numpy(), expected, atol=1e-9)
    device = iou_utils.pair_values_torch(a, b, IOU_BEV, paired=False, exact=True)
    np.testing.assert_allclose(device.numpy(), expected, atol=1e-9)
    np.testing.assert_allclose(shapely_iou_bev(base, others), expected, atol=1e-9)


def test_zero_padding_boxes_overlap_nothing():
    """OpenPCDet pads gt boxes with all-zero rows; such an empty rectangle has no intersection with anything."""
    box = np.array([[0.5, 0.2, 0.0, 4.0, 2.0, 2.0, 0.3]])
    padding = np.array([[0.0] * 7, [0.5, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0], [0.5, 0.2, 0.0, 0.0, 1.0, 1.0, 0.0]])
    np.testing.assert_array_equal(iou_utils.boxes_bev_intersection(box, padding), [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(iou_utils.boxes_bev_intersection(padding, box), [[0.0], [0.0], [0.0]])
    a, b = torch.from_numpy(box).float(), torch.from_numpy(padding).float()
    for mode in (IOU_BEV, IOU_3D):
        assert iou_utils.pair_values_torch(a, b, mode, paired=False, exact=True).abs().sum() == 0  # the device path
        assert iou_utils.pair_values_torch(a.expand(3, 7), b, mode, paired=True, exact=True).abs().sum() == 0
    assert iou_utils.boxes_iou_bev(a, b).abs().sum() == 0 and iou_utils.boxes_iou3d_gpu(a, b).abs().sum() == 0
    assert iou_utils.paired_boxes_iou3d_gpu(a.expand(3, 7).contiguous(), b).abs().sum() == 0
    keep, _ = iou_utils.nms_gpu(torch.cat([b, a]), torch.tensor([0.9, 0.8, 0.7, 0.1]), 0.1)
    assert keep.tolist() == [0, 1, 2, 3]


def test_nms_heading_plus_minus_pi_is_one_box():
    boxes = torch.tensor([[5.0, 5.0, 0.0, 3.9, 1.6, 1.5, math.pi], [5.0, 5.0, 0.0, 3.9, 1.6, 1.5, -math.pi],
                          [5.0, 5.0, 0.0, 3.9, 1.6, 1.5, 0.0], [5.0, 5.0, 0.0, 3.9, 1.6, 1.5, math.pi / 2]])
    scores = torch.tensor([0.5, 0.9, 0.7, 0.8])
    keep, _ = iou_utils.nms_gpu(boxes, scores, 0.9)
    assert keep.tolist() == [1, 3]  # +-pi and 0 describe the same rectangle; pi/2 overlaps by 1.6^2 only
    order = torch.sort(scores, descending=True, stable=True).indices
    assert order[iou_utils.rotated_nms_keep_device(boxes[order], 0.9, exact=True)].tolist() == [1, 3]


@pytest.mark.parametrize("seed", [0, 1])
def test_two_threads_give_identical_results(seed, torch_threads):
    rng = np.random.default_rng(seed)
    a = torch.from_numpy(random_boxes(rng, 60)).float()
    b = torch.from_numpy(random_boxes(rng, 50)).float()
    boxes = torch.from_numpy(clustered_boxes(rng, 8, 16)).float()
    scores = torch.from_numpy(rng.uniform(0, 1, len(boxes))).float()

    def run():
        return [iou_utils.boxes_iou_bev(a, b), iou_utils.boxes_iou3d_gpu(a, b),
                iou_utils.pair_values_torch(a, b, IOU_3D, paired=False, exact=True),
                iou_utils.nms_gpu(boxes, scores, 0.5)[0], iou_utils.nms_normal_gpu(boxes, scores, 0.5)[0]]

    single = run()
    with torch_threads(2):
        runs = [run(), run()]
    for x, y, z in zip(single, *runs):
        assert torch.equal(x, y) and torch.equal(y, z)


def test_iou3d_and_aligned_variants():
    rng = np.random.default_rng(5)
    boxes_a, boxes_b = random_boxes(rng, 20), random_boxes(rng, 20)
    a, b = torch.from_numpy(boxes_a).float(), torch.from_numpy(boxes_b).float()
    iou3d = iou_utils.boxes_iou3d_gpu(a, b)
    bev = shapely_intersection(a.double().numpy(), b.double().numpy())
    za, zb = boxes_a[:, 2:3], boxes_b[:, 2:3].T
    ha, hb = boxes_a[:, 5:6], boxes_b[:, 5:6].T
    overlap_h = np.clip(np.minimum(za + ha / 2, zb + hb / 2) - np.maximum(za - ha / 2, zb - hb / 2), 0, None)
    vol_a = np.prod(boxes_a[:, 3:6], axis=1)[:, None]
    vol_b = np.prod(boxes_b[:, 3:6], axis=1)[None, :]
    ref = bev * overlap_h / np.maximum(vol_a + vol_b - bev * overlap_h, 1e-6)
    np.testing.assert_allclose(iou3d.numpy(), ref, atol=1e-5)
    aligned = iou_utils.boxes_aligned_iou3d_gpu(a, b)
    paired = iou_utils.paired_boxes_iou3d_gpu(a, b)
    assert aligned.shape == (20, 1) and paired.shape == (20,)
    np.testing.assert_allclose(paired.numpy(), np.diag(iou3d.numpy()), atol=1e-6)
    np.testing.assert_allclose(aligned[:, 0].numpy(), paired.numpy(), atol=0)
    bev_iou = iou_utils.boxes_iou_bev(a, b)
    np.testing.assert_allclose(bev_iou.numpy(), shapely_iou_bev(a.double().numpy(), b.double().numpy()), atol=1e-5)
    np.testing.assert_allclose(iou_utils.boxes_iou3d_gpu(a, a).diagonal().numpy(), 1.0, atol=1e-5)
    for mode, fn in ((IOU_BEV, iou_utils.boxes_iou_bev), (IOU_3D, iou_utils.boxes_iou3d_gpu)):
        device = iou_utils.pair_values_torch(a, b, mode, paired=False, exact=True)  # the CUDA path, run on CPU
        np.testing.assert_allclose(device.numpy(), fn(a, b).numpy(), atol=5e-5)
    device_paired = iou_utils.pair_values_torch(a, b, IOU_3D, paired=True, exact=True)
    np.testing.assert_allclose(device_paired.numpy(), paired.numpy(), atol=5e-5)


def test_bev_iou_cpu_keeps_numpy_and_extra_columns():
    rng = np.random.default_rng(6)
    boxes = np.concatenate([random_boxes(rng, 8), rng.normal(size=(8, 2))], axis=1)  # (N, 9) like Waymo
    out = iou_utils.boxes_bev_iou_cpu(boxes, boxes)
    assert isinstance(out, np.ndarray) and out.shape == (8, 8)
    np.testing.assert_allclose(out, shapely_iou_bev(boxes.astype(np.float32).astype(np.float64),
                                                    boxes.astype(np.float32).astype(np.float64)), atol=1e-5)


def test_empty_inputs():
    empty, one = np.zeros((0, 7)), np.array([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    assert iou_utils.boxes_bev_intersection(empty, one).shape == (0, 1)
    assert iou_utils.boxes_iou_bev(torch.zeros((2, 7)), torch.zeros((0, 7))).shape == (2, 0)
    assert rotated_geometry.intersection_matrix(torch.zeros((0, 5)), torch.zeros((3, 5))).shape == (0, 3)
    keep, extra = iou_utils.nms_gpu(torch.zeros((0, 7)), torch.zeros(0), 0.5)
    assert keep.numel() == 0 and extra is None
    keep, _ = iou_utils.nms_normal_gpu(torch.zeros((0, 7)), torch.zeros(0), 0.5)
    assert keep.numel() == 0


def test_bad_input_is_a_one_line_value_error():
    with pytest.raises(ValueError, match="boxes_a"):
        iou_utils.boxes_bev_intersection(np.zeros((3, 5)), np.zeros((2, 7)))
    with pytest.raises(ValueError, match="scores"):
        iou_utils.nms_gpu(torch.zeros((3, 7)), torch.zeros(4), 0.5)
    with pytest.raises(ValueError, match="same number of rows"):
        iou_utils.paired_boxes_iou3d_gpu(torch.zeros((3, 7)), torch.zeros((2, 7)))


def clustered_boxes(rng: np.random.Generator, clusters: int, per_cluster: int) -> np.ndarray:
    centres = rng.uniform([0, -40], [70, 40], (clusters, 2))
    boxes = np.zeros((clusters * per_cluster, 7))
    boxes[:, 0:2] = np.repeat(centres, per_cluster, axis=0) + rng.normal(0, 0.4, (clusters * per_cluster, 2))
    boxes[:, 3:6] = np.array([3.9, 1.6, 1.56]) * rng.uniform(0.85, 1.15, (clusters * per_cluster, 3))
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, clusters).repeat(per_cluster) + rng.normal(0, 0.2, len(boxes))
    return boxes


@pytest.mark.parametrize("seed,thresh", [(0, 0.1), (1, 0.5), (2, 0.7)])
def test_nms_matches_greedy_shapely_reference(seed, thresh):
    rng = np.random.default_rng(seed)
    boxes = clustered_boxes(rng, 6, 12)
    boxes = boxes.astype(np.float32).astype(np.float64)
    scores = rng.uniform(0, 1, len(boxes))
    boxes_t, scores_t = torch.from_numpy(boxes).float(), torch.from_numpy(scores).float()
    keep, extra = iou_utils.nms_gpu(boxes_t, scores_t, thresh)
    assert extra is None and keep.dtype == torch.long
    assert keep.tolist() == greedy_nms_reference(boxes, scores_t.double().numpy(), thresh)
    assert torch.all(scores_t[keep][:-1] >= scores_t[keep][1:])  # descending score order
    kept_iou = shapely_iou_bev(boxes[keep.numpy()], boxes[keep.numpy()])
    np.fill_diagonal(kept_iou, 0)
    assert kept_iou.max() <= thresh + 1e-6  # threshold honoured among kept boxes
    order = torch.sort(scores_t, descending=True, stable=True).indices
    device_keep = iou_utils.rotated_nms_keep_device(boxes_t[order], thresh, exact=True)
    assert order[device_keep].tolist() == keep.tolist()  # the CUDA path's algorithm agrees


def test_nms_pre_maxsize_and_suppression():
    rng = np.random.default_rng(7)
    boxes = torch.from_numpy(clustered_boxes(rng, 4, 10)).float()
    scores = torch.from_numpy(rng.uniform(0, 1, 40)).float()
    keep, _ = iou_utils.nms_gpu(boxes, scores, 0.3, pre_maxsize=10)
    top10 = torch.topk(scores, 10).indices  # descending scores
    local = greedy_nms_reference(boxes[top10].double().numpy(), scores[top10].double().numpy(), 0.3)
    assert keep.tolist() == top10[local].tolist()  # NMS over the 10 best only, indices into the input
    dup = torch.cat([boxes[:1], boxes[:1]])
    keep, _ = iou_utils.nms_gpu(dup, torch.tensor([0.2, 0.9]), 0.99)
    assert keep.tolist() == [1]  # IoU 1 > 0.99: the lower score is dropped
    keep, _ = iou_utils.nms_gpu(dup, torch.tensor([0.2, 0.9]), 1.0)
    assert keep.tolist() == [1, 0]  # nothing is suppressed when IoU is not > thresh


def test_nms_normal_is_axis_aligned():
    boxes = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],
                          [0.5, 0.0, 0.0, 4.0, 2.0, 1.5, 1.2],  # heading ignored: IoU = 7 / 9
                          [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    scores = torch.tensor([0.9, 0.8, 0.7])
    assert iou_utils.nms_normal_gpu(boxes, scores, 0.7)[0].tolist() == [0, 2]
    assert iou_utils.nms_normal_gpu(boxes, scores, 0.8)[0].tolist() == [0, 1, 2]
    rotated = iou_utils.nms_gpu(boxes, scores, 0.7)[0].tolist()
    assert rotated == [0, 1, 2]  # with the heading, box 1 overlaps much less


@requires_cuda
@pytest.mark.cuda
def test_cuda_matches_cpu():
    rng = np.random.default_rng(8)
    boxes_a, boxes_b = random_boxes(rng, 50), random_boxes(rng, 40)
    a, b = torch.from_numpy(boxes_a).float(), torch.from_numpy(boxes_b).float()
    for fn in (iou_utils.boxes_bev_intersection, iou_utils.boxes_iou_bev, iou_utils.boxes_iou3d_gpu):
        cpu, gpu = fn(a, b), fn(a.cuda(), b.cuda())
        assert gpu.is_cuda
        np.testing.assert_allclose(gpu.cpu().numpy(), cpu.numpy(), atol=5e-5)
    np.testing.assert_allclose(iou_utils.paired_boxes_iou3d_gpu(a.cuda(), a.cuda()).cpu().numpy(), 1.0, atol=1e-5)
    boxes = torch.from_numpy(clustered_boxes(rng, 8, 16)).float()
    scores = torch.rand(len(boxes), generator=torch.Generator().manual_seed(0))
    for fn in (iou_utils.nms_gpu, iou_utils.nms_normal_gpu):
        keep_cpu, _ = fn(boxes, scores, 0.5)
        keep_gpu, _ = fn(boxes.cuda(), scores.cuda(), 0.5)
        assert keep_gpu.is_cuda and keep_gpu.cpu().tolist() == keep_cpu.tolist()


def test_nms_with_mixed_box_sizes_matches_device_path():
    rng = np.random.default_rng(9)
    boxes = clustered_boxes(rng, 10, 8)
    giant = np.array([[35.0, 0.0, 0.0, 60.0, 70.0, 3.0, 0.2]])  # sets the grid cell: spans every cluster
    tiny = clustered_boxes(rng, 3, 5) * np.array([1, 1, 1, 0.1, 0.1, 1, 1])
    boxes_t = torch.from_numpy(np.concatenate([boxes, giant, tiny])).float()
    scores = torch.from_numpy(rng.uniform(0, 1, len(boxes_t))).float()
    for thresh in (0.0, 0.3):
        keep, _ = iou_utils.nms_gpu(boxes_t, scores, thresh)
        assert keep.tolist() == greedy_nms_reference(boxes_t.double().numpy(), scores.double().numpy(), thresh)


@pytest.mark.parametrize("exact", [True, False])
def test_nms_max_keep_is_the_full_keep_lists_prefix(exact):
    """max_keep stops the scan early: the same first rows as the full list, on the kernel and device paths."""
    iou_utils.use_exact_overlap(exact)
    rng = np.random.default_rng(11)
    boxes = torch.from_numpy(clustered_boxes(rng, 12, 10)).float()
    scores = torch.from_numpy(rng.uniform(0, 1, len(boxes))).float()
    order = torch.sort(scores, descending=True, stable=True).indices
    for fn, device_keep in ((iou_utils.nms_gpu, iou_utils.rotated_nms_keep_device),
                            (iou_utils.nms_normal_gpu, iou_utils._axis_aligned_nms_keep_device)):
        full, _ = fn(boxes, scores, 0.3)
        assert 5 < len(full) < len(boxes)
        for max_keep in (1, 5, len(full), len(full) + 3):
            keep, _ = fn(boxes, scores, 0.3, max_keep=max_keep)
            assert keep.tolist() == full[:max_keep].tolist()
            on_device = device_keep(boxes[order], 0.3, exact, max_keep)
            assert order[on_device].tolist() == full[:max_keep].tolist()
        assert fn(boxes, scores, 0.3, max_keep=0)[0].numel() == 0
