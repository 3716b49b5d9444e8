"""The default overlap semantics of `iou3d_nms_utils`: OpenPCDet's kernels (float32, 1 cm corner margin).

Checked against hand-made cases where the margin decides, against mmcv's published `iou3d` test values
(mmcv's nms3d / boxes_iou3d run OpenPCDet's kernel on (x, y, z, dx, dy, dz, heading) boxes), and, when
OPENPCDET_ROOT points at an OpenPCDet checkout and a C++ compiler exists, against OpenPCDet's own
`iou3d_cpu.cpp` compiled at test time. Both code paths run: the numba CPU kernel and the torch path
that CUDA tensors (and CPUs without numba) run.
"""
import ctypes
import math
import os
import shutil
import subprocess

import numpy as np
import pytest
import torch

from pcdet_trail.ops import _numba
from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils as iou_utils
from pcdet_trail.ops.iou3d_nms._cpu_kernels import IOU_3D, IOU_BEV
from pcdet_trail.datasets.kitti.kitti_object_eval_python.rotate_iou import rotate_iou_cpu_eval

OPENPCDET_ROOT = os.environ.get("OPENPCDET_ROOT", "")
_CPU_SOURCE = os.path.join(OPENPCDET_ROOT, "pcdet", "ops", "iou3d_nms", "src", "iou3d_cpu.cpp")

# a (1 x 1 at the origin) and b (0.5 x 0.5) whose right edge lies `gap` beyond a's right edge x = 0.5
UNIT = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]


def poking_box(gap: float) -> list:
    return [0.25 + gap, 0.0, 0.0, 0.5, 0.5, 1.0, 0.0]


def exact_iou(gap: float) -> float:
    inter = (0.5 - gap) * 0.5
    return inter / (1.0 + 0.25 - inter)


def both_paths(fn_name: str, a: torch.Tensor, b: torch.Tensor) -> list:
    """[the public function's CPU result, the torch path's result] of IOU_BEV / IOU_3D."""
    mode = {"boxes_iou_bev": IOU_BEV, "boxes_iou3d_gpu": IOU_3D}[fn_name]
    return [getattr(iou_utils, fn_name)(a, b), iou_utils.pair_values_torch(a, b, mode, paired=False)]


def nms_both_paths(boxes: torch.Tensor, scores: torch.Tensor, thresh: float, rotated: bool = True) -> list:
    """[nms on the CPU, the device path's algorithm on CPU tensors], each as a list of input indices."""
    fn = iou_utils.nms_gpu if rotated else iou_utils.nms_normal_gpu
    device_keep = iou_utils.rotated_nms_keep_device if rotated else iou_utils._axis_aligned_nms_keep_device
    order = torch.sort(scores, descending=True, stable=True).indices
    return [fn(boxes, scores, thresh)[0].tolist(), order[device_keep(boxes[order], thresh)].tolist()]


