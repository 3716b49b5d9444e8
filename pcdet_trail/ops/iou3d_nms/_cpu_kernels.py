"""numba-compiled CPU kernels for rotated BEV boxes: exact intersection area and greedy NMS.

Boxes arrive as (N, 7) float64 arrays [x, y, z, dx, dy, dz, heading]. Their corners are computed once
per call; the intersection of two rotated rectangles is Sutherland-Hodgman clipping of box a's corners
by the four edges of box b (every clip emits convex combinations of polygon points, so the result
stays exact in float64 even for identical or touching boxes). A circumscribed-circle test skips pairs
that cannot touch, which is most pairs of a frame.
"""
from __future__ import annotations

import numba
import numpy as np

# Clipping a polygon of n vertices by one half-plane emits at most 2n vertices; 4 -> 64 bounds it.
_MAX_VERTS = 64


@numba.njit(cache=True)
def _box_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 4, 2) counter-clockwise BEV corners of boxes (N, 7)."""
    out = np.empty((boxes.shape[0], 4, 2))
    for i in range(boxes.shape[0]):
        cos_a, sin_a = np.cos(boxes[i, 6]), np.sin(boxes[i, 6])
        hx, hy = 0.5 * boxes[i, 3], 0.5 * boxes[i, 4]
        for k in range(4):
            lx = -hx if (k == 0 or k == 3) else hx
            ly = -hy if k < 2 else hy
            out[i, k, 0] = boxes[i, 0] + lx * cos_a - ly * sin_a
            out[i, k, 1] = boxes[i, 1] + lx * sin_a + ly * cos_a
    return out


@numba.njit(cache=True)
def _bounds(corners: np.ndarray) -> np.ndarray:
    """(N, 4) axis-aligned bounds [x_min, x_max, y_min, y_max] of the corners (N, 4, 2)."""
    out = np.empty((corners.shape[0], 4))
    for i in range(corners.shape[0]):
        out[i, 0], out[i, 1] = corners[i, :, 0].min(), corners[i, :, 0].max()
        out[i, 2], out[i, 3] = corners[i, :, 1].min(), corners[i, :, 1].max()
    return out


@numba.njit(cache=True, inline="always")
def _bounds_overlap_area(bounds: np.ndarray, i: int, j: int) -> float:
    """Overlap area of the axis-aligned bounds of boxes i and j: an upper bound of their intersection."""
    w = min(bounds[i, 1], bounds[j, 1]) - max(bounds[i, 0], bounds[j, 0])
    h = min(bounds[i, 3], bounds[j, 3]) - max(bounds[i, 2], bounds[j, 2])
    return max(w, 0.0) * max(h, 0.0)


@numba.njit(cache=True)
def _circle_radius(boxes: np.ndarray) -> np.ndarray:
    """(N,) radius of each box's circumscribed BEV circle."""
    out = np.empty(boxes.shape[0])
    for i in range(boxes.shape[0]):
        out[i] = 0.5 * np.sqrt(boxes[i, 3] * boxes[i, 3] + boxes[i, 4] * boxes[i, 4])
    return out


@numba.njit(cache=True, inline="always")
def _circles_meet(boxes_a: np.ndarray, i: int, ra: float, boxes_b: np.ndarray, j: int, rb: float) -> bool:
    """False when the circumscribed circles are disjoint (then the intersection area is exactly 0)."""
    dx, dy = boxes_a[i, 0] - boxes_b[j, 0], boxes_a[i, 1] - boxes_b[j, 1]
    return dx * dx + dy * dy < (ra + rb) * (ra + rb)


@numba.njit(cache=True, inline="always")
def _height_overlap(boxes_a: np.ndarray, i: int, boxes_b: np.ndarray, j: int) -> float:
    top = min(boxes_a[i, 2] + 0.5 * boxes_a[i, 5], boxes_b[j, 2] + 0.5 * boxes_b[j, 5])
    bottom = max(boxes_a[i, 2] - 0.5 * boxes_a[i, 5], boxes_b[j, 2] - 0.5 * boxes_b[j, 5])
    return max(top - bottom, 0.0)


