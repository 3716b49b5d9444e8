"""Neighbour search backends for one frame: ball query and k nearest neighbours.

Semantics follow OpenPCDet's CUDA kernels, with squared distances evaluated in float32 as
`dx*dx + dy*dy + dz*dz` on every backend, so the CPU and device paths select the same points:

* `ball_query`: the first `nsample` point indices, in index order, with d^2 < r^2; the row is padded
  with its first index, and is all 0 when the ball is empty (`count` tells the two apart).
* `knn`: the k nearest points by ascending d^2, ties broken by the lower index; rows of a frame with
  fewer than k points are padded with index 0 and d^2 = inf.

Backends: CPU tensors use a numba-compiled uniform-grid search (ball query) and scipy's cKDTree (kNN);
other devices (and ball query on a CPU without numba, see `ops._numba`) use exact brute force in torch,
chunked over the queries to keep temporaries small.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from ._numba import njit, use_kernels

_CHUNK_ELEMENTS = 1 << 22  # queries x points per brute-force chunk
_KNN_EXTRA = 2  # extra tree candidates re-ranked in float32 so ties resolve like the kernels
_TIE_MARGIN = 1e-5  # relative d^2 gap that float32 rounding cannot close (its error is ~3e-7)


def _check_xyz(xyz: torch.Tensor, name: str) -> None:
    if not isinstance(xyz, torch.Tensor) or xyz.ndim != 2 or xyz.shape[1] != 3:
        shape = tuple(xyz.shape) if isinstance(xyz, torch.Tensor) else type(xyz).__name__
        raise ValueError(f"{name}: expected a tensor of shape (N, 3), got {shape}")


def _chunk_rows(num_points: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(num_points, 1))


def squared_distances(queries: torch.Tensor, point_columns: torch.Tensor) -> torch.Tensor:
    """Exact d^2 (M, N) of queries (M, 3) to points given as contiguous columns (3, N).

    Summed as dx*dx + dy*dy + dz*dz with separate multiplies and adds (no fused multiply-add), the
    same float32 arithmetic as the CPU kernels; in-place on (M, N) buffers for speed.
    """
    d2 = queries[:, 0:1] - point_columns[0]
    d2.mul_(d2)
    term = queries[:, 1:2] - point_columns[1]
    d2.add_(term.mul_(term))
    torch.sub(queries[:, 2:3], point_columns[2], out=term)
    return d2.add_(term.mul_(term))


# ----------------------------------------------------------------------------------------------- ball query
def ball_query_torch(points: torch.Tensor, centres: torch.Tensor, radius: float,
                     nsample: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Brute-force ball query on any device: (idx (M, nsample) long, count (M,) long)."""
    num_points = points.shape[0]
    idx = torch.zeros((centres.shape[0], nsample), dtype=torch.long, device=points.device)
    count = torch.zeros(centres.shape[0], dtype=torch.long, device=points.device)
    if num_points == 0 or centres.shape[0] == 0:
        return idx, count
    points, centres = points.float(), centres.float()  # float32 semantics on every backend
    r2 = torch.tensor(radius, dtype=torch.float32).pow(2)
    columns = points.t().contiguous()  # (3, N)
    point_ids = torch.arange(num_points, device=points.device)
    width = min(nsample, num_points)
    step = _chunk_rows(num_points)
    for start in range(0, centres.shape[0], step):
        inside = squared_distances(centres[start:start + step], columns) < r2  # (c, N)
        key = torch.where(inside, point_ids, num_points)  # outside points sort last
        first = torch.topk(key, width, dim=1, largest=False, sorted=True).values  # (c, width) ascending
        found = first < num_points
        idx[start:start + step, :width] = torch.where(found, first, 0)
        count[start:start + step] = found.sum(dim=1)
    slot = torch.arange(nsample, device=points.device)
    idx = torch.where(slot[None] < count[:, None], idx, idx[:, :1])  # pad with the first found (or 0)
    return idx, count


