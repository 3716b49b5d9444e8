"""TraIL descriptor: the Point Distance Distribution PDD(X; k) of every spherical proposal (TraIL-Det eq. 2).

For a proposal with points X (K, 3), row i of PDD(X; k) holds the ascending distances from point i to
its k nearest *other* points, and the rows are stored in lexicographic order (column 0 the primary key,
then column 1, ...), which makes the matrix invariant to rotations, reflections, translations and to the
order of the points (Widdowson & Kurlin, "Resolving the data ambiguity for periodic crystals"; the
`average-minimum-distance` package computes it as `PDD_finite(X, lexsort=True, collapse=False)`).
By default no weights column is prepended and equal rows are not collapsed: the result keeps K rows, so
it can be resized to a fixed size and concatenated to point features (`with_weights=True` gives amd's
weighted, collapsed form; see `collapse_rows`).

Conventions of this implementation (all batched over proposals, no Python loop over them):

* **Valid points.** `mask` (N, K) marks the gathered points that exist. A ball query pads a proposal
  with repeats of its first hit (`pcdet_trail/ops/pointnet2/pointnet2_batch/pointnet2_utils.py`), and
  repeats would give zero distances, so with `dedup=True` (default) a point whose coordinates equal
  *exactly* those of an earlier valid point of the same proposal is treated as invalid. (Deduplicating
  by coordinates, not by point index, also removes genuine coincident points of the cloud, whose zero
  distance carries no geometry.)
* **Fewer than k neighbours.** With `fill='last'` (default) the missing entries repeat the row's last
  valid distance, or are 0 when the point has no valid neighbour (the RAPiD-Seg convention of the same
  authors); `fill='zero'` writes 0.
* **Rows.** With `lexsort=True` the valid rows come first in lexicographic order and the invalid rows
  follow as zeros; with `lexsort=False` row i stays point i's row (invalid points give zero rows).
* **Accuracy.** Coordinates are centred on the proposal's first valid point and squared distances are
  summed as `dx*dx + dy*dy + dz*dz` from coordinate differences (never the Gram-matrix form
  |a|^2 + |b|^2 - 2ab that `torch.cdist` uses for more than 25 points, which is 3 cm off at 50 m
  coordinates in float32), so float32 results match a float64 computation to ~1e-6 m at KITTI ranges.
* **R-TraIL.** Given `ring_ids` (N, K) (see `ring_index`), neighbours are searched only among points
  of the same LiDAR ring.
* **Scale.** The two pre-training views differ by a uniform scale, which scales raw distances;
  `normalize='proposal_max'` divides each proposal by its largest entry (scale-invariant),
  `normalize='radius'` divides by the ball-query `radius`.

Backends: CPU tensors run a numba kernel (GIL released; the proposals are split over
`torch.get_num_threads()` Python threads when there are at least 256 per thread); other devices (CUDA)
run the pure-torch path `trail_descriptor_torch`. Both evaluate the same float32 operations in the same
order (the torch path takes its square roots in float64 and rounds, i.e. the correctly rounded float32
sqrt that numba computes; torch's own CPU float32 sqrt is not), so they return identical values (tests
assert it on CPU). The descriptor is a fixed geometric input feature: it is computed without autograd.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from pcdet_trail.ops import _numba
from pcdet_trail.ops._numba import njit

NORMALIZE_MODES = ("none", "proposal_max", "radius")
FILL_MODES = ("last", "zero")
BACKENDS = ("auto", "numba", "torch")
_NORM_CODE = {"none": 0, "proposal_max": 1, "radius": 2}
_MIN_PROPOSALS_PER_THREAD = 256  # below this a second thread costs more than it saves
_POOLS: Dict[Tuple[int, int], ThreadPoolExecutor] = {}


# ----------------------------------------------------------------------------------------------- rings
def ring_index(points_xyz: torch.Tensor, num_beams: int = 64) -> torch.Tensor:
    """LiDAR ring (beam) of each point from its elevation angle: (M, 3) -> (M,) long in [0, num_beams-1].

    elevation = asin(z / |p|), binned uniformly between the cloud's min and max elevation,
    ring = floor((elev - min) / ((max - min) / B + 1e-9)), clamped to [0, B - 1] (RAPiD-Seg's
    "isotropic radiation" ring assignment). Invariant to rotations about z, x/y flips and uniform
    scaling about the sensor origin; not to translations.
    """
    if not isinstance(points_xyz, torch.Tensor) or points_xyz.ndim != 2 or points_xyz.shape[1] < 3:
        got = tuple(points_xyz.shape) if isinstance(points_xyz, torch.Tensor) else type(points_xyz).__name__
        raise ValueError(f"points_xyz: expected a tensor of shape (M, 3), got {got}")
    if int(num_beams) < 1:
        raise ValueError(f"num_beams: expected a positive int, got {num_beams}")
    xyz = points_xyz[:, :3].to(torch.float64)  # (M, 3); float64 so that bin edges do not jitter
    if xyz.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=points_xyz.device)
    norm = xyz.norm(dim=1).clamp_min(1e-12)  # (M,)
    elevation = torch.asin((xyz[:, 2] / norm).clamp(-1.0, 1.0))  # (M,)
    low, high = elevation.min(), elevation.max()
    width = (high - low) / num_beams + 1e-9
    ring = torch.floor((elevation - low) / width).long()
    return ring.clamp_(0, num_beams - 1)


# ----------------------------------------------------------------------------------------------- checks
def _check_inputs(points: torch.Tensor, mask: Optional[torch.Tensor], k: int, normalize: str, fill: str,
                  ring_ids: Optional[torch.Tensor], radius: Optional[float], backend: str) -> None:
    if not isinstance(points, torch.Tensor) or points.ndim != 3 or points.shape[2] != 3:
        got = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise ValueError(f"points: expected a tensor of shape (N, K, 3), got {got}")
    if not points.is_floating_point():
        raise ValueError(f"points: expected a floating-point tensor, got {points.dtype}")
    lead = tuple(points.shape[:2])
    if mask is not None and (not isinstance(mask, torch.Tensor) or tuple(mask.shape) != lead):
        got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ValueError(f"mask: expected a bool tensor of shape {lead}, got {got}")
    if ring_ids is not None and (not isinstance(ring_ids, torch.Tensor) or tuple(ring_ids.shape) != lead):
        got = tuple(ring_ids.shape) if isinstance(ring_ids, torch.Tensor) else type(ring_ids).__name__
        raise ValueError(f"ring_ids: expected an int tensor of shape {lead}, got {got}")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k: expected a positive int, got {k!r}")
    if normalize not in NORMALIZE_MODES:
        raise ValueError(f"normalize: expected one of {NORMALIZE_MODES}, got {normalize!r}")
    if fill not in FILL_MODES:
        raise ValueError(f"fill: expected one of {FILL_MODES}, got {fill!r}")
    if normalize == "radius" and (radius is None or not float(radius) > 0):
        raise ValueError(f"radius: normalize='radius' needs a positive radius, got {radius!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")


def _valid_mask(points: torch.Tensor, mask: Optional[torch.Tensor]) -> torch.Tensor:
    """(N, K) bool: the given mask, or all points valid."""
    if mask is None:
        return torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    return mask.to(device=points.device, dtype=torch.bool)


# ----------------------------------------------------------------------------------------------- torch path
def _distinct(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(N, K) valid points that do not repeat the exact coordinates of an earlier valid point."""
    num = points.shape[1]
    same = (points[:, :, None, :] == points[:, None, :, :]).all(dim=-1)  # (N, K_i, K_j)
    earlier = torch.ones(num, num, dtype=torch.bool, device=points.device).tril_(-1)  # j < i
    repeated = (same & earlier & valid[:, None, :]).any(dim=-1)  # (N, K)
    return valid & ~repeated


