"""Point ops and rotated-box ops on KITTI-size inputs: our CPU backends against references in the same run.

    python benchmarks/bench_point_ops.py [--threads 2] [--repeats 7]
    python benchmarks/bench_point_ops.py --numba-factor   # what numba buys: its kernels vs the torch paths

`--numba-factor` times every numba-backed CPU op against the torch path the same API runs when numba is
missing (or PCDET_TRAIL_NO_NUMBA=1), on the same inputs, and prints the slowdown factors (process CPU time;
the figures quoted in README.md and `pcdet_trail/ops/_numba.py`).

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
from kitti_like import KITTI_RANGE, KITTI_VOXEL, kitti_like_points  # noqa: E402
from op_timing import Timing, timed  # noqa: E402

from pcdet_trail.ops import neighbors  # noqa: E402
from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils  # noqa: E402
from pcdet_trail.ops import voxel  # noqa: E402
from pcdet_trail.ops.iou3d_nms._cpu_kernels import IOU_3D, IOU_BEV  # noqa: E402
from pcdet_trail.ops.spconv import functional, rulebook  # noqa: E402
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
                                   repeats)  # what boxes_iou3d_gpu runs for CUDA tensors (OpenPCDet semantics)
    torch.testing.assert_close(iou3d_torch, iou3d, atol=1e-4, rtol=0)
    ours_bev, iou_bev = timed(lambda: iou3d_nms_utils.boxes_iou_bev(boxes_a, boxes_b, exact=True), repeats)
    a64, b64 = boxes_a.double().numpy(), boxes_b.double().numpy()
    ref_shapely, iou_shapely = timed(lambda: shapely_iou_matrix(a64, b64), repeats)
    print(f"rotated BEV IoU 500x500: max |ours - shapely| = {np.abs(iou_bev.double().numpy() - iou_shapely).max():.2e}"
          f"; {(iou_shapely > 0).mean() * 100:.1f}% of pairs overlap")
    rows = [row("rotated IoU3D 500x500", ours, "torch kernel overlap (device path)", ref_torch),
            row("rotated IoU BEV 500x500 exact", ours_bev, "shapely STRtree", ref_shapely)]

    boxes = torch.from_numpy(nms_boxes(rng)).float()
    scores = torch.from_numpy(rng.uniform(0, 1, len(boxes))).float()
    order = torch.sort(scores, descending=True, stable=True).indices
    ours, (keep, _) = timed(lambda: iou3d_nms_utils.nms_gpu(boxes, scores, 0.7), repeats)
    ref, keep_device = timed(lambda: iou3d_nms_utils.rotated_nms_keep_device(boxes[order], 0.7), repeats)
    assert keep.tolist() == order[keep_device].tolist()
    print(f"rotated NMS 4096 boxes: {len(keep)} kept at 0.7 (numba and device-path keep lists identical)")
    rows.append(row("rotated NMS 4096 boxes", ours, "torch IoU matrix + scan (device path)", ref))
    return rows


def numba_factor_rows(repeats: int) -> List[Dict]:
    """(op, numba ms, torch ms, factor) for every numba-backed CPU op; outputs asserted equal first."""
    rows = []

    def add(op: str, fast, slow, same=torch.equal):
        t_fast, out_fast = timed(fast, repeats)
        t_slow, out_slow = timed(slow, repeats)
        assert same(out_fast, out_slow), op
        rows.append(dict(op=op, numba_ms=t_fast.cpu_ms, torch_ms=t_slow.cpu_ms, factor=t_slow.cpu_ms / t_fast.cpu_ms))

    points = torch.from_numpy(kitti_like_points(20000, seed=0))
    frame = points[:, :3].contiguous()
    xyz = frame[:16384][None].contiguous()
    add("FPS 16384 -> 4096", lambda: pointnet2_utils.furthest_point_sample(xyz, 4096),
        lambda: sampling.fps_torch(xyz, 4096))
    centres = frame[pointnet2_utils.furthest_point_sample(frame[None], 2048)[0].long()]
    add("ball query 2048 x 20000 r=1 K=64", lambda: neighbors.ball_query_cpu(frame, centres, 1.0, 64)[0],
        lambda: neighbors.ball_query_torch(frame, centres, 1.0, 64)[0])
    gen = voxel.PointToVoxel(KITTI_VOXEL, KITTI_RANGE, 4, 16000, 5)
    vsize, lower = torch.tensor(gen.vsize), torch.tensor(gen.coors_range[:3])
    add("voxelization 20000 points (KITTI cfg)", lambda: gen(points)[1],
        lambda: voxel._voxelize_torch(points, vsize, lower, gen.grid_size, 16000, 5)[1])
    coords = gen(points)[1]
    indices = torch.cat([torch.zeros(coords.shape[0], 1, dtype=torch.int32), coords], dim=1)
    shape = gen.grid_size
    add("SubM rule book 3x3x3", lambda: rulebook.build_subm_rulebook(indices, shape, [3] * 3, [1] * 3, "numba").in_rows,
        lambda: rulebook.build_subm_rulebook(indices, shape, [3] * 3, [1] * 3, "torch").in_rows)
    add("SparseConv rule book 3x3x3 s2",
        lambda: rulebook.build_conv_rulebook(indices, shape, [3] * 3, [2] * 3, [1] * 3, [1] * 3, "numba").out_rows,
        lambda: rulebook.build_conv_rulebook(indices, shape, [3] * 3, [2] * 3, [1] * 3, [1] * 3, "torch").out_rows)
    book = rulebook.build_subm_rulebook(indices, shape, [3] * 3, [1] * 3)
    feats, weight = torch.randn(indices.shape[0], 16), torch.randn(16, 3, 3, 3, 16)
    add("SubM conv 16 -> 16 forward", lambda: functional.sparse_conv_features(feats, weight, book, backend="numba"),
        lambda: functional.sparse_conv_features(feats, weight, book, backend="torch"),
        same=lambda x, y: torch.allclose(x, y, atol=1e-4))
    rng = np.random.default_rng(0)
    objects = np.stack([rng.uniform(0, 70, 25), rng.uniform(-40, 40, 25), rng.uniform(-np.pi, np.pi, 25)], 1)
    boxes_a = torch.from_numpy(iou_boxes(rng, 500, objects)).float()
    boxes_b = torch.from_numpy(iou_boxes(rng, 500, objects)).float()
    add("rotated IoU BEV 500x500 (OpenPCDet semantics)", lambda: iou3d_nms_utils.boxes_iou_bev(boxes_a, boxes_b),
        lambda: iou3d_nms_utils.pair_values_torch(boxes_a, boxes_b, IOU_BEV, paired=False))
    boxes = torch.from_numpy(nms_boxes(rng)).float()
    scores = torch.from_numpy(rng.uniform(0, 1, len(boxes))).float()
    order = torch.sort(scores, descending=True, stable=True).indices
    add("rotated NMS 4096 boxes", lambda: iou3d_nms_utils.nms_gpu(boxes, scores, 0.7)[0],
        lambda: order[iou3d_nms_utils.rotated_nms_keep_device(boxes[order], 0.7)])
    return rows


def format_factor_table(rows: List[Dict], threads: int) -> str:
    lines = [f"numba kernels vs the torch paths on the CPU ({threads} threads, process CPU time, median)",
             f"{'op':48s} {'numba ms':>10s} {'torch ms':>10s} {'factor':>8s}"]
    lines += [f"{r['op']:48s} {r['numba_ms']:10.1f} {r['torch_ms']:10.1f} {r['factor']:7.1f}x" for r in rows]
    return "\n".join(lines)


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
    parser.add_argument("--numba-factor", action="store_true", help="numba kernels vs the torch paths on the CPU")
    args = parser.parse_args()
    if args.numba_factor:
        torch.set_num_threads(args.threads)
        with torch.no_grad():
            print(format_factor_table(numba_factor_rows(args.repeats), args.threads))
        return
    from bench_ops import format_table
    print(format_table(run(args.threads, args.repeats), args.threads))


if __name__ == "__main__":
    main()
