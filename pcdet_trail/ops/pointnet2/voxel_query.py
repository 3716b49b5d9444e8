"""Voxel query: the neighbours of a centre found through a dense voxel -> point table instead of a point scan
(the kernel of OpenPCDet's `pcdet/ops/pointnet2/pointnet2_stack/src/voxel_query_gpu.cu`, used by Voxel R-CNN).

Each centre m has a voxel cell `new_coords[m] = [b, z, y, x]` and a position `new_xyz[m]`. Its neighbour cells
are visited z slowest, then y, then x fastest, over `[z - z_range, z + z_range] x [y - y_range, ...] x ...`
(cells outside the grid skipped); a cell's point `p = point_indices[b, z, y, x]` (-1: empty cell) is a
neighbour when `d2 = dx*dx + dy*dy + dz*dz <= radius^2` in float32 with `dx = xyz[p, 0] - new_xyz[m, 0]`.
The first `nsample` neighbours in that visiting order fill the row; the rest of the row repeats the first
one; a centre with no neighbour gets the row `[-1, 0, 0, ...]`. Indices are whatever `point_indices` holds
(rows of the stacked xyz). A batch index outside `[0, B)` is treated as an empty neighbourhood (the CUDA
kernel would read outside the table).

Two paths with identical results: a numba kernel for CPU tensors (it stops at `nsample` neighbours, which the
result allows) and a chunked torch path for any device (the one CUDA tensors run).
"""
from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
import torch

from .._numba import njit, use_kernels

CHUNK_ELEMENTS = 1 << 21  # centres x neighbour cells per torch chunk


def _check_inputs(query_range: Sequence[int], nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor,
                  new_coords: torch.Tensor, point_indices: torch.Tensor) -> Tuple[int, int, int]:
    if len(query_range) != 3 or any(int(r) < 0 for r in query_range):
        raise ValueError(f"voxel query: query_range must be 3 non-negative ints (z, y, x), got {list(query_range)}")
    if nsample < 1:
        raise ValueError(f"voxel query: nsample must be >= 1, got {nsample}")
    if xyz.dim() != 2 or xyz.shape[1] != 3 or new_xyz.dim() != 2 or new_xyz.shape[1] != 3:
        raise ValueError(f"voxel query: xyz and new_xyz must be (N, 3) and (M, 3), got {tuple(xyz.shape)} "
                         f"and {tuple(new_xyz.shape)}")
    if new_coords.shape != (new_xyz.shape[0], 4):
        raise ValueError(f"voxel query: new_coords must be ({new_xyz.shape[0]}, 4) [b, z, y, x], "
                         f"got {tuple(new_coords.shape)}")
    if point_indices.dim() != 4:
        raise ValueError(f"voxel query: point_indices must be (B, Z, Y, X), got {tuple(point_indices.shape)}")
    if len({xyz.device, new_xyz.device, new_coords.device, point_indices.device}) != 1:
        raise ValueError("voxel query: xyz, new_xyz, new_coords and point_indices must be on one device")
    return int(query_range[0]), int(query_range[1]), int(query_range[2])


def _radius2(radius: float) -> torch.Tensor:
    """radius^2 as the kernel computes it: the float32 radius times itself, in float32."""
    r = torch.tensor(float(radius), dtype=torch.float32)
    return r * r


# ----------------------------------------------------------------------------------------------- torch path
def neighbour_offsets(z_range: int, y_range: int, x_range: int, device: torch.device) -> torch.Tensor:
    """(K, 3) long [dz, dy, dx] in visiting order: z slowest, x fastest."""
    axes = [torch.arange(-r, r + 1, device=device) for r in (z_range, y_range, x_range)]
    dz, dy, dx = torch.meshgrid(*axes, indexing='ij')
    return torch.stack([dz, dy, dx], dim=-1).view(-1, 3)


def _first_hits(neighbour: torch.Tensor, hit: torch.Tensor, nsample: int) -> torch.Tensor:
    """neighbour (c, K) point indices, hit (c, K) -> (c, nsample) int32 rows as the module docstring says."""
    num_cells = hit.shape[1]
    order = torch.arange(num_cells, device=hit.device)
    key = torch.where(hit, order, num_cells)  # non-hits sort last
    width = min(nsample, num_cells)
    first = torch.topk(key, width, dim=1, largest=False, sorted=True).values  # (c, width) ascending
    found = first < num_cells
    chosen = neighbour.gather(1, first.clamp(max=num_cells - 1))  # (c, width)
    rows = torch.where(found, chosen, chosen[:, :1])  # pad with the first neighbour
    if width < nsample:
        rows = torch.cat([rows, rows[:, :1].expand(-1, nsample - width)], dim=1)
    empty = ~found[:, 0]
    rows = torch.where(empty[:, None], 0, rows)
    rows[:, 0] = torch.where(empty, -1, rows[:, 0])
    return rows.int()