@njit(cache=True)
def _cell_of(p0: float, p1: float, p2: float, origin: np.ndarray, cell: float):
    """Integer grid cell (ix, iy, iz) of a point."""
    return (np.int64(np.floor((p0 - origin[0]) / cell)), np.int64(np.floor((p1 - origin[1]) / cell)),
            np.int64(np.floor((p2 - origin[2]) / cell)))


@njit(cache=True)
def _ball_query_grid(points: np.ndarray, centres: np.ndarray, r2: np.float32, nsample: int,
                     origin: np.ndarray, cell: float, dims: np.ndarray):
    """Ball query through a uniform grid of cell >= radius; points/centres (N, 3)/(M, 3) float32."""
    num_points, num_centres = points.shape[0], centres.shape[0]
    keys = np.empty(num_points, dtype=np.int64)
    for k in range(num_points):
        cx, cy, cz = _cell_of(points[k, 0], points[k, 1], points[k, 2], origin, cell)
        keys[k] = (cx * dims[1] + cy) * dims[2] + cz
    order = np.argsort(keys)  # the hits of each centre are index-sorted at the end
    sorted_keys = keys[order]
    sorted_pts = np.empty((num_points, 3), dtype=points.dtype)  # cell-contiguous copy
    for s in range(num_points):
        for a in range(3):
            sorted_pts[s, a] = points[order[s], a]

    idx = np.zeros((num_centres, nsample), dtype=np.int64)
    count = np.zeros(num_centres, dtype=np.int64)
    found = np.empty(num_points, dtype=np.int64)
    for m in range(num_centres):
        qx, qy, qz = centres[m, 0], centres[m, 1], centres[m, 2]
        gx, gy, gz = _cell_of(qx, qy, qz, origin, cell)
        n_found = 0
        for ix in range(max(gx - 1, 0), min(gx + 2, dims[0])):
            for iy in range(max(gy - 1, 0), min(gy + 2, dims[1])):
                # cells (ix, iy, gz-1 .. gz+1) are consecutive keys: one contiguous run of points
                row = (ix * dims[1] + iy) * dims[2]
                first_key, last_key = row + max(gz - 1, 0), row + min(gz + 1, dims[2] - 1)
                s = np.searchsorted(sorted_keys, first_key)
                while s < num_points and sorted_keys[s] <= last_key:
                    dx = qx - sorted_pts[s, 0]
                    dy = qy - sorted_pts[s, 1]
                    dz = qz - sorted_pts[s, 2]
                    if dx * dx + dy * dy + dz * dz < r2:
                        found[n_found] = order[s]
                        n_found += 1
                    s += 1
        if n_found == 0:
            continue
        hits = np.sort(found[:n_found])
        n_keep = min(n_found, nsample)
        for s in range(nsample):
            idx[m, s] = hits[s] if s < n_keep else hits[0]
        count[m] = n_keep
    return idx, count