@numba.njit(cache=True)
def _clip_area(corners_a: np.ndarray, i: int, corners_b: np.ndarray, j: int,
               buf_in: np.ndarray, buf_out: np.ndarray) -> float:
    """Area of quad corners_a[i] (4, 2) clipped by quad corners_b[j], both convex counter-clockwise."""
    n = 4
    for k in range(4):
        buf_in[k, 0] = corners_a[i, k, 0]
        buf_in[k, 1] = corners_a[i, k, 1]
    for e in range(4):
        e0x, e0y = corners_b[j, e, 0], corners_b[j, e, 1]
        ex = corners_b[j, (e + 1) % 4, 0] - e0x
        ey = corners_b[j, (e + 1) % 4, 1] - e0y
        m = 0
        for v in range(n):
            w = (v + 1) % n
            px, py = buf_in[v, 0], buf_in[v, 1]
            qx, qy = buf_in[w, 0], buf_in[w, 1]
            s_p = ex * (py - e0y) - ey * (px - e0x)  # >= 0: on the inner side of the edge
            s_q = ex * (qy - e0y) - ey * (qx - e0x)
            if s_p >= 0.0:
                buf_out[m, 0] = px
                buf_out[m, 1] = py
                m += 1
            if (s_p >= 0.0) != (s_q >= 0.0):
                t = s_p / (s_p - s_q)
                buf_out[m, 0] = px + t * (qx - px)
                buf_out[m, 1] = py + t * (qy - py)
                m += 1
        n = m
        if n == 0:
            return 0.0
        for k in range(n):
            buf_in[k, 0] = buf_out[k, 0]
            buf_in[k, 1] = buf_out[k, 1]
    x0, y0 = buf_in[0, 0], buf_in[0, 1]
    area2 = 0.0
    for v in range(1, n - 1):  # fan from vertex 0: no cancellation of large absolute coordinates
        area2 += (buf_in[v, 0] - x0) * (buf_in[v + 1, 1] - y0) - (buf_in[v + 1, 0] - x0) * (buf_in[v, 1] - y0)
    return abs(area2) * 0.5


# Modes of the pair kernels: what each output entry holds.
INTERSECTION, IOU_BEV, IOU_3D = 0, 1, 2


@numba.njit(cache=True, inline="always")
def _pair_value(boxes_a: np.ndarray, i: int, boxes_b: np.ndarray, j: int, mode: int, corners_a: np.ndarray,
                corners_b: np.ndarray, buf_in: np.ndarray, buf_out: np.ndarray) -> float:
    """Intersection area, BEV IoU (OpenPCDet: / max(union, 1e-8)) or 3D IoU (/ max(union, 1e-6)).

    A box with dx <= 0 or dy <= 0 (zero padding) is an empty rectangle: clipping by its zero-length
    edges would cut nothing away, so it is answered here.
    """
    if min(boxes_a[i, 3], boxes_a[i, 4], boxes_b[j, 3], boxes_b[j, 4]) <= 0.0:
        return 0.0
    height = _height_overlap(boxes_a, i, boxes_b, j) if mode == IOU_3D else 1.0
    if height <= 0.0:
        return 0.0
    inter = _clip_area(corners_a, i, corners_b, j, buf_in, buf_out)
    if mode == INTERSECTION:
        return inter
    if mode == IOU_BEV:
        union = boxes_a[i, 3] * boxes_a[i, 4] + boxes_b[j, 3] * boxes_b[j, 4] - inter
        return inter / max(union, 1e-8)
    overlap = inter * height
    union = boxes_a[i, 3] * boxes_a[i, 4] * boxes_a[i, 5] + boxes_b[j, 3] * boxes_b[j, 4] * boxes_b[j, 5] - overlap
    return overlap / max(union, 1e-6)


@numba.njit(cache=True)
def pair_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray, mode: int, out: np.ndarray) -> None:
    """Fill out (N, M), zero-initialised, with the `mode` value of every pair of boxes_a (N, 7), boxes_b (M, 7)."""
    corners_a, corners_b = _box_corners(boxes_a), _box_corners(boxes_b)
    radius_a, radius_b = _circle_radius(boxes_a), _circle_radius(boxes_b)
    buf_in, buf_out = np.empty((_MAX_VERTS, 2)), np.empty((_MAX_VERTS, 2))
    for i in range(boxes_a.shape[0]):
        for j in range(boxes_b.shape[0]):
            if _circles_meet(boxes_a, i, radius_a[i], boxes_b, j, radius_b[j]):
                out[i, j] = _pair_value(boxes_a, i, boxes_b, j, mode, corners_a, corners_b, buf_in, buf_out)


@numba.njit(cache=True)
def pair_rows(boxes_a: np.ndarray, boxes_b: np.ndarray, mode: int, out: np.ndarray) -> None:
    """Fill out (N,), zero-initialised, with the `mode` value of row i of boxes_a with row i of boxes_b."""
    corners_a, corners_b = _box_corners(boxes_a), _box_corners(boxes_b)
    radius_a, radius_b = _circle_radius(boxes_a), _circle_radius(boxes_b)
    buf_in, buf_out = np.empty((_MAX_VERTS, 2)), np.empty((_MAX_VERTS, 2))
    for i in range(boxes_a.shape[0]):
        if _circles_meet(boxes_a, i, radius_a[i], boxes_b, i, radius_b[i]):
            out[i] = _pair_value(boxes_a, i, boxes_b, i, mode, corners_a, corners_b, buf_in, buf_out)


@numba.njit(cache=True)
def _centre_grid(boxes: np.ndarray, cell: float):
    """A BEV grid over the box centres: (cell x, cell y, ny, members sorted by cell key, sorted keys)."""
    n = boxes.shape[0]
    x_min, y_min = boxes[:, 0].min(), boxes[:, 1].min()
    ny = np.int64((boxes[:, 1].max() - y_min) / cell) + 1
    cx = np.empty(n, dtype=np.int64)
    cy = np.empty(n, dtype=np.int64)
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        cx[i] = np.int64((boxes[i, 0] - x_min) / cell)
        cy[i] = np.int64((boxes[i, 1] - y_min) / cell)
        keys[i] = cx[i] * ny + cy[i]
    order = np.argsort(keys)
    return cx, cy, ny, order, keys[order]