def voxel_query_torch(query_range: Sequence[int], radius: float, nsample: int, xyz: torch.Tensor,
                      new_xyz: torch.Tensor, new_coords: torch.Tensor, point_indices: torch.Tensor) -> torch.Tensor:
    """The voxel query on any device, chunked over the centres -> (M, nsample) int32 (see the module docstring)."""
    z_range, y_range, x_range = _check_inputs(query_range, nsample, xyz, new_xyz, new_coords, point_indices)
    device = new_xyz.device
    num_centres = new_xyz.shape[0]
    batch, size_z, size_y, size_x = point_indices.shape
    idx = torch.zeros((num_centres, nsample), dtype=torch.int32, device=device)
    if num_centres == 0 or xyz.shape[0] == 0:  # no point: every neighbourhood is empty
        idx[:, 0] = -1
        return idx
    offsets = neighbour_offsets(z_range, y_range, x_range, device)  # (K, 3)
    dims = torch.tensor([size_z, size_y, size_x], device=device)
    table = point_indices.reshape(-1).long()
    points = xyz.float()
    r2 = _radius2(radius).to(device)
    step = max(1, CHUNK_ELEMENTS // offsets.shape[0])
    for start in range(0, num_centres, step):
        coords = new_coords[start:start + step].long()  # (c, 4) [b, z, y, x]
        cells = coords[:, None, 1:4] + offsets[None]  # (c, K, 3)
        inside = ((cells >= 0) & (cells < dims)).all(dim=-1)
        inside &= ((coords[:, 0] >= 0) & (coords[:, 0] < batch))[:, None]
        flat = ((coords[:, 0:1] * size_z + cells[..., 0]) * size_y + cells[..., 1]) * size_x + cells[..., 2]
        neighbour = torch.where(inside, table[torch.where(inside, flat, 0)], -1)  # (c, K)
        delta = points[neighbour.clamp(min=0)] - new_xyz[start:start + step, None, :].float()  # (c, K, 3)
        d2 = delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1] + delta[..., 2] * delta[..., 2]
        hit = (neighbour >= 0) & ~(d2 > r2)
        idx[start:start + step] = _first_hits(neighbour, hit, nsample)
    return idx


# ----------------------------------------------------------------------------------------------- numba path
@njit(cache=True)
def _query_one(xyz, table, b, cz, cy, cx, qx, qy, qz, z_range, y_range, x_range, r2, row) -> int:
    """Fill `row` (nsample,) for one centre; returns how many neighbours were found (at most nsample)."""
    nsample = row.shape[0]
    size_z, size_y, size_x = table.shape[1], table.shape[2], table.shape[3]
    count = 0
    for dz in range(-z_range, z_range + 1):
        z = cz + dz
        if z < 0 or z >= size_z:
            continue
        for dy in range(-y_range, y_range + 1):
            y = cy + dy
            if y < 0 or y >= size_y:
                continue
            for dx in range(-x_range, x_range + 1):
                x = cx + dx
                if x < 0 or x >= size_x:
                    continue
                p = table[b, z, y, x]
                if p < 0:
                    continue
                ex = xyz[p, 0] - qx
                ey = xyz[p, 1] - qy
                ez = xyz[p, 2] - qz
                if ex * ex + ey * ey + ez * ez > r2:
                    continue
                if count == 0:
                    for s in range(nsample):
                        row[s] = p
                row[count] = p
                count += 1
                if count == nsample:
                    return count
    return count


@njit(cache=True)
def _voxel_query_kernel(xyz, new_xyz, new_coords, table, z_range, y_range, x_range, r2, nsample):
    """xyz (N, 3) / new_xyz (M, 3) float32, new_coords (M, 4) int64, table (B, Z, Y, X) int64 -> (M, nsample) int32."""
    num_centres = new_xyz.shape[0]
    idx = np.zeros((num_centres, nsample), dtype=np.int32)
    for m in range(num_centres):
        b = new_coords[m, 0]
        count = 0
        if 0 <= b < table.shape[0]:
            count = _query_one(xyz, table, b, new_coords[m, 1], new_coords[m, 2], new_coords[m, 3],
                               new_xyz[m, 0], new_xyz[m, 1], new_xyz[m, 2], z_range, y_range, x_range, r2, idx[m])
        if count == 0:
            idx[m, 0] = -1
    return idx


def voxel_query_cpu(query_range: Sequence[int], radius: float, nsample: int, xyz: torch.Tensor,
                    new_xyz: torch.Tensor, new_coords: torch.Tensor, point_indices: torch.Tensor) -> torch.Tensor:
    """The numba kernel on CPU tensors (the torch path without numba) -> (M, nsample) int32."""
    if not use_kernels(new_xyz.device):
        return voxel_query_torch(query_range, radius, nsample, xyz, new_xyz, new_coords, point_indices)
    z_range, y_range, x_range = _check_inputs(query_range, nsample, xyz, new_xyz, new_coords, point_indices)
    idx = _voxel_query_kernel(
        np.ascontiguousarray(xyz.detach().numpy(), dtype=np.float32),
        np.ascontiguousarray(new_xyz.detach().numpy(), dtype=np.float32),
        np.ascontiguousarray(new_coords.numpy(), dtype=np.int64),
        np.ascontiguousarray(point_indices.numpy(), dtype=np.int64),
        z_range, y_range, x_range, np.float32(_radius2(radius).item()), int(nsample))
    return torch.from_numpy(idx)


def voxel_query(query_range: Sequence[int], radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor,
                new_coords: torch.Tensor, point_indices: torch.Tensor) -> torch.Tensor:
    """Raw voxel query rows (M, nsample) int32, `-1` first for an empty neighbourhood (module docstring).

    xyz (N, 3), new_xyz (M, 3), new_coords (M, 4) [b, z, y, x], point_indices (B, Z, Y, X) int."""
    if new_xyz.device.type == "cpu":
        return voxel_query_cpu(query_range, radius, nsample, xyz, new_xyz, new_coords, point_indices)
    return voxel_query_torch(query_range, radius, nsample, xyz, new_xyz, new_coords, point_indices)