def test_corner_half_a_centimetre_outside_counts_as_inside():
    a = torch.tensor([UNIT])
    b = torch.tensor([poking_box(0.005), poking_box(0.015), [1.005, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    # b0: corners 0.5 cm outside a -> the whole of b0 (0.25) counts: IoU 0.25 instead of 0.2469;
    # b1: 1.5 cm outside, beyond the margin -> the exact value; b2: a 0.5 cm gap -> 0.005 x 1 counted
    kernel = np.array([[0.25, exact_iou(0.015), 0.005 / (2.0 - 0.005)]])
    exact = np.array([[exact_iou(0.005), exact_iou(0.015), 0.0]])
    for got in both_paths("boxes_iou_bev", a, b):
        np.testing.assert_allclose(got.numpy(), kernel, atol=2e-6)
    np.testing.assert_allclose(iou_utils.boxes_iou_bev(a, b, exact=True).numpy(), exact, atol=2e-6)
    np.testing.assert_allclose(iou_utils.boxes_bev_iou_cpu(a.numpy(), b.numpy()), kernel, atol=2e-6)
    assert abs(kernel[0, 0] - exact[0, 0]) > 3e-3  # the margin really decides here


def test_margin_decides_nms():
    boxes = torch.tensor([UNIT, poking_box(0.005)])
    scores = torch.tensor([0.9, 0.8])
    assert nms_both_paths(boxes, scores, 0.248) == [[0], [0]]  # kernel IoU 0.25 > 0.248: suppressed
    assert iou_utils.nms_gpu(boxes, scores, 0.248, exact=True)[0].tolist() == [0, 1]  # exact IoU 0.2469
    iou_utils.use_exact_overlap(True)
    try:
        assert iou_utils.nms_gpu(boxes, scores, 0.248)[0].tolist() == [0, 1]  # the module-wide switch
    finally:
        iou_utils.use_exact_overlap(False)


def test_margin_in_3d_iou_and_paired_variants():
    a = torch.tensor([UNIT, UNIT])
    b = torch.tensor([poking_box(0.005), poking_box(0.015)])
    bev = np.array([0.25, (0.5 - 0.015) * 0.5])  # kernel overlap areas; heights coincide (1 m)
    expected = bev / (1.0 + 0.25 - bev)
    np.testing.assert_allclose(iou_utils.paired_boxes_iou3d_gpu(a, b).numpy(), expected, atol=2e-6)
    np.testing.assert_allclose(iou_utils.boxes_aligned_iou3d_gpu(a, b).numpy()[:, 0], expected, atol=2e-6)
    np.testing.assert_allclose(iou_utils.pair_values_torch(a, b, IOU_3D, paired=True).numpy(), expected, atol=2e-6)
    for got in both_paths("boxes_iou3d_gpu", a, b):
        np.testing.assert_allclose(got.numpy().diagonal(), expected, atol=2e-6)
    exact = np.array([exact_iou(0.005), exact_iou(0.015)])
    np.testing.assert_allclose(iou_utils.paired_boxes_iou3d_gpu(a, b, exact=True).numpy(), exact, atol=2e-6)


# mmcv's tests/test_ops/test_iou3d.py (boxes (x, y, z, dx, dy, dz, heading), OpenPCDet's kernel)
MMCV_BOXES_1 = [[1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.0], [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 0.0],
                [3.0, 3.0, 3.0, 3.0, 2.0, 2.0, 0.0]]
MMCV_BOXES_2 = [[1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.0], [1.0, 1.0, 1.0, 2.0, 2.0, 2.0, math.pi / 2],
                [1.0, 1.0, 1.0, 2.0, 2.0, 2.0, math.pi / 4]]
MMCV_NMS_BOXES = [[1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.0], [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 0.0],
                  [3.0, 3.0, 3.0, 3.0, 2.0, 2.0, 0.3], [3.0, 3.0, 3.0, 3.0, 2.0, 2.0, 0.0],
                  [3.0, 3.2, 3.2, 3.0, 2.0, 2.0, 0.3]]
MMCV_NMS_SCORES = [0.6, 0.9, 0.1, 0.2, 0.15]


def test_mmcv_overlap_and_iou3d_values():
    a, b = torch.tensor(MMCV_BOXES_1), torch.tensor(MMCV_BOXES_2)
    octagon = (8 + 8 * 2 ** 0.5) / (3 + 2 * 2 ** 0.5)
    np.testing.assert_allclose(iou_utils.kernel_overlap_values(a, b, paired=False).numpy(),
                               [[4.0, 4.0, octagon], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]], atol=1e-4)
    from pcdet_trail.ops.iou3d_nms import kernel_overlap
    np.testing.assert_allclose(kernel_overlap.overlap_matrix(a, b.repeat_interleave(555, 0)).numpy(),
                               np.repeat([[4.0, 4.0, octagon], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]], 555, 1), atol=1e-4)
    expected = [[1.0, 1.0, 1.0 / 2 ** 0.5], [1.0 / 15] * 3, [0.0] * 3]
    for got in both_paths("boxes_iou3d_gpu", a, b):
        np.testing.assert_allclose(got.numpy(), expected, atol=1e-4)


def mmcv_random_case():
    np.random.seed(42)
    boxes = torch.from_numpy(np.random.rand(555, 7).astype(np.float32))
    scores = torch.from_numpy(np.random.rand(555).astype(np.float32))
    return boxes, scores


def test_mmcv_nms3d_values():
    boxes, scores = torch.tensor(MMCV_NMS_BOXES), torch.tensor(MMCV_NMS_SCORES)
    assert nms_both_paths(boxes, scores, 0.3) == [[1, 0, 3], [1, 0, 3]]
    assert nms_both_paths(boxes, scores, 0.3, rotated=False) == [[1, 0, 3], [1, 0, 3]]
    boxes, scores = mmcv_random_case()
    cpu, device = nms_both_paths(boxes, scores, 0.3)
    assert len(cpu) == 176 and device == cpu  # mmcv expects 176; exact clipping keeps 179
    assert len(iou_utils.nms_gpu(boxes, scores, 0.3, exact=True)[0]) == 179
    cpu, device = nms_both_paths(boxes, scores, 0.3, rotated=False)
    assert len(cpu) == 148 and device == cpu  # mmcv's nms3d_normal expects 148


@pytest.mark.parametrize("thresh", [-0.1, 0.0, 0.1, 0.5, 0.7])
def test_nms_paths_match_a_full_iou_matrix_scan(thresh):
    rng = np.random.default_rng(5)
    centres = rng.uniform([0, -30], [60, 30], (10, 2))
    boxes = np.zeros((120, 7), dtype=np.float32)
    boxes[:, 0:2] = np.repeat(centres, 12, axis=0) + rng.normal(0, 0.3, (120, 2))
    boxes[:, 3:6] = np.array([3.9, 1.6, 1.56]) * rng.uniform(0.85, 1.15, (120, 3))
    boxes[:60, 3:5] *= 0.2  # pedestrian-size half
    boxes[:, 6] = rng.normal(0, 0.3, 120) + np.repeat(rng.uniform(-math.pi, math.pi, 10), 12)
    t, scores = torch.from_numpy(boxes), torch.from_numpy(rng.uniform(0, 1, 120).astype(np.float32))
    order = torch.sort(scores, descending=True, stable=True).indices
    full = iou_utils.pair_values_torch(t[order], t[order], IOU_BEV, paired=False).numpy()  # every pair clipped
    expected = order[greedy_keep(full, thresh)].tolist()
    assert nms_both_paths(t, scores, thresh) == [expected, expected]
    assert 1 <= len(expected) < 120


def test_numba_and_torch_paths_are_bitwise_equal_on_mixed_boxes():
    rng = np.random.default_rng(3)
    boxes = np.zeros((120, 7), dtype=np.float32)
    boxes[:, 0:2] = rng.uniform(-1.5, 1.5, (120, 2)) + np.array([45.0, -20.0])  # KITTI-range coordinates
    boxes[:, 3:6] = rng.uniform(0.4, 4.5, (120, 3))
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, 120)
    boxes[:8, 6] = 0.0  # axis-aligned pairs: collinear edges and corners on edges
    t = torch.from_numpy(boxes)
    cpu, device = both_paths("boxes_iou_bev", t, t)
    assert (cpu > 0).float().mean() > 0.3
    if _numba.AVAILABLE:
        assert torch.equal(cpu, device)
    np.testing.assert_allclose(np.diag(cpu.numpy()), 1.0, atol=5e-5)  # float32 corners at 45 m
    cpu3, device3 = both_paths("boxes_iou3d_gpu", t, t)
    assert torch.equal(cpu3, device3) or not _numba.AVAILABLE


