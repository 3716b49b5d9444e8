"""TraIL descriptors for the two views of one pre-training step: ours against a per-proposal scipy reference.

    python benchmarks/bench_trail_descriptor.py [--threads 2] [--repeats 15] [--proposals 2048]

Input: a synthetic 20 000-point KITTI-like frame (benchmarks/kitti_like.py); 2048 FPS centres; view 2 is the
frame rotated about z by 0.7 rad and scaled by 1.1; in each view a ball query (r = 1 m, K = 16, the
pointnet2 semantics: first 16 hits in index order, padded with the first) gathers the proposals, so the
descriptor sees ball-query padding duplicates as in pre-training. One timed call computes both views
(2 x 2048 proposals x 16 points) with `trail_descriptor` (lexsorted rows; R-TraIL rows use
`ring_index` over each view's frame, 64 beams).

Rows: ours (the public API: numba kernel on CPU tensors, GIL released, proposals split over the torch
threads), the pure-torch path that CUDA tensors run (timed on CPU tensors), and the reference: a
straightforward per-proposal numpy/scipy loop (np.unique for the padding, scipy cdist, np.sort, np.lexsort)
measured in the same run. Their outputs are asserted equal (ours vs torch path: bit-exact; vs the
reference: 1e-5) before the table is printed. Medians after a warm-up (which compiles the numba kernel);
"ours min" is the fastest call, and "ours CPU" the process CPU time (all threads), the steadier figures
when other jobs share the cores; the verdict is given on the median wall time and on the CPU time.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
import torch
from scipy.spatial.distance import cdist

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from kitti_like import kitti_like_points  # noqa: E402
from op_timing import timed  # noqa: E402

from pcdet_trail.ops import neighbors  # noqa: E402
from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_utils  # noqa: E402
from pcdet_trail.trail.descriptor import ring_index, trail_descriptor  # noqa: E402

GOAL_MS = 10.0  # issue #12: both views of 2048 proposals x 16 points on 2 CPU threads


def make_views(num_proposals: int, nsample: int = 16, radius: float = 1.0):
    """(points (2N, K, 3) float32, mask (2N, K), rings (2N, K)) for the two views, view-major."""
    frame = torch.from_numpy(kitti_like_points(20000, seed=0)[:, :3]).contiguous()
    centre_idx = pointnet2_utils.furthest_point_sample(frame[None], num_proposals)[0].long()
    angle, scale = 0.7, 1.1
    rot = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                        [0.0, 0.0, 1.0]])
    views = [frame, (frame @ rot.T * scale).contiguous()]
    points, masks, rings = [], [], []
    for cloud in views:
        idx, count = neighbors.ball_query(cloud, cloud[centre_idx], radius, nsample)
        points.append(cloud[idx])  # (N, K, 3), padded with the first hit
        masks.append((count > 0)[:, None].expand(-1, nsample))  # an empty ball is all invalid
        rings.append(ring_index(cloud, num_beams=64)[idx])
    return torch.cat(points), torch.cat(masks).contiguous(), torch.cat(rings)


def reference_trail(points: np.ndarray, mask: np.ndarray, k: int, rings: Optional[np.ndarray]) -> np.ndarray:
    """Per-proposal numpy/scipy TraIL with the same conventions (dedup, fill='last', lexsort, zero rows last)."""
    num, nsample = mask.shape
    out = np.zeros((num, nsample, k), dtype=np.float64)
    for n in range(num):  # the Python loop over proposals is what this reference costs
        pts = points[n][mask[n]].astype(np.float64)
        ring = rings[n][mask[n]] if rings is not None else None
        pts, first = np.unique(pts, axis=0, return_index=True)
        if ring is not None:
            ring = ring[first]
        if len(pts) == 0:
            continue
        dist = cdist(pts, pts)
        np.fill_diagonal(dist, np.inf)
        if ring is not None:
            dist[ring[:, None] != ring[None, :]] = np.inf
        rows = np.sort(dist, axis=1)[:, :k]
        if rows.shape[1] < k:
            rows = np.concatenate([rows, np.full((len(rows), k - rows.shape[1]), np.inf)], axis=1)
        found = np.isfinite(rows).sum(axis=1)
        last = np.where(found > 0, rows[np.arange(len(rows)), np.maximum(found - 1, 0)], 0.0)
        rows = np.where(np.isfinite(rows), rows, last[:, None])
        out[n, :len(rows)] = rows[np.lexsort(rows.T[::-1])]
    return out


def min_wall_ms(fn: Callable[[], object], repeats: int) -> float:
    """Fastest of `repeats` calls (ms): the least disturbed by other jobs on shared cores."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return min(times)


def run(threads: int = 2, repeats: int = 15, num_proposals: int = 2048) -> List[Dict]:
    torch.set_num_threads(threads)
    points, mask, rings = make_views(num_proposals)
    pts_np, mask_np, rings_np = points.numpy(), mask.numpy(), rings.numpy()
    results = []
    for k, ring in [(7, False), (7, True), (5, False), (10, False)]:
        ring_ids = rings if ring else None
        ours_t, ours = timed(lambda: trail_descriptor(points, mask, k=k, ring_ids=ring_ids), repeats)
        best = min_wall_ms(lambda: trail_descriptor(points, mask, k=k, ring_ids=ring_ids), repeats)
        torch_t, dev = timed(lambda: trail_descriptor(points, mask, k=k, ring_ids=ring_ids, backend="torch"),
                             max(3, repeats // 3))
        ref_t, ref = timed(lambda: reference_trail(pts_np, mask_np, k, rings_np if ring else None), 3, warmup=0)
        assert torch.equal(ours, dev), "numba and torch paths differ"
        err = float(np.abs(ours.numpy().astype(np.float64) - ref).max())
        assert err < 1e-5, f"ours vs reference: max |diff| {err}"
        results.append(dict(case=f"k={k}, R-TraIL {'on' if ring else 'off'}", ours=ours_t, best=best,
                            torch=torch_t, ref=ref_t, err=err))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--proposals", type=int, default=2048, help="proposals per view")
    args = parser.parse_args()
    rows = run(args.threads, args.repeats, args.proposals)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"TraIL, 2 views x {args.proposals} proposals x 16 points, {args.threads} torch threads, "
          f"torch {torch.__version__}, load average {load:.1f}\n")
    print("| case | ours ms | ours min ms | ours CPU ms | torch path ms | scipy per-proposal ms | ours / scipy "
          "| goal | wall | CPU | max abs diff vs scipy |")
    print("|---|---:|---:|---:|---:|---:|---:|---|---|---|---:|")
    for r in rows:
        wall = "pass" if r["ours"].wall_ms <= GOAL_MS else "FAIL"
        cpu = "pass" if r["ours"].cpu_ms <= GOAL_MS else "FAIL"
        print(f"| {r['case']} | {r['ours'].wall_ms:.2f} | {r['best']:.2f} | {r['ours'].cpu_ms:.2f} | "
              f"{r['torch'].wall_ms:.1f} | {r['ref'].wall_ms:.1f} | {r['ours'].wall_ms / r['ref'].wall_ms:.4f}x | "
              f"<= {GOAL_MS:.0f} ms | {wall} | {cpu} | {r['err']:.1e} |")

if __name__ == "__main__":
    main()
