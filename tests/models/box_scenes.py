"""The hand-made scenes of test_parta2.py and test_pv_rcnn.py: two frames of box-surface and ground points in a
small range, voxelized, with their boxes (the second frame's second box row is padding)."""
import numpy as np
import torch

from pcdet_trail.ops.voxel import PointToVoxel

SMALL_PCR = [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]
VOXEL = [0.1, 0.1, 0.1]
BOXES = [[[8.0, 1.0, -0.9, 3.9, 1.6, 1.56, 0.3, 1], [15.0, -3.0, -0.85, 0.8, 0.6, 1.73, 1.2, 2]],
         [[12.0, -1.5, -0.9, 4.2, 1.7, 1.5, -0.4, 1], [0.0] * 8]]


def surface_points(box, n, gen):
    """n points on the sides and top of `box` (x, y, z, dx, dy, dz, heading), with a random intensity."""
    u = gen.uniform(-0.5, 0.5, size=(n, 3))
    face = gen.integers(0, 5, size=n)
    u[face == 0, 0], u[face == 1, 0], u[face == 2, 1], u[face == 3, 1], u[face == 4, 2] = 0.5, -0.5, 0.5, -0.5, 0.5
    local = u * box[3:6]
    c, s = np.cos(box[6]), np.sin(box[6])
    xyz = np.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]], 1) + box[:3]
    return np.concatenate([xyz, gen.uniform(0, 1, size=(n, 1))], axis=1)


def synthetic_batch(seed=0):
    """Collated batch (points, voxels, gt_boxes) of box-surface and ground points in SMALL_PCR, 2 frames."""
    gen = np.random.default_rng(seed)
    voxel_gen = PointToVoxel(vsize_xyz=VOXEL, coors_range_xyz=SMALL_PCR, num_point_features=4,
                             max_num_voxels=16000, max_num_points_per_voxel=5)
    points, voxels, coords, counts = [], [], [], []
    for b, boxes in enumerate(BOXES):
        ground = np.stack([gen.uniform(0, 25.6, 1500), gen.uniform(-12.8, 12.8, 1500), np.full(1500, -1.7),
                           gen.uniform(0, 1, 1500)], axis=1)
        pts = np.concatenate([ground] + [surface_points(np.asarray(bx[:7]), 300, gen) for bx in boxes if bx[3] > 0])
        pts = pts.astype(np.float32)
        v, c, n = voxel_gen(torch.from_numpy(pts))
        points.append(np.pad(pts, ((0, 0), (1, 0)), constant_values=b))
        voxels.append(v)
        coords.append(torch.cat([torch.full((len(c), 1), b, dtype=torch.int32), c], dim=1))
        counts.append(n)
    return {"batch_size": 2, "points": torch.from_numpy(np.concatenate(points)).float(), "voxels": torch.cat(voxels),
            "voxel_coords": torch.cat(coords).float(), "voxel_num_points": torch.cat(counts).float(),
            "gt_boxes": torch.tensor(BOXES, dtype=torch.float32), "frame_id": np.array(["0", "1"])}


def fresh(batch):
    """A copy of `batch` whose tensors the model may change in place."""
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