@numba.njit(cache=True)
def _suppress_from(i: int, thresh: float, boxes: np.ndarray, radius: np.ndarray, corners: np.ndarray,
                   bounds: np.ndarray, removed: np.ndarray, grid, buf_in: np.ndarray, buf_out: np.ndarray) -> None:
    """Mark every later box j > i with BEV IoU(i, j) > thresh as removed, visiting only grid neighbours."""
    cx, cy, ny, order, sorted_keys = grid
    area_i = boxes[i, 3] * boxes[i, 4]
    for gx in range(cx[i] - 1, cx[i] + 2):
        for gy in range(cy[i] - 1, cy[i] + 2):
            if gy < 0 or gy >= ny:
                continue
            key = gx * ny + gy
            s = np.searchsorted(sorted_keys, key)
            while s < sorted_keys.shape[0] and sorted_keys[s] == key:
                j = order[s]
                s += 1
                if j <= i or removed[j] or not _circles_meet(boxes, i, radius[i], boxes, j, radius[j]):
                    continue
                area_j = boxes[j, 3] * boxes[j, 4]
                # IoU grows with the intersection, so an upper bound of it that cannot exceed thresh
                # proves j survives i without clipping (bounds: the smaller area, the boxes' extents).
                bound = min(area_i, area_j, _bounds_overlap_area(bounds, i, j))
                if bound <= thresh * max(area_i + area_j - bound, 1e-8):
                    continue
                inter = _clip_area(corners, i, corners, j, buf_in, buf_out)
                if inter / max(area_i + area_j - inter, 1e-8) > thresh:
                    removed[j] = True


@numba.njit(cache=True)
def nms_rotated_sorted(boxes: np.ndarray, thresh: float) -> np.ndarray:
    """Greedy rotated-BEV NMS over boxes (N, 7) already sorted by descending score.

    A box is dropped when its BEV IoU with an earlier kept box is > thresh (OpenPCDet's rule).
    Candidates come from a grid over the centres with a cell of the largest circle diameter, so
    boxes whose circumscribed circles meet always lie in neighbouring cells.
    Returns the kept row indices (K,) int64 in order.
    """
    n = boxes.shape[0]
    removed = np.zeros(n, dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    if n == 0:
        return keep
    corners, radius = _box_corners(boxes), _circle_radius(boxes)
    bounds = _bounds(corners)
    grid = _centre_grid(boxes, 2.0 * radius.max() + 1e-6)
    buf_in, buf_out = np.empty((_MAX_VERTS, 2)), np.empty((_MAX_VERTS, 2))
    num_keep = 0
    for i in range(n):
        if not removed[i]:
            keep[num_keep] = i
            num_keep += 1
            _suppress_from(i, thresh, boxes, radius, corners, bounds, removed, grid, buf_in, buf_out)
    return keep[:num_keep]


@numba.njit(cache=True)
def nms_axis_aligned_sorted(boxes: np.ndarray, thresh: float) -> np.ndarray:
    """Greedy NMS with axis-aligned BEV IoU (heading ignored) over boxes (N, 7) sorted by score."""
    n = boxes.shape[0]
    removed = np.zeros(n, dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    num_keep = 0
    for i in range(n):
        if removed[i]:
            continue
        keep[num_keep] = i
        num_keep += 1
        ax0, ax1 = boxes[i, 0] - 0.5 * boxes[i, 3], boxes[i, 0] + 0.5 * boxes[i, 3]
        ay0, ay1 = boxes[i, 1] - 0.5 * boxes[i, 4], boxes[i, 1] + 0.5 * boxes[i, 4]
        area_i = boxes[i, 3] * boxes[i, 4]
        for j in range(i + 1, n):
            if removed[j]:
                continue
            w = min(ax1, boxes[j, 0] + 0.5 * boxes[j, 3]) - max(ax0, boxes[j, 0] - 0.5 * boxes[j, 3])
            h = min(ay1, boxes[j, 1] + 0.5 * boxes[j, 4]) - max(ay0, boxes[j, 1] - 0.5 * boxes[j, 4])
            inter = max(w, 0.0) * max(h, 0.0)
            union = max(area_i + boxes[j, 3] * boxes[j, 4] - inter, 1e-8)
            if inter / union > thresh:
                removed[j] = True
    return keep[:num_keep]


@numba.njit(cache=True)
def greedy_scan_suppression(over_thresh: np.ndarray) -> np.ndarray:
    """Greedy keep list from a precomputed (N, N) bool matrix `IoU > thresh` of score-sorted boxes.

    This is the host-side scan of OpenPCDet's CUDA NMS; the CUDA path computes the matrix on the GPU.
    """
    n = over_thresh.shape[0]
    removed = np.zeros(n, dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    num_keep = 0
    for i in range(n):
        if removed[i]:
            continue
        keep[num_keep] = i
        num_keep += 1
        for j in range(i + 1, n):
            if over_thresh[i, j]:
                removed[j] = True
    return keep[:num_keep]