def test_kitti_evaluator_rotate_iou_stays_exact():
    """The evaluator's rotate_iou (camera [x, z, l, w, ry]) keeps exact clipping, like OpenPCDet's own."""
    boxes = np.array([[0.0, 0.0, 1.0, 1.0, 0.0]])
    query = np.array([[0.255, 0.0, 0.5, 0.5, 0.0], [0.3, 0.1, 0.5, 0.5, 0.4]])
    got = rotate_iou_cpu_eval(boxes, query, criterion=-1)
    assert abs(got[0, 0] - exact_iou(0.005)) < 1e-12  # not OpenPCDet's NMS kernel value 0.25
    lidar = np.array([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    others = np.array([[0.255, 0.0, 0.0, 0.5, 0.5, 1.0, 0.0], [0.3, 0.1, 0.0, 0.5, 0.5, 1.0, -0.4]])
    np.testing.assert_allclose(got, iou_utils.boxes_iou_bev(lidar, others, exact=True), atol=1e-12)


# ---------------------------------------------------------------------------------------------- oracle
_STUB_PRELUDE = """
// Just enough of at::Tensor and CUDA's macros to compile iou3d_cpu.cpp on its own (test oracle).
#include <cassert>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#define __device__
namespace at {
struct DeviceInfo { bool is_cuda() const { return false; } };
struct Tensor {
  float *values; long rows;
  bool is_contiguous() const { return true; }
  DeviceInfo type() const { return DeviceInfo(); }
  long size(int) const { return rows; }
  template <typename T> T *data() const { return reinterpret_cast<T *>(values); }
};
}
"""
_STUB_ENTRY = """
#include "iou3d_cpu.cpp"
extern "C" int oracle_iou_bev(float *a, long n, float *b, long m, float *out) {
  at::Tensor ta{a, n}, tb{b, m}, to{out, n};
  return boxes_iou_bev_cpu(ta, tb, to);
}
"""


@pytest.fixture(scope="module")
def openpcdet_iou_bev(tmp_path_factory):
    """OpenPCDet's boxes_iou_bev_cpu, compiled from its source with stub torch/CUDA headers."""
    compiler = shutil.which("g++") or shutil.which("c++")
    if not (OPENPCDET_ROOT and os.path.isfile(_CPU_SOURCE)):
        pytest.skip("set OPENPCDET_ROOT to an OpenPCDet checkout to compare with its iou3d_cpu.cpp")
    if compiler is None:
        pytest.skip("no C++ compiler to build OpenPCDet's iou3d_cpu.cpp oracle")
    work = tmp_path_factory.mktemp("iou3d_oracle")
    for header in ("cuda.h", "cuda_runtime_api.h", "torch/serialize/tensor.h", "torch/extension.h"):
        (work / "stub" / header).parent.mkdir(parents=True, exist_ok=True)
        (work / "stub" / header).write_text("")
    (work / "prelude.h").write_text(_STUB_PRELUDE)
    (work / "entry.cpp").write_text(_STUB_ENTRY)
    library = work / "oracle.so"
    subprocess.run([compiler, "-O2", "-shared", "-fPIC", "-include", str(work / "prelude.h"), "-I", str(work / "stub"),
                    "-I", os.path.dirname(_CPU_SOURCE), str(work / "entry.cpp"), "-o", str(library)],
                   check=True, capture_output=True)
    lib = ctypes.CDLL(str(library))

    def iou_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = np.ascontiguousarray(a, np.float32), np.ascontiguousarray(b, np.float32)
        out = np.zeros((a.shape[0], b.shape[0]), np.float32)
        ptr = lambda x: x.ctypes.data_as(ctypes.POINTER(ctypes.c_float))  # noqa: E731
        lib.oracle_iou_bev(ptr(a), a.shape[0], ptr(b), b.shape[0], ptr(out))
        return out
    return iou_bev


def greedy_keep(iou_sorted: np.ndarray, thresh: float) -> list:
    removed, keep = np.zeros(iou_sorted.shape[0], dtype=bool), []
    for i in range(iou_sorted.shape[0]):
        if not removed[i]:
            keep.append(i)
            removed[i + 1:] |= iou_sorted[i, i + 1:] > np.float32(thresh)
    return keep


def test_matches_openpcdet_cpu_kernel(openpcdet_iou_bev):
    hand = np.array([UNIT, poking_box(0.005), poking_box(0.015), [1.005, 0, 0, 1, 1, 1, 0]], np.float32)
    np.testing.assert_allclose(iou_utils.boxes_iou_bev(torch.from_numpy(hand), torch.from_numpy(hand)).numpy(),
                               openpcdet_iou_bev(hand, hand), atol=1e-6)
    rng = np.random.default_rng(11)
    for centre, low, high in (((40.0, -20.0), 0.3, 4.0), ((0.0, 0.0), 0.4, 1.0)):  # mixed, pedestrian-size
        boxes = np.zeros((150, 7), np.float32)
        boxes[:, 0:2] = rng.uniform(-1.5, 1.5, (150, 2)) + np.array(centre)
        boxes[:, 3:6] = rng.uniform(low, high, (150, 3))
        boxes[:, 6] = rng.uniform(-math.pi, math.pi, 150)
        ref = openpcdet_iou_bev(boxes, boxes)
        t = torch.from_numpy(boxes)
        for got in both_paths("boxes_iou_bev", t, t):
            np.testing.assert_allclose(got.numpy(), ref, atol=2e-5)  # float32 cos/sin rounding only
        assert np.abs(iou_utils.boxes_iou_bev(t, t, exact=True).numpy() - ref).max() > 2e-3
    boxes, scores = mmcv_random_case()
    order = torch.sort(scores, descending=True, stable=True).indices
    ref_keep = order[greedy_keep(openpcdet_iou_bev(boxes[order].numpy(), boxes[order].numpy()), 0.3)].tolist()
    assert len(ref_keep) == 176 and iou_utils.nms_gpu(boxes, scores, 0.3)[0].tolist() == ref_keep


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU; the CPU torch path is tested above")
@pytest.mark.cuda
def test_cuda_equals_cpu_kernel_semantics():
    boxes, scores = mmcv_random_case()
    np.testing.assert_allclose(iou_utils.boxes_iou_bev(boxes.cuda(), boxes.cuda()).cpu().numpy(),
                               iou_utils.boxes_iou_bev(boxes, boxes).numpy(), atol=1e-6)
    assert iou_utils.nms_gpu(boxes.cuda(), scores.cuda(), 0.3)[0].cpu().tolist() == \
        iou_utils.nms_gpu(boxes, scores, 0.3)[0].tolist()
