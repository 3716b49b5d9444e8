"""Fixed inputs for every op that has a numba kernel, and their outputs as numpy arrays.

`test_no_numba.py` runs `compute_ops()` / `compute_kitti_eval()` here (numba kernels) and in a subprocess
where numba cannot be imported (the torch paths), then compares. Run as a script:
`python no_numba_cases.py OUT.npz ops|kitti_eval [--hide]`, where --hide installs an import hook that makes
`import numba` fail before anything else is imported.
"""
from __future__ import annotations

import importlib.abc
import math
import sys
from typing import Dict

import numpy as np


class NumbaBlocker(importlib.abc.MetaPathFinder):
    """A meta path finder under which `numba` (and its submodules) are not importable."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname == "numba" or fullname.startswith("numba."):
            raise ImportError(f"No module named {fullname!r} (hidden by the test)")
        return None


def _kitti_annos(rng: np.random.Generator):
    """Six camera-frame frames of cars and pedestrians with noisy detections (KITTI anno dicts)."""
    gt_annos, dt_annos = [], []
    for _ in range(6):
        num = 5
        names = np.array(["Car", "Car", "Car", "Pedestrian", "Pedestrian"])
        dims = np.where(names[:, None] == "Car", [4.0, 1.5, 1.6], [0.8, 1.7, 0.6]) * rng.uniform(0.9, 1.1, (num, 3))
        loc = np.stack([rng.uniform(-10, 10, num), np.full(num, 1.6), rng.uniform(8, 40, num)], axis=1)
        ry = rng.uniform(-math.pi, math.pi, num)
        x1 = rng.uniform(0, 1000, num)
        bbox = np.stack([x1, np.full(num, 150.0), x1 + 80, 150 + rng.uniform(30, 90, num)], axis=1)
        gt = dict(name=names, truncated=np.zeros(num), occluded=np.zeros(num), alpha=ry.copy(), bbox=bbox,
                  dimensions=dims, location=loc, rotation_y=ry)
        dt = {k: np.array(v, copy=True) for k, v in gt.items() if k not in ("truncated", "occluded")}
        dt["location"] = loc + rng.normal(0, 0.25, (num, 3))
        dt["rotation_y"] = ry + rng.normal(0, 0.1, num)
        dt["alpha"] = dt["rotation_y"].copy()
        dt["bbox"] = bbox + rng.normal(0, 4, (num, 4))
        dt["score"] = rng.uniform(0.1, 1.0, num)
        gt_annos.append(gt)
        dt_annos.append(dt)
    return gt_annos, dt_annos


def compute_ops() -> Dict[str, np.ndarray]:
    """Every numba-backed op of `pcdet_trail.ops` on fixed inputs; numpy outputs keyed by name."""
    import torch

    from pcdet_trail.ops import neighbors, spconv
    from pcdet_trail.ops.iou3d_nms import iou3d_nms_utils as iou
    from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_utils as batch_utils
    from pcdet_trail.ops.pointnet2.pointnet2_stack import pointnet2_utils as stack_utils
    from pcdet_trail.ops.voxel import PointToVoxel

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    out: Dict[str, np.ndarray] = {}
    points = torch.from_numpy(np.concatenate([rng.uniform([0, -20, -3], [40, 20, 1], (6000, 3)),
                                              rng.uniform(0, 1, (6000, 1))], axis=1).astype(np.float32))
    voxel_gen = PointToVoxel([0.4, 0.4, 0.5], [0, -20, -3, 40, 20, 1], 4, 3000, 5)
    for key, value in zip(("voxels", "coords", "counts", "point_voxel"), voxel_gen.generate_voxel_with_id(points)):
        out[f"voxel_{key}"] = value.numpy()

    torch.manual_seed(0)
    coords = torch.from_numpy(out["voxel_coords"]).int()
    indices = torch.cat([torch.zeros(len(coords), 1, dtype=torch.int32), coords], dim=1)
    features = torch.from_numpy(out["voxel_voxels"][:, 0, :]).requires_grad_(True)
    net = spconv.SparseSequential(spconv.SubMConv3d(4, 8, 3, indice_key="subm1"),
                                  spconv.SparseConv3d(8, 8, 3, stride=2, padding=1, indice_key="down1"),
                                  spconv.SubMConv3d(8, 8, 3, indice_key="subm2"),
                                  spconv.SparseInverseConv3d(8, 4, 3, indice_key="down1"))
    x = spconv.SparseConvTensor(features, indices, voxel_gen.grid_size, 1)
    y = net(x)
    y.features.square().sum().backward()
    out["conv_features"] = y.features.detach().numpy()
    out["conv_indices"] = y.indices.numpy()
    out["conv_grad_input"] = features.grad.numpy()
    out["conv_grad_weight"] = net[1].weight.grad.numpy()
    for key, book in sorted(x.indice_dict.items()):
        out[f"book_{key}_in"], out[f"book_{key}_out"] = book.in_rows.numpy(), book.out_rows.numpy()
        out[f"book_{key}_out_indices"] = book.out_indices.numpy()

    xyz = points[:4000, :3].contiguous()
    centres = xyz[::40].contiguous()
    out["ball_idx"], out["ball_count"] = (v.numpy() for v in neighbors.ball_query(xyz, centres, 1.5, 16))
    out["knn_d2"], out["knn_idx"] = (v.numpy() for v in neighbors.knn(xyz, centres, 8))
    out["fps_batch"] = batch_utils.furthest_point_sample(xyz.view(2, 2000, 3).contiguous(), 256).numpy()
    out["fps_stack"] = stack_utils.stack_farthest_point_sample(xyz, torch.tensor([1500, 2500]).int(), 128).numpy()
    out["ball_batch"] = batch_utils.ball_query(0.8, 8, xyz.view(2, 2000, 3).contiguous(),
                                               centres.view(2, 50, 3).contiguous()).numpy()
    from pcdet_trail.ops.pointnet2 import voxel_query
    table = torch.full((1, 8, 100, 100), -1, dtype=torch.int32)  # the voxels above as a (B, Z, Y, X) row table
    table[0, coords[:, 0].long(), coords[:, 1].long(), coords[:, 2].long()] = torch.arange(len(coords)).int()
    voxel_xyz = (coords[:, [2, 1, 0]].float() + 0.5) * torch.tensor([0.4, 0.4, 0.5]) + torch.tensor([0.0, -20, -3])
    query_coords = torch.cat([torch.zeros(len(centres), 1, dtype=torch.int32),
                              ((centres[:, [2, 1, 0]] - torch.tensor([-3.0, -20, 0])) /
                               torch.tensor([0.5, 0.4, 0.4])).floor().int()], dim=1)
    out["voxel_query"] = voxel_query.voxel_query((2, 3, 3), 1.0, 16, voxel_xyz, centres, query_coords, table).numpy()

    boxes = np.zeros((300, 7), dtype=np.float32)
    boxes[:, 0:2] = rng.uniform(-2, 2, (300, 2)) + np.array([35.0, 10.0])
    boxes[:, 3:6] = rng.uniform(0.4, 4.5, (300, 3))
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, 300)
    b = torch.from_numpy(boxes)
    scores = torch.from_numpy(rng.uniform(0, 1, 300).astype(np.float32))
    out["iou_bev"] = iou.boxes_iou_bev(b, b[:60]).numpy()
    out["iou_3d"] = iou.boxes_iou3d_gpu(b, b[:60]).numpy()
    out["iou_paired"] = iou.paired_boxes_iou3d_gpu(b, b.flip(0)).numpy()
    out["iou_bev_exact"] = iou.boxes_iou_bev(b, b[:60], exact=True).numpy()
    out["iou_bev_cpu_numpy"] = iou.boxes_bev_iou_cpu(boxes, boxes[:60])
    out["nms"] = iou.nms_gpu(b, scores, 0.3)[0].numpy()
    out["nms_exact"] = iou.nms_gpu(b, scores, 0.3, exact=True)[0].numpy()
    out["nms_normal"] = iou.nms_normal_gpu(b, scores, 0.3)[0].numpy()
    return out


def compute_kitti_eval() -> Dict[str, np.ndarray]:
    """The KITTI evaluator's R40 result dict on six noisy frames (keys and values)."""
    from pcdet_trail.datasets.kitti.kitti_object_eval_python.eval import get_official_eval_result

    gt_annos, dt_annos = _kitti_annos(np.random.default_rng(1))
    _, result = get_official_eval_result(gt_annos, dt_annos, ["Car", "Pedestrian"])
    return {"kitti_keys": np.array(sorted(result)),
            "kitti_values": np.array([result[k] for k in sorted(result)], dtype=np.float64)}


if __name__ == "__main__":
    if "--hide" in sys.argv:
        sys.meta_path.insert(0, NumbaBlocker())
    results = {"ops": compute_ops, "kitti_eval": compute_kitti_eval}[sys.argv[2]]()
    from pcdet_trail.ops import _numba

    results["numba_available"] = np.array(_numba.AVAILABLE)
    results["numba_imported"] = np.array("numba" in sys.modules)
    np.savez(sys.argv[1], **results)