def ball_query_cpu(points: torch.Tensor, centres: torch.Tensor, radius: float,
                   nsample: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Grid ball query with numba on CPU tensors: (idx (M, nsample) long, count (M,) long).

    Without numba it runs `ball_query_torch` (same result)."""
    if not use_kernels(points.device):
        return ball_query_torch(points, centres, radius, nsample)
    if points.shape[0] == 0 or centres.shape[0] == 0 or radius <= 0:
        return (torch.zeros((centres.shape[0], nsample), dtype=torch.long),
                torch.zeros(centres.shape[0], dtype=torch.long))
    pts = np.ascontiguousarray(points.detach().numpy(), dtype=np.float32)
    ctr = np.ascontiguousarray(centres.detach().numpy(), dtype=np.float32)
    low = np.minimum(pts.min(axis=0), ctr.min(axis=0)).astype(np.float64)
    high = np.maximum(pts.max(axis=0), ctr.max(axis=0)).astype(np.float64)
    # A margin over the radius keeps float32 boundary hits within the neighbouring cells.
    cell = float(radius) * (1.0 + 1e-4) + 1e-9
    while np.prod((high - low) / cell + 2.0) > 2.0 ** 62:  # keep linear cell keys inside int64
        cell *= 2.0
    dims = (np.floor((high - low) / cell) + 2).astype(np.int64)
    r2 = np.float32(radius) * np.float32(radius)
    idx, count = _ball_query_grid(pts, ctr, r2, int(nsample), low, cell, dims)
    return torch.from_numpy(idx), torch.from_numpy(count)


def ball_query(points: torch.Tensor, centres: torch.Tensor, radius: float,
               nsample: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """First `nsample` points (index order) within `radius` of each centre; see the module docstring.

    points (N, 3), centres (M, 3) on the same device -> (idx (M, nsample) long, count (M,) long).
    """
    _check_xyz(points, "points")
    _check_xyz(centres, "centres")
    if nsample < 1:
        raise ValueError(f"nsample: expected a positive int, got {nsample}")
    if radius < 0:
        raise ValueError(f"radius: expected a non-negative number, got {radius}")
    if points.device != centres.device:
        raise ValueError(f"points are on {points.device} but centres are on {centres.device}")
    if points.device.type == "cpu":
        return ball_query_cpu(points, centres, radius, nsample)
    return ball_query_torch(points, centres, radius, nsample)


# ----------------------------------------------------------------------------------------------- kNN
def _rerank(cand_idx: torch.Tensor, cand_d2: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Order candidates (M, K') by (d^2, index) and keep the first k: (d2 (M, k), idx (M, k))."""
    by_index = torch.argsort(cand_idx, dim=1, stable=True)
    cand_idx, cand_d2 = cand_idx.gather(1, by_index), cand_d2.gather(1, by_index)
    by_dist = torch.argsort(cand_d2, dim=1, stable=True)[:, :k]
    return cand_d2.gather(1, by_dist), cand_idx.gather(1, by_dist)


def _first_k_by_distance(d2: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """The k smallest entries of each row of d2 (c, N) by (d^2, index), exact with ties: (d2, idx) (c, k).

    topk may return any of several points tied at the k-th distance. Rows whose (k+1)-th value is
    larger have no such tie (the k picked are all the points up to the k-th value) and are simply
    re-ranked; the others are resolved by `_first_k_with_ties`.
    """
    num_points = d2.shape[1]
    vals, idx = torch.topk(d2, min(k + 1, num_points), dim=1, largest=False, sorted=True)
    best_d2, best_idx = _rerank(idx[:, :k], vals[:, :k], k)
    if num_points > k:
        tied = torch.nonzero(vals[:, k] == vals[:, k - 1]).squeeze(1)
        if tied.numel() > 0:
            best_d2[tied], best_idx[tied] = _first_k_with_ties(d2[tied], k)
    return best_d2, best_idx


def _first_k_with_ties(d2: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """`_first_k_by_distance` for rows with ties at the k-th value: every point below it is taken, and
    the tied ones fill the remaining slots in index order, as the kernels' strict `<` scan does."""
    num_points = d2.shape[1]
    kth = torch.topk(d2, k, dim=1, largest=False, sorted=True).values[:, -1:]  # (c, 1)
    below, tied = d2 < kth, d2 == kth
    room = k - below.sum(dim=1, keepdim=True)  # (c, 1) tied points that still fit
    chosen = below | (tied & (torch.cumsum(tied, dim=1) <= room))  # exactly k per row
    point_ids = torch.arange(num_points, device=d2.device)
    idx = torch.topk(torch.where(chosen, point_ids, num_points), k, dim=1, largest=False, sorted=True).values
    return _rerank(idx, d2.gather(1, idx), k)


def _pad_knn(d2: torch.Tensor, idx: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Pad (M, k' < k) results to k columns with d^2 = inf and index 0 (OpenPCDet's empty slots)."""
    missing = k - d2.shape[1]
    if missing <= 0:
        return d2, idx
    d2 = torch.cat((d2, d2.new_full((d2.shape[0], missing), float("inf"))), dim=1)
    idx = torch.cat((idx, idx.new_zeros((idx.shape[0], missing))), dim=1)
    return d2, idx


def knn_torch(points: torch.Tensor, queries: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Brute-force kNN on any device: (dist2 (M, k), idx (M, k) long)."""
    num_points = points.shape[0]
    width = min(k, num_points)
    dist2 = queries.new_empty((queries.shape[0], width))
    idx = torch.empty(dist2.shape, dtype=torch.long, device=queries.device)
    columns = points.t().contiguous()  # (3, N)
    step = _chunk_rows(num_points)
    for start in range(0, queries.shape[0] if width > 0 else 0, step):
        d2 = squared_distances(queries[start:start + step], columns)
        dist2[start:start + step], idx[start:start + step] = _first_k_by_distance(d2, width)
    return _pad_knn(dist2, idx, k)


def _rerank_numpy(cand_idx: np.ndarray, cand_d2: np.ndarray, k: int) -> Tuple[np.ndarray, np.ndarray]:
    """`_rerank` in numpy, for the CPU path: small arrays, no OpenMP region to wait for on a busy core."""
    by_index = np.argsort(cand_idx, axis=1, kind="stable")
    cand_idx, cand_d2 = np.take_along_axis(cand_idx, by_index, 1), np.take_along_axis(cand_d2, by_index, 1)
    by_dist = np.argsort(cand_d2, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(cand_d2, by_dist, 1), np.take_along_axis(cand_idx, by_dist, 1)


def _candidate_d2(points: np.ndarray, queries: np.ndarray, cand_idx: np.ndarray) -> np.ndarray:
    """d^2 (R, K') of queries (R, 3) to their candidate points cand_idx (R, K'), summed as the kernels do."""
    near = points[cand_idx]  # (R, K', 3)
    dx = queries[:, None, 0] - near[..., 0]
    dy = queries[:, None, 1] - near[..., 1]
    dz = queries[:, None, 2] - near[..., 2]
    return dx * dx + dy * dy + dz * dz


def knn_cpu(points: torch.Tensor, queries: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """kNN on CPU tensors with scipy's cKDTree, re-ranked in the input dtype: (dist2 (M, k), idx (M, k) long).

    The tree gives the k + 2 nearest candidates (float64). A row is settled when the farthest candidate
    lies clearly beyond the k-th re-ranked d^2 (no point outside the candidates can tie it); rows with
    ties reaching past the candidates (points on a lattice, duplicates) are queried again with twice as
    many candidates, so ties resolve by index exactly as in the brute-force path.
    """
    pts, qs = points.detach().numpy(), queries.detach().numpy()
    num_points, num_queries = pts.shape[0], qs.shape[0]
    width = min(k, num_points)
    dist2 = np.empty((num_queries, width), dtype=qs.dtype)
    idx = np.empty((num_queries, width), dtype=np.int64)
    rows, num_cand = np.arange(num_queries), min(k + _KNN_EXTRA, num_points)
    tree = cKDTree(pts.astype(np.float64)) if width > 0 and num_queries > 0 else None
    while tree is not None and rows.size:
        far, cand = tree.query(qs[rows].astype(np.float64), k=num_cand)
        far = np.asarray(far, dtype=np.float64).reshape(rows.size, num_cand)
        cand = np.asarray(cand, dtype=np.int64).reshape(rows.size, num_cand)
        d2, sel = _rerank_numpy(cand, _candidate_d2(pts, qs[rows], cand), width)
        settled = (num_cand == num_points) | (far[:, -1] ** 2 > d2[:, -1].astype(np.float64) * (1.0 + _TIE_MARGIN))
        dist2[rows[settled]], idx[rows[settled]] = d2[settled], sel[settled]
        rows, num_cand = rows[~settled], min(2 * num_cand, num_points)
    return _pad_knn(torch.from_numpy(dist2), torch.from_numpy(idx), k)


def knn(points: torch.Tensor, queries: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """k nearest points (N, 3) of each query (M, 3): (dist2 (M, k), idx (M, k) long), ascending d^2."""
    _check_xyz(points, "points")
    _check_xyz(queries, "queries")
    if k < 1:
        raise ValueError(f"k: expected a positive int, got {k}")
    if points.device != queries.device:
        raise ValueError(f"points are on {points.device} but queries are on {queries.device}")
    with torch.no_grad():
        if points.device.type == "cpu":
            return knn_cpu(points, queries, k)
        return knn_torch(points, queries, k)
