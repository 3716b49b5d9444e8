"""Point ops and rotated-box ops on KITTI-size inputs: our CPU backends against references in the same run.

    python benchmarks/bench_point_ops.py [--threads 2] [--repeats 7]

`run(threads)` returns rows dict(op, ours_ms, ref_name, ref_ms) (aggregated by benchmarks/bench_ops.py),
plus ours_cpu_ms / ref_cpu_ms (the process CPU time, a steadier figure when other jobs share the cores)
and target_ms (the issue's budget for ours: FPS 100, ball query 15, rotated IoU 5, NMS 40 ms).
"ours" is what a CPU tensor runs through the public API (numba loops, grid search, cKDTree). References:
* "torch brute force (device path)": our own pure-torch implementation, the code CUDA tensors run,
  timed here on CPU tensors;
* "scipy cKDTree": query_ball_point + index sort, same first-K semantics, for the ball query;
* "shapely STRtree": float64 polygon clipping, for rotated IoU (its values are also the correctness
  oracle: the max abs IoU error is printed). Outputs of ours and the device path are asserted equal
  (FPS, ball query, kNN indices, NMS keep lists) or close (IoU, 1e-4) before the table is printed.
Inputs: a synthetic 20 000-point frame (benchmarks/kitti_like.py); ball-query centres from FPS; IoU on
500 vs 500 boxes around 25 shared objects; NMS on 64 clusters x 64 jittered car boxes (threshold 0.7).
Medians over `repeats` runs after one warm-up (which also compiles the numba kernels); a slow
reference stops repeating once its runs add up to 3 s.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from kitti_like import kitti_like_points  # noqa: E402
from op_timing import Timing, timed  # noqa: E402

from pcdet_trail.ops import neighbors  # noqa: E402
from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils  # noqa: E402
from pcdet_trail.ops.iou3d_nms._cpu_kernels import IOU_3D  # noqa: E402
from pcdet_trail.ops.pointnet2 import sampling  # noqa: E402
from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_utils  # noqa: E402

CAR = np.array([3.9, 1.6, 1.56])


def scipy_ball_query(points: np.ndarray, centres: np.ndarray, radius: float, nsample: int) -> np.ndarray:
    """Reference: cKDTree neighbours (superset radius), float32 re-test, index sort, first nsample."""
    from scipy.spatial import cKDTree

    hits = cKDTree(points.astype(np.float64)).query_ball_point(centres.astype(np.float64), radius * 1.0001)
    idx = np.zeros((len(centres), nsample), dtype=np.int64)
    r2 = np.float32(radius) * np.float32(radius)
    for m, cand in enumerate(hits):  # Python loop over centres: part of what this reference costs
        cand = np.sort(np.asarray(cand, dtype=np.int64))
        d = centres[m] - points[cand]
        cand = cand[d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2] < r2][:nsample]
        if len(cand):
            idx[m] = cand[0]
            idx[m, :len(cand)] = cand
    return idx


def iou_boxes(rng: np.random.Generator, num: int, objects: np.ndarray) -> np.ndarray:
    boxes = np.zeros((num, 7))
    pick = objects[rng.integers(0, len(objects), num)]
    boxes[:, 0:2] = pick[:, 0:2] + rng.normal(0, 1.5, (num, 2))
    boxes[:, 2] = -1.0 + rng.normal(0, 0.2, num)
    boxes[:, 3:6] = CAR * rng.uniform(0.8, 1.2, (num, 3))
    boxes[:, 6] = pick[:, 2] + rng.normal(0, 0.3, num)
    return boxes


def nms_boxes(rng: np.random.Generator) -> np.ndarray:
    centres = np.stack([rng.uniform(0, 70, 64), rng.uniform(-40, 40, 64), rng.uniform(-np.pi, np.pi, 64)], 1)
    boxes = np.zeros((64 * 64, 7))
    boxes[:, 0:2] = np.repeat(centres[:, :2], 64, 0) + rng.normal(0, 0.5, (4096, 2))
    boxes[:, 2] = -1.0
    boxes[:, 3:6] = CAR * rng.uniform(0.9, 1.1, (4096, 3))
    boxes[:, 6] = np.repeat(centres[:, 2], 64) + rng.normal(0, 0.15, 4096)
    return boxes


def shapely_iou_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU (N, M) with shapely 2 (STRtree candidate pairs, vectorised intersections)."""
    import shapely

    def polygons(boxes):
        local = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])[None] * boxes[:, None, 3:5]
        c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
        corners = np.stack([boxes[:, None, 0] + local[..., 0] * c - local[..., 1] * s,
                            boxes[:, None, 1] + local[..., 0] * s + local[..., 1] * c], -1)
        return shapely.polygons(corners)

    polys_a, polys_b = polygons(boxes_a), polygons(boxes_b)
    ib, ia = shapely.STRtree(polys_b).query(polys_a, predicate="intersects")
    out = np.zeros((len(boxes_a), len(boxes_b)))
    inter = shapely.area(shapely.intersection(polys_a[ib], polys_b[ia]))
    union = boxes_a[ib, 3] * boxes_a[ib, 4] + boxes_b[ia, 3] * boxes_b[ia, 4] - inter
    out[ib, ia] = inter / np.maximum(union, 1e-8)
    return out


# The budgets for our time on 2 threads, KITTI-size inputs (ms).
TARGET_MS = {"FPS": 100.0, "ball query": 15.0, "rotated IoU": 5.0, "rotated NMS": 40.0}


