"""Sparse conv + voxelization speed on a KITTI-size frame, against spconv 2.3.8 (CPU) in the same run.

Input: a synthetic KITTI-like frame (20 000 points, `kitti_like.py`) voxelized with the KITTI cfg
(0.05 x 0.05 x 0.1 m, 16 000 voxels max, grid 1408 x 1600 x 41). Forward passes under no_grad unless
the row says fwd+bwd. spconv's CPU build is timed at the same thread count (its results race at 2
threads, its speed is what it is).

    python benchmarks/bench_sparse_ops.py --threads 2
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Callable, Dict, List, Optional

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from kitti_like import KITTI_RANGE, KITTI_VOXEL, kitti_like_points  # noqa: E402
from op_timing import Timing, timed_or_none  # noqa: E402

import pcdet_trail.ops.spconv as ours  # noqa: E402
from pcdet_trail.ops.voxel import PointToVoxel  # noqa: E402

try:
    import spconv.pytorch as ref
    from spconv.pytorch.utils import PointToVoxel as RefPointToVoxel
except ImportError:  # the table then shows no reference time
    ref = RefPointToVoxel = None

SPATIAL_SHAPE = [41, 1600, 1408]  # OpenPCDet's grid_size[::-1] + [1, 0, 0]


def kitti_voxels(seed: int = 0):
    points = torch.from_numpy(kitti_like_points(20000, seed))
    voxels, coords, num = PointToVoxel(KITTI_VOXEL, KITTI_RANGE, 4, 16000, 5)(points)
    indices = torch.cat([torch.zeros(coords.shape[0], 1, dtype=torch.int32), coords], dim=1)  # (V, 4)
    mean = voxels.sum(1) / num.clamp(min=1)[:, None].float()  # MeanVFE, (V, 4)
    return points, mean, indices


def backbone8x(lib, c_in: int = 4) -> nn.Module:
    """VoxelBackBone8x's layer stack (OpenPCDet), built from `lib` (ours or spconv.pytorch)."""
    def block(ci, co, kind, key, stride=1, padding=0, kernel=3):
        conv = (lib.SubMConv3d(ci, co, kernel, bias=False, indice_key=key) if kind == "subm" else
                lib.SparseConv3d(ci, co, kernel, stride=stride, padding=padding, bias=False, indice_key=key))
        return lib.SparseSequential(conv, nn.BatchNorm1d(co, eps=1e-3, momentum=0.01), nn.ReLU())
    return lib.SparseSequential(
        block(c_in, 16, "subm", "subm1"), block(16, 16, "subm", "subm1"),
        block(16, 32, "spconv", "spconv2", 2, 1), block(32, 32, "subm", "subm2"), block(32, 32, "subm", "subm2"),
        block(32, 64, "spconv", "spconv3", 2, 1), block(64, 64, "subm", "subm3"), block(64, 64, "subm", "subm3"),
        block(64, 64, "spconv", "spconv4", 2, (0, 1, 1)), block(64, 64, "subm", "subm4"),
        block(64, 64, "subm", "subm4"), block(64, 128, "spconv", "spconv_down2", (2, 1, 1), 0, (3, 1, 1))).eval()


def _conv_cases(lib, features16: torch.Tensor, indices: torch.Tensor, grad: bool) -> Dict[str, Callable]:
    torch.manual_seed(0)
    x = lib.SparseConvTensor(features16, indices, SPATIAL_SHAPE, 1)
    subm = lib.SubMConv3d(16, 16, 3, bias=False)
    subm_a = lib.SubMConv3d(16, 16, 3, bias=False, indice_key="subm1")
    subm_b = lib.SubMConv3d(16, 16, 3, bias=False, indice_key="subm1")
    down = lib.SparseConv3d(16, 32, 3, 2, 1, bias=False)
    with torch.no_grad():
        cached = subm_a(x)  # holds the "subm1" rule book

    def fwd_bwd():
        xg = cached.replace_feature(cached.features.detach().requires_grad_())
        subm_b(xg).features.sum().backward()

    cases = {"subm_built": lambda: subm(x), "subm_cached": lambda: subm_b(cached), "spconv_s2": lambda: down(x)}
    if grad:
        cases["subm_fwd_bwd"] = fwd_bwd
    return cases


ROWS = [  # key, label, reference label, issue target (max ours / spconv), None: no target
    ("voxel", "PointToVoxel 20k pts -> 16k voxels", "spconv PointToVoxel", 2.0),
    ("subm_built", "SubMConv3d 16->16, rule book built", "spconv SubMConv3d", 1.0),
    ("subm_cached", "SubMConv3d 16->16, rule book reused (indice_key)", "spconv SubMConv3d reused", 1.5),
    ("spconv_s2", "SparseConv3d 16->32 k3 s2 p1, rule book built", "spconv SparseConv3d", 1.0),
    ("subm_fwd_bwd", "SubMConv3d 16->16 fwd+bwd, reused", "spconv SubMConv3d fwd+bwd", None),
    ("backbone", "VoxelBackBone8x forward (12 layers)", "spconv VoxelBackBone8x", None),
]


def _time_library(lib, point_cls, points, mean, indices, features16, grad: bool) -> Dict[str, Optional[Timing]]:
    repeats = 15
    generator = point_cls(KITTI_VOXEL, KITTI_RANGE, 4, 16000, 5)  # built once, as OpenPCDet's data processor
    times = {"voxel": timed_or_none(lambda: generator(points), repeats, warmup=2)}
    cases = _conv_cases(lib, features16, indices, grad=grad)
    for key, fn in cases.items():
        if key == "subm_fwd_bwd":
            times[key] = timed_or_none(fn, repeats, warmup=2)
        else:  # forward only
            with torch.no_grad():
                times[key] = timed_or_none(fn, repeats, warmup=2)
    net = backbone8x(lib)
    x = lib.SparseConvTensor(mean, indices, SPATIAL_SHAPE, 1)
    with torch.no_grad():
        times["backbone"] = timed_or_none(lambda: net(x), 3, warmup=1, budget_s=2.0)
    return times


def run(threads: int = 2) -> List[Dict]:
    """Rows {op, ours_ms, ref_name, ref_ms, ours_cpu_ms, ref_cpu_ms, target_ratio} (ref_ms None without spconv)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        points, mean, indices = kitti_voxels()
        features16 = torch.randn(indices.shape[0], 16, generator=torch.Generator().manual_seed(0))
        mine = _time_library(ours, PointToVoxel, points, mean, indices, features16, grad=True)
        # spconv's CPU build has no backward without a CUDA build of torch: not attempted then
        theirs = (_time_library(ref, RefPointToVoxel, points, mean, indices, features16, torch.cuda.is_available())
                  if ref else {})
    finally:
        torch.set_num_threads(previous)
    rows = []
    for key, label, ref_label, target in ROWS:
        if ref is None:
            ref_label += " (not installed)"
        elif theirs.get(key) is None:
            ref_label += " (needs a CUDA build of torch)" if key == "subm_fwd_bwd" else " (failed)"
        ref_time = theirs.get(key)
        rows.append({"op": label, "ours_ms": mine[key].wall_ms, "ours_cpu_ms": mine[key].cpu_ms,
                     "ref_name": ref_label, "ref_ms": ref_time.wall_ms if ref_time else None,
                     "ref_cpu_ms": ref_time.cpu_ms if ref_time else None, "target_ratio": target})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    from bench_ops import format_table
    print(format_table(run(args.threads), args.threads))


if __name__ == "__main__":
    main()