def _pair_squared_distances(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """d^2 (N, K_i, K_j) in the proposal frame centred on its first valid point, as dx*dx + dy*dy + dz*dz."""
    first = valid.to(torch.int8).argmax(dim=1)  # (N,) first valid point (0 when none)
    origin = points.gather(1, first[:, None, None].expand(-1, 1, 3))  # (N, 1, 3)
    cols = (points - origin).permute(2, 0, 1)  # (3, N, K)
    d2 = cols[0][:, :, None] - cols[0][:, None, :]  # (N, K, K)
    d2.mul_(d2)
    term = cols[1][:, :, None] - cols[1][:, None, :]
    d2.add_(term.mul_(term))
    torch.sub(cols[2][:, :, None], cols[2][:, None, :], out=term)
    return d2.add_(term.mul_(term))


def _fill_missing(dist: torch.Tensor, fill: str) -> torch.Tensor:
    """Replace the +inf entries (missing neighbours) of ascending rows (N, K, k) by the fill value."""
    found = torch.isfinite(dist)  # (N, K, k)
    if fill == "last":
        count = found.sum(dim=-1, keepdim=True)  # (N, K, 1)
        last = dist.gather(-1, (count - 1).clamp_min(0))  # (N, K, 1)
        value = torch.where(count > 0, last, torch.zeros_like(last))
    else:
        value = torch.zeros_like(dist[..., :1])
    return torch.where(found, dist, value.expand_as(dist))


def _lexsort_order(keys: torch.Tensor, row_valid: torch.Tensor) -> torch.Tensor:
    """(N, K) row order: lexicographic on keys (N, K, c) (column 0 primary), invalid rows last.

    Stable sorts from the last key column to the first.
    """
    keys = keys.masked_fill(~row_valid[..., None], float("inf"))  # invalid rows sort last
    order = torch.arange(keys.shape[1], device=keys.device).expand(keys.shape[0], -1)  # (N, K)
    for col in reversed(range(keys.shape[2])):
        column = keys[..., col].gather(1, order)  # (N, K) key column in the current order
        order = order.gather(1, torch.sort(column, dim=1, stable=True).indices)
    return order


def _lexsort_rows(trail: torch.Tensor, row_valid: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Rows (N, K, k) in lexicographic order (column 0 primary), invalid rows last."""
    order = _lexsort_order(trail, row_valid)
    rows = trail.gather(1, order[..., None].expand_as(trail))
    return rows, row_valid.gather(1, order)


def collapse_rows(trail: torch.Tensor, row_valid: torch.Tensor,
                  tol: float = 1e-4) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weighted PDD: merge rows within Chebyshev distance `tol`, as `amd.PDD_finite(collapse=True)`.

    trail (N, K, k) point-aligned rows, row_valid (N, K) -> (rows (N, K, 1 + k), valid (N, K)): column 0
    holds the weights (group size / number of valid points, summing to 1), columns 1.. the group means;
    groups are formed greedily in point order (point i claims every unassigned row within `tol` of it)
    and listed by their first point; unused rows are zero. Only the k kept columns are compared (amd
    compares all m - 1).
    """
    num, rows, cols = trail.shape
    close = (trail[:, :, None, :] - trail[:, None, :, :]).abs().amax(dim=-1) <= tol  # (N, K, K)
    close &= row_valid[:, :, None] & row_valid[:, None, :]
    group = torch.full((num, rows), -1, dtype=torch.long, device=trail.device)  # (N, K) group of each row
    num_groups = torch.zeros(num, dtype=torch.long, device=trail.device)
    for i in range(rows):  # loop over the K point slots, batched over proposals
        opens = row_valid[:, i] & (group[:, i] < 0)  # (N,) point i starts a new group
        members = close[:, i] & (group < 0) & opens[:, None]  # (N, K)
        group = torch.where(members, num_groups[:, None], group)
        num_groups += opens.long()
    slot = group.clamp_min(0)
    weight = row_valid.to(trail.dtype)
    sums = trail.new_zeros(num, rows, cols).scatter_add_(1, slot[..., None].expand(-1, -1, cols),
                                                          trail * weight[..., None])
    sizes = trail.new_zeros(num, rows).scatter_add_(1, slot, weight)  # (N, K)
    means = sums / sizes.clamp_min(1.0)[..., None]
    weights = sizes / weight.sum(dim=1, keepdim=True).clamp_min(1.0)
    valid = torch.arange(rows, device=trail.device)[None] < num_groups[:, None]  # (N, K)
    out = torch.cat([weights[..., None], means], dim=-1).masked_fill(~valid[..., None], 0.0)
    return out, valid


def _normalise(trail: torch.Tensor, normalize: str, radius: Optional[float]) -> torch.Tensor:
    if normalize == "proposal_max":
        scale = trail.flatten(1).amax(dim=1)[:, None, None]  # (N, 1, 1); invalid rows are 0
        return torch.where(scale > 0, trail / torch.where(scale > 0, scale, torch.ones_like(scale)), trail)
    if normalize == "radius":
        return trail * torch.tensor(1.0 / float(radius), dtype=trail.dtype, device=trail.device)
    return trail


@torch.no_grad()
def trail_descriptor_torch(points: torch.Tensor, valid: torch.Tensor, k: int, lexsort: bool, normalize: str,
                           ring_ids: Optional[torch.Tensor], fill: str, dedup: bool,
                           radius: Optional[float]) -> Tuple[torch.Tensor, torch.Tensor]:
    """Pure-torch TraIL on any device: (trail (N, K, k), row_valid (N, K)); arguments as `trail_descriptor`."""
    num_prop, num_pts = points.shape[:2]
    if dedup:
        valid = _distinct(points, valid)
    d2 = _pair_squared_distances(points, valid)  # (N, K, K)
    pair_ok = valid[:, :, None] & valid[:, None, :]
    pair_ok &= ~torch.eye(num_pts, dtype=torch.bool, device=points.device)
    if ring_ids is not None:
        rings = ring_ids.to(points.device)
        pair_ok &= rings[:, :, None] == rings[:, None, :]
    d2.masked_fill_(~pair_ok, float("inf"))
    taken = min(k, max(num_pts - 1, 0))
    nearest = torch.sort(d2, dim=-1).values[..., :taken]  # (N, K, taken) ascending, +inf = missing
    if taken < k:
        pad = nearest.new_full((num_prop, num_pts, k - taken), float("inf"))
        nearest = torch.cat([nearest, pad], dim=-1)
    # sqrt in float64, then rounded: the correctly rounded float32 sqrt (torch's CPU float32 sqrt is not)
    trail = _fill_missing(nearest.to(torch.float64).sqrt_().to(points.dtype), fill)
    trail = trail.masked_fill(~valid[..., None], 0.0)
    trail = _normalise(trail, normalize, radius)
    if lexsort:
        return _lexsort_rows(trail, valid)
    return trail, valid


# ----------------------------------------------------------------------------------------------- numba path
@njit(cache=True)
def _proposal_points(points: np.ndarray, valid_in: np.ndarray, n: int, dedup: bool, valid: np.ndarray,
                     xyz: np.ndarray) -> int:
    """Valid (deduplicated) points of proposal n into valid (K,), centred coordinates into xyz (3, K).

    Returns the number of valid points.
    """
    num_pts = valid.shape[0]
    first = -1
    used = 0
    for i in range(num_pts):
        ok = valid_in[n, i]
        if ok and dedup:
            for j in range(i):
                if (valid[j] and points[n, i, 0] == points[n, j, 0] and points[n, i, 1] == points[n, j, 1]
                        and points[n, i, 2] == points[n, j, 2]):
                    ok = False
                    break
        valid[i] = ok
        if ok:
            used += 1
            if first < 0:
                first = i
    if first < 0:
        return 0
    for c in range(3):
        for i in range(num_pts):
            xyz[c, i] = points[n, i, c] - points[n, first, c]
    return used


@njit(cache=True)
def _nearest_columns(xyz: np.ndarray, valid: np.ndarray, rings: np.ndarray, use_rings: bool, n: int,
                     best: np.ndarray, cur: np.ndarray) -> None:
    """best (k, K): column i = the ascending k smallest d^2 from point i to the other valid points (+inf pads).

    Each valid point j is merged into every row at once with a branch-free min/max insertion (a
    sorting network over the k slots), so equal values come out as a sort would give them.
    """
    num_pts = valid.shape[0]
    k = best.shape[0]
    inf = np.inf
    best[:, :] = inf
    x, y, z = xyz[0], xyz[1], xyz[2]
    seen = 0
    for j in range(num_pts):
        if not valid[j]:
            continue
        for i in range(num_pts):
            dx = x[i] - x[j]
            dy = y[i] - y[j]
            dz = z[i] - z[j]
            d2 = dx * dx
            d2 = d2 + dy * dy
            cur[i] = d2 + dz * dz  # rows of invalid points are computed too, and ignored later
        if use_rings:
            for i in range(num_pts):
                if rings[n, i] != rings[n, j]:
                    cur[i] = inf
        cur[j] = inf
        for t in range(min(k, seen + 1)):  # a row holds at most `seen` finite values so far
            slot = best[t]
            for i in range(num_pts):
                low = min(slot[i], cur[i])
                cur[i] = max(slot[i], cur[i])
                slot[i] = low
        seen += 1


@njit(cache=True)
def _row_less(rows: np.ndarray, a: int, b: int) -> bool:
    for c in range(rows.shape[1]):
        if rows[a, c] != rows[b, c]:
            return rows[a, c] < rows[b, c]
    return False


@njit(cache=True)
def _fill_rows(best: np.ndarray, valid: np.ndarray, fill_last: bool, rows: np.ndarray) -> None:
    """rows (K, k) = sqrt(best.T) for valid points, missing entries filled; invalid rows 0."""
    num_pts = valid.shape[0]
    k = best.shape[0]
    for i in range(num_pts):
        rows[i, :] = 0
        if not valid[i]:
            continue
        count = 0
        while count < k and best[count, i] < np.inf:
            rows[i, count] = np.sqrt(best[count, i])
            count += 1
        if fill_last and count > 0:
            for t in range(count, k):
                rows[i, t] = rows[i, count - 1]


@njit(cache=True)
def _normalise_rows(rows: np.ndarray, norm_code: int, inv_radius: np.ndarray) -> None:
    if norm_code == 1:
        scale = rows.max()
        if scale > 0:
            for i in range(rows.shape[0]):
                for t in range(rows.shape[1]):
                    rows[i, t] = rows[i, t] / scale
    elif norm_code == 2:
        for i in range(rows.shape[0]):
            for t in range(rows.shape[1]):
                rows[i, t] = rows[i, t] * inv_radius[0]


@njit(cache=True)
def _row_order(rows: np.ndarray, valid: np.ndarray, lexsort: bool, order: np.ndarray) -> int:
    """order[:used]: all rows (lexsort off) or the valid rows in stable lexicographic order; returns used."""
    used = 0
    for i in range(valid.shape[0]):
        if valid[i] or not lexsort:
            order[used] = i
            used += 1
    if lexsort:
        for a in range(1, used):  # stable insertion sort
            cur = order[a]
            pos = a
            while pos > 0 and _row_less(rows, cur, order[pos - 1]):
                order[pos] = order[pos - 1]
                pos -= 1
            order[pos] = cur
    return used


@njit(cache=True, nogil=True)
def _trail_kernel(points: np.ndarray, valid_in: np.ndarray, rings: np.ndarray, use_rings: bool, k: int,
                  fill_last: bool, lexsort: bool, norm_code: int, inv_radius: np.ndarray, dedup: bool,
                  out: np.ndarray, row_valid: np.ndarray) -> None:
    num_prop, num_pts = valid_in.shape
    valid = np.zeros(num_pts, dtype=np.bool_)
    xyz = np.zeros((3, num_pts), dtype=points.dtype)
    best = np.empty((k, num_pts), dtype=points.dtype)
    cur = np.empty(num_pts, dtype=points.dtype)
    rows = np.zeros((num_pts, k), dtype=points.dtype)
    order = np.empty(num_pts, dtype=np.int64)
    for n in range(num_prop):
        if _proposal_points(points, valid_in, n, dedup, valid, xyz) == 0:
            continue  # no valid point: all rows stay zero
        _nearest_columns(xyz, valid, rings, use_rings, n, best, cur)
        _fill_rows(best, valid, fill_last, rows)
        _normalise_rows(rows, norm_code, inv_radius)
        used = _row_order(rows, valid, lexsort, order)
        for r in range(used):
            out[n, r, :] = rows[order[r], :]
            row_valid[n, r] = valid[order[r]]


def _thread_pool(workers: int) -> ThreadPoolExecutor:
    """A pool of `workers` threads per process (the numba kernel runs without the GIL).

    Keyed by the process id too: a forked child (a DataLoader worker) inherits the pool object but not
    its threads, so it gets a pool of its own.
    """
    key = (os.getpid(), workers)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="trail")
    return _POOLS[key]


@torch.no_grad()
def trail_descriptor_numba(points: torch.Tensor, valid: torch.Tensor, k: int, lexsort: bool, normalize: str,
                           ring_ids: Optional[torch.Tensor], fill: str, dedup: bool,
                           radius: Optional[float]) -> Tuple[torch.Tensor, torch.Tensor]:
    """numba TraIL on CPU tensors: (trail (N, K, k), row_valid (N, K)); same values as the torch path."""
    pts = np.ascontiguousarray(points.detach().cpu().numpy())  # (N, K, 3)
    num_prop, num_pts = pts.shape[:2]
    use_rings = ring_ids is not None
    rings = (np.ascontiguousarray(ring_ids.cpu().numpy().astype(np.int64)) if use_rings
             else np.zeros((1, 1), dtype=np.int64))
    inv_radius = np.array([1.0 / float(radius) if normalize == "radius" else 1.0], dtype=pts.dtype)
    out = np.zeros((num_prop, num_pts, k), dtype=pts.dtype)
    row_valid = np.zeros((num_prop, num_pts), dtype=np.bool_)
    valid_np = np.ascontiguousarray(valid.cpu().numpy())

    def run(lo: int, hi: int) -> None:  # proposals [lo, hi); the kernel releases the GIL
        chunk_rings = rings[lo:hi] if use_rings else rings
        _trail_kernel(pts[lo:hi], valid_np[lo:hi], chunk_rings, use_rings, int(k), fill == "last", bool(lexsort),
                      _NORM_CODE[normalize], inv_radius, bool(dedup), out[lo:hi], row_valid[lo:hi])

    workers = max(1, min(torch.get_num_threads(), num_prop // _MIN_PROPOSALS_PER_THREAD))
    if workers == 1:
        run(0, num_prop)
    else:
        bounds = np.linspace(0, num_prop, workers + 1).astype(np.int64)
        list(_thread_pool(workers).map(run, bounds[:-1].tolist(), bounds[1:].tolist()))
    return torch.from_numpy(out), torch.from_numpy(row_valid)


# ----------------------------------------------------------------------------------------------- public API
def trail_descriptor(points: torch.Tensor, mask: Optional[torch.Tensor] = None, k: int = 7, lexsort: bool = True,
                     normalize: str = "none", ring_ids: Optional[torch.Tensor] = None,
                     out_size: Optional[Sequence[int]] = None, *, fill: str = "last", dedup: bool = True,
                     radius: Optional[float] = None, resize_valid_rows: bool = True, return_mask: bool = False,
                     with_weights: bool = False, collapse_tol: float = 1e-4,
                     backend: str = "auto") -> Union[torch.Tensor, Tuple[torch.Tensor, torch.Tensor]]:
    """TraIL = PDD(k) of each proposal: points (N, K, 3), mask (N, K) bool -> (N, K, k) (see the module docstring).

    k: neighbours per row; lexsort: lexicographic row order (False keeps rows point-aligned);
    normalize: 'none' | 'proposal_max' | 'radius' (with `radius`); ring_ids (N, K) int: R-TraIL;
    out_size (H, W): resize the result with `resize_trail` -> (N, H, W); with lexsort and
    `resize_valid_rows` (default) only the valid rows of each proposal are stretched to H (the paper's
    "TraIL matrices of different sizes scaled to a fixed size"), otherwise all K rows are resized.
    fill: 'last' | 'zero' for missing neighbours; dedup: drop exact coordinate repeats;
    return_mask: also return the (N, K) validity of the (unresized) rows; with_weights: the weighted PDD
    of `collapse_rows` (N, K, 1 + k): weights in column 0, rows within `collapse_tol` merged, lexsorted on
    the distance columns (off: groups in order of their first point); backend: 'auto' (numba on CPU,
    torch elsewhere) | 'numba' | 'torch'. float16/bfloat16 points are computed and returned in float32.
    """
    _check_inputs(points, mask, k, normalize, fill, ring_ids, radius, backend)
    valid = _valid_mask(points, mask)
    if backend == "numba":
        _numba.require("trail_descriptor")
    use_numba = backend == "numba" or (backend == "auto" and _numba.use_kernels(points.device))
    if use_numba and points.device.type != "cpu":
        raise ValueError(f"backend: 'numba' needs CPU tensors, got points on {points.device}")
    work = points if points.dtype in (torch.float32, torch.float64) else points.float()  # fp16/bf16: in float32
    if points.shape[0] == 0 or points.shape[1] == 0:
        trail = work.new_zeros(points.shape[:2] + (int(k),))
        row_valid = torch.zeros(points.shape[:2], dtype=torch.bool, device=points.device)
    else:
        run = trail_descriptor_numba if use_numba else trail_descriptor_torch
        sort_rows = lexsort and not with_weights
        trail, row_valid = run(work, valid, int(k), sort_rows, normalize, ring_ids, fill, dedup, radius)
    trail = trail.to(points.device)
    row_valid = row_valid.to(points.device)
    if with_weights:
        trail, row_valid = collapse_rows(trail, row_valid, collapse_tol)  # (N, K, 1 + k)
        if lexsort:
            order = _lexsort_order(trail[..., 1:], row_valid)
            trail = trail.gather(1, order[..., None].expand_as(trail))
            row_valid = row_valid.gather(1, order)
    if out_size is not None:
        counts = row_valid.sum(dim=1) if (lexsort and resize_valid_rows) else None
        trail = resize_trail(trail, out_size, counts=counts)
    return (trail, row_valid) if return_mask else trail


# ----------------------------------------------------------------------------------------------- resize
def _linear_weights(in_sizes: torch.Tensor, out_size: int, max_in: int, dtype: torch.dtype) -> torch.Tensor:
    """Interpolation matrices (N, out_size, max_in) of 1-D linear resizing with align_corners=False.

    Source coordinate of output j: (j + 0.5) * in / out - 0.5, clamped at 0 (as
    `torch.nn.functional.interpolate`); rows of a size-0 input are all zero.
    """
    device = in_sizes.device
    sizes = in_sizes.to(torch.float32)[:, None]  # (N, 1)
    dst = torch.arange(out_size, device=device, dtype=torch.float32)[None]  # (1, out)
    src = ((dst + 0.5) * (sizes / out_size) - 0.5).clamp_min(0.0)  # (N, out)
    low = src.floor().long()
    top = (in_sizes.long()[:, None] - 1).clamp_min(0)
    low = torch.minimum(low, top)
    high = torch.minimum(low + 1, top)
    frac = (src - low.to(torch.float32)).clamp(0.0, 1.0).to(dtype)
    weights = torch.zeros(in_sizes.shape[0], out_size, max_in, dtype=dtype, device=device)
    weights.scatter_add_(2, low[..., None], (1.0 - frac)[..., None])
    weights.scatter_add_(2, high[..., None], frac[..., None])
    return weights * (in_sizes > 0).to(dtype)[:, None, None]


def resize_trail(trail: torch.Tensor, size: Sequence[int], counts: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Bilinear resize (align_corners=False) of TraIL matrices (N, K, k) -> (N, H, W).

    Equals `F.interpolate(trail[:, None], size, mode='bilinear', align_corners=False)[:, 0]` and is the
    identity when (H, W) == (K, k). With `counts` (N,) only the first counts[n] rows of proposal n are
    resized to H (the valid rows of a lexsorted TraIL; a proposal with 0 rows gives zeros).
    """
    if not isinstance(trail, torch.Tensor) or trail.ndim != 3:
        got = tuple(trail.shape) if isinstance(trail, torch.Tensor) else type(trail).__name__
        raise ValueError(f"trail: expected a tensor of shape (N, K, k), got {got}")
    try:
        height, width = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"size: expected two positive ints (H, W), got {size!r}") from None
    if height < 1 or width < 1:
        raise ValueError(f"size: expected two positive ints (H, W), got {size!r}")
    num, rows, cols = trail.shape
    if counts is not None and (not isinstance(counts, torch.Tensor) or tuple(counts.shape) != (num,)):
        raise ValueError(f"counts: expected a tensor of shape ({num},), got {counts!r}")
    if counts is None and (height, width) == (rows, cols):
        return trail.clone()
    if rows == 0 or cols == 0:
        return trail.new_zeros((num, height, width))
    row_sizes = counts.to(trail.device) if counts is not None else torch.full((num,), rows, device=trail.device)
    row_w = _linear_weights(row_sizes.clamp(0, rows), height, rows, trail.dtype)  # (N, H, K)
    col_w = _linear_weights(torch.full((1,), cols, device=trail.device), width, cols, trail.dtype)[0]  # (W, k)
    return torch.matmul(torch.bmm(row_w, trail), col_w.t())  # (N, H, W)