def row(op: str, ours: Timing, ref_name: str, ref: Timing) -> Dict:
    """The bench_ops.py contract (op, ours_ms, ref_name, ref_ms) plus the CPU times and the target."""
    target: Optional[float] = next((ms for name, ms in TARGET_MS.items() if op.startswith(name)), None)
    return dict(op=op, ours_ms=ours.wall_ms, ref_name=ref_name, ref_ms=ref.wall_ms,
                ours_cpu_ms=ours.cpu_ms, ref_cpu_ms=ref.cpu_ms, target_ms=target)


def bench_sampling_and_neighbours(repeats: int) -> List[Dict]:
    frame = torch.from_numpy(kitti_like_points(20000, seed=0)[:, :3]).contiguous()
    xyz = frame[:16384][None].contiguous()
    ours, ours_idx = timed(lambda: pointnet2_utils.furthest_point_sample(xyz, 4096), repeats)
    ref, ref_idx = timed(lambda: sampling.fps_torch(xyz, 4096), repeats)
    assert torch.equal(ours_idx, ref_idx)
    rows = [row("FPS 16384 -> 4096", ours, "torch loop (device path)", ref)]

    centres = frame[pointnet2_utils.furthest_point_sample(frame[None], 2048)[0].long()]
    ours, (idx, _) = timed(lambda: neighbors.ball_query(frame, centres, 1.0, 64), repeats)
    ref_torch, (idx_torch, _) = timed(lambda: neighbors.ball_query_torch(frame, centres, 1.0, 64), repeats)
    ref_scipy, idx_scipy = timed(lambda: scipy_ball_query(frame.numpy(), centres.numpy(), 1.0, 64), repeats)
    assert torch.equal(idx, idx_torch) and np.array_equal(idx.numpy(), idx_scipy)
    op = "ball query 2048 centres r=1 K=64"
    rows += [row(op, ours, "torch brute force (device path)", ref_torch),
             row(op, ours, "scipy cKDTree + sort", ref_scipy)]

    ours, (_, knn_idx) = timed(lambda: neighbors.knn(frame, centres, 8), repeats)
    ref, (_, knn_idx_torch) = timed(lambda: neighbors.knn_torch(frame, centres, 8), repeats)
    assert torch.equal(knn_idx, knn_idx_torch)
    rows.append(row("kNN k=8, 2048 in 20000", ours, "torch brute force (device path)", ref))
    return rows


def bench_boxes(repeats: int) -> List[Dict]:
    rng = np.random.default_rng(0)
    objects = np.stack([rng.uniform(0, 70, 25), rng.uniform(-40, 40, 25), rng.uniform(-np.pi, np.pi, 25)], 1)
    boxes_a = torch.from_numpy(iou_boxes(rng, 500, objects)).float()
    boxes_b = torch.from_numpy(iou_boxes(rng, 500, objects)).float()
    ours, iou3d = timed(lambda: iou3d_nms_utils.boxes_iou3d_gpu(boxes_a, boxes_b), repeats)
    ref_torch, iou3d_torch = timed(lambda: iou3d_nms_utils.pair_values_torch(boxes_a, boxes_b, IOU_3D, paired=False),
                                   repeats)  # what boxes_iou3d_gpu runs for CUDA tensors
    torch.testing.assert_close(iou3d_torch, iou3d, atol=1e-4, rtol=0)
    ours_bev, iou_bev = timed(lambda: iou3d_nms_utils.boxes_iou_bev(boxes_a, boxes_b), repeats)
    a64, b64 = boxes_a.double().numpy(), boxes_b.double().numpy()
    ref_shapely, iou_shapely = timed(lambda: shapely_iou_matrix(a64, b64), repeats)
    print(f"rotated BEV IoU 500x500: max |ours - shapely| = {np.abs(iou_bev.double().numpy() - iou_shapely).max():.2e}"
          f"; {(iou_shapely > 0).mean() * 100:.1f}% of pairs overlap")
    rows = [row("rotated IoU3D 500x500", ours, "torch clipping (device path)", ref_torch),
            row("rotated IoU BEV 500x500", ours_bev, "shapely STRtree", ref_shapely)]

    boxes = torch.from_numpy(nms_boxes(rng)).float()
    scores = torch.from_numpy(rng.uniform(0, 1, len(boxes))).float()
    order = torch.sort(scores, descending=True, stable=True).indices
    ours, (keep, _) = timed(lambda: iou3d_nms_utils.nms_gpu(boxes, scores, 0.7), repeats)
    ref, keep_device = timed(lambda: iou3d_nms_utils.rotated_nms_keep_device(boxes[order], 0.7), repeats)
    assert keep.tolist() == order[keep_device].tolist()
    print(f"rotated NMS 4096 boxes: {len(keep)} kept at 0.7 (numba and device-path keep lists identical)")
    rows.append(row("rotated NMS 4096 boxes", ours, "torch IoU matrix + scan (device path)", ref))
    return rows


def run(threads: int = 2, repeats: int = 7) -> List[Dict]:
    """Rows dict(op, ours_ms, ref_name, ref_ms), measured with `threads` torch threads."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            return bench_sampling_and_neighbours(repeats) + bench_boxes(repeats)
    finally:
        torch.set_num_threads(previous)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    from bench_ops import format_table
    print(format_table(run(args.threads, args.repeats), args.threads))


if __name__ == "__main__":
    main()
