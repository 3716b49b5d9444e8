"""numba-compiled CPU kernels for rotated BEV boxes: OpenPCDet's overlap, exact intersection area, greedy NMS.

OpenPCDet's overlap (the default of `iou3d_nms_utils`) is `kernel_overlap`, in float32 on the per-box
tables of `kernel_overlap.box_table` (the torch path's own numbers); see that module for the semantics.

For the exact mode, boxes arrive as (N, 7) float64 arrays [x, y, z, dx, dy, dz, heading]. Their corners are
computed once per call; the intersection of two rotated rectangles is Sutherland-Hodgman clipping of box a's corners
by the four edges of box b (every clip emits convex combinations of polygon points, so the result
stays exact in float64 even for identical or touching boxes). A circumscribed-circle test skips pairs
that cannot touch, which is most pairs of a frame.
"""
from __future__ import annotations

import math

import numpy as np

from .._numba import njit
from .kernel_overlap import REACH

# Clipping a polygon of n vertices by one half-plane emits at most 2n vertices; 4 -> 64 bounds it.
_MAX_VERTS = 64


@njit(cache=True)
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


@njit(cache=True)
def _bounds(corners: np.ndarray) -> np.ndarray:
    """(N, 4) axis-aligned bounds [x_min, x_max, y_min, y_max] of the corners (N, 4, 2)."""
    out = np.empty((corners.shape[0], 4))
    for i in range(corners.shape[0]):
        out[i, 0], out[i, 1] = corners[i, :, 0].min(), corners[i, :, 0].max()
        out[i, 2], out[i, 3] = corners[i, :, 1].min(), corners[i, :, 1].max()
    return out


@njit(cache=True, inline="always")
def _bounds_overlap_area(bounds: np.ndarray, i: int, j: int) -> float:
    """Overlap area of the axis-aligned bounds of boxes i and j: an upper bound of their intersection."""
    w = min(bounds[i, 1], bounds[j, 1]) - max(bounds[i, 0], bounds[j, 0])
    h = min(bounds[i, 3], bounds[j, 3]) - max(bounds[i, 2], bounds[j, 2])
    return max(w, 0.0) * max(h, 0.0)


@njit(cache=True)
def _circle_radius(boxes: np.ndarray) -> np.ndarray:
    """(N,) radius of each box's circumscribed BEV circle."""
    out = np.empty(boxes.shape[0])
    for i in range(boxes.shape[0]):
        out[i] = 0.5 * np.sqrt(boxes[i, 3] * boxes[i, 3] + boxes[i, 4] * boxes[i, 4])
    return out


@njit(cache=True, inline="always")
def _circles_meet(boxes_a: np.ndarray, i: int, ra: float, boxes_b: np.ndarray, j: int, rb: float) -> bool:
    """False when the circumscribed circles are disjoint (then the intersection area is exactly 0)."""
    dx, dy = boxes_a[i, 0] - boxes_b[j, 0], boxes_a[i, 1] - boxes_b[j, 1]
    return dx * dx + dy * dy < (ra + rb) * (ra + rb)


@njit(cache=True, inline="always")
def _height_overlap(boxes_a: np.ndarray, i: int, boxes_b: np.ndarray, j: int) -> float:
    top = min(boxes_a[i, 2] + 0.5 * boxes_a[i, 5], boxes_b[j, 2] + 0.5 * boxes_b[j, 5])
    bottom = max(boxes_a[i, 2] - 0.5 * boxes_a[i, 5], boxes_b[j, 2] - 0.5 * boxes_b[j, 5])
    return max(top - bottom, 0.0)


@njit(cache=True)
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


@njit(cache=True, inline="always")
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


@njit(cache=True)
def pair_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray, mode: int, out: np.ndarray) -> None:
    """Fill out (N, M), zero-initialised, with the `mode` value of every pair of boxes_a (N, 7), boxes_b (M, 7)."""
    corners_a, corners_b = _box_corners(boxes_a), _box_corners(boxes_b)
    radius_a, radius_b = _circle_radius(boxes_a), _circle_radius(boxes_b)
    buf_in, buf_out = np.empty((_MAX_VERTS, 2)), np.empty((_MAX_VERTS, 2))
    for i in range(boxes_a.shape[0]):
        for j in range(boxes_b.shape[0]):
            if _circles_meet(boxes_a, i, radius_a[i], boxes_b, j, radius_b[j]):
                out[i, j] = _pair_value(boxes_a, i, boxes_b, j, mode, corners_a, corners_b, buf_in, buf_out)


@njit(cache=True)
def pair_rows(boxes_a: np.ndarray, boxes_b: np.ndarray, mode: int, out: np.ndarray) -> None:
    """Fill out (N,), zero-initialised, with the `mode` value of row i of boxes_a with row i of boxes_b."""
    corners_a, corners_b = _box_corners(boxes_a), _box_corners(boxes_b)
    radius_a, radius_b = _circle_radius(boxes_a), _circle_radius(boxes_b)
    buf_in, buf_out = np.empty((_MAX_VERTS, 2)), np.empty((_MAX_VERTS, 2))
    for i in range(boxes_a.shape[0]):
        if _circles_meet(boxes_a, i, radius_a[i], boxes_b, i, radius_b[i]):
            out[i] = _pair_value(boxes_a, i, boxes_b, i, mode, corners_a, corners_b, buf_in, buf_out)


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def nms_rotated_sorted(boxes: np.ndarray, thresh: float, max_keep: int = -1) -> np.ndarray:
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
            if num_keep == max_keep:  # the first max_keep kept boxes depend only on earlier boxes
                break
            _suppress_from(i, thresh, boxes, radius, corners, bounds, removed, grid, buf_in, buf_out)
    return keep[:num_keep]


@njit(cache=True)
def nms_axis_aligned_sorted(boxes: np.ndarray, thresh, consts: np.ndarray, max_keep: int = -1) -> np.ndarray:
    """Greedy NMS with axis-aligned BEV IoU (heading ignored) over boxes (N, 7) sorted by score.

    OpenPCDet's `iou_normal` in the boxes' dtype (float32 for its kernel); consts = [0.5, EPS] in that
    dtype and thresh a scalar of it, so that no step is promoted to float64.
    """
    n = boxes.shape[0]
    half, eps = consts[0], consts[1]
    zero = consts[0] - consts[0]
    removed = np.zeros(n, dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    num_keep = 0
    for i in range(n):
        if removed[i]:
            continue
        keep[num_keep] = i
        num_keep += 1
        if num_keep == max_keep:  # the first max_keep kept boxes depend only on earlier boxes
            break
        ax0, ax1 = boxes[i, 0] - boxes[i, 3] * half, boxes[i, 0] + boxes[i, 3] * half
        ay0, ay1 = boxes[i, 1] - boxes[i, 4] * half, boxes[i, 1] + boxes[i, 4] * half
        area_i = boxes[i, 3] * boxes[i, 4]
        for j in range(i + 1, n):
            if removed[j]:
                continue
            w = min(ax1, boxes[j, 0] + boxes[j, 3] * half) - max(ax0, boxes[j, 0] - boxes[j, 3] * half)
            h = min(ay1, boxes[j, 1] + boxes[j, 4] * half) - max(ay0, boxes[j, 1] - boxes[j, 4] * half)
            inter = max(w, zero) * max(h, zero)
            if inter / max(area_i + boxes[j, 3] * boxes[j, 4] - inter, eps) > thresh:
                removed[j] = True
    return keep[:num_keep]


@njit(cache=True)
def greedy_scan_suppression(over_thresh: np.ndarray, max_keep: int = -1) -> np.ndarray:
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
        if num_keep == max_keep:  # the first max_keep kept boxes depend only on earlier boxes
            break
        for j in range(i + 1, n):
            if over_thresh[i, j]:
                removed[j] = True
    return keep[:num_keep]


# ------------------------------------------------------------------------------------------------------
# OpenPCDet's overlap (pcdet/ops/iou3d_nms/src/iou3d_cpu.cpp, box_overlap) in float32
# ------------------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _cross32(ox, oy, ax, ay, bx, by):
    """(a - o) x (b - o) as the kernel's cross(a, b, o)."""
    return (ax - ox) * (by - oy) - (bx - ox) * (ay - oy)


@njit(cache=True, inline="always")
def _in_box32(box: np.ndarray, table: np.ndarray, px, py) -> bool:
    """check_in_box2d: the point lies within MARGIN of the box (table holds cos/sin(-heading), limits)."""
    dx, dy = px - box[0], py - box[1]
    local_x = dx * table[8] + dy * (-table[9])
    local_y = dx * table[9] + dy * table[8]
    return abs(local_x) < table[10] and abs(local_y) < table[11]


@njit(cache=True)
def _crossings32(ta: np.ndarray, tb: np.ndarray, pts: np.ndarray) -> int:
    """Proper crossings of a's edges with b's (kernel order: a's edge i outer, b's edge j inner) into pts."""
    n = 0
    for i in range(4):
        p0x, p0y = ta[2 * i], ta[2 * i + 1]
        p1x, p1y = ta[2 * ((i + 1) % 4)], ta[2 * ((i + 1) % 4) + 1]
        for j in range(4):
            q0x, q0y = tb[2 * j], tb[2 * j + 1]
            q1x, q1y = tb[2 * ((j + 1) % 4)], tb[2 * ((j + 1) % 4) + 1]
            if not (min(p0x, p1x) <= max(q0x, q1x) and min(q0x, q1x) <= max(p0x, p1x)
                    and min(p0y, p1y) <= max(q0y, q1y) and min(q0y, q1y) <= max(p0y, p1y)):
                continue
            s1 = _cross32(p0x, p0y, q0x, q0y, p1x, p1y)
            s2 = _cross32(p0x, p0y, p1x, p1y, q1x, q1y)
            s3 = _cross32(q0x, q0y, p0x, p0y, q1x, q1y)
            s4 = _cross32(q0x, q0y, q1x, q1y, p1x, p1y)
            if not (s1 * s2 > 0 and s3 * s4 > 0):
                continue
            s5 = _cross32(p0x, p0y, q1x, q1y, p1x, p1y)
            if abs(s5 - s1) > np.float32(1e-8):
                pts[n, 0] = (s5 * q0x - s1 * q1x) / (s5 - s1)
                pts[n, 1] = (s5 * q0y - s1 * q1y) / (s5 - s1)
            else:
                a0, b0, c0 = p0y - p1y, p1x - p0x, p0x * p1y - p1x * p0y
                a1, b1, c1 = q0y - q1y, q1x - q0x, q0x * q1y - q1x * q0y
                det = a0 * b1 - a1 * b0
                pts[n, 0] = (b0 * c1 - b1 * c0) / det
                pts[n, 1] = (a1 * c0 - a0 * c1) / det
            n += 1
    return n


@njit(cache=True)
def kernel_overlap(box_a: np.ndarray, ta: np.ndarray, box_b: np.ndarray, tb: np.ndarray,
                   pts: np.ndarray, keys: np.ndarray) -> np.float32:
    """OpenPCDet's overlap area of boxes (7,) float32 with their tables (12,); pts (24, 2), keys (24,) scratch."""
    zero = np.float32(0.0)
    n = _crossings32(ta, tb, pts)
    for k in range(4):
        if _in_box32(box_a, ta, tb[2 * k], tb[2 * k + 1]):
            pts[n, 0], pts[n, 1] = tb[2 * k], tb[2 * k + 1]
            n += 1
        if _in_box32(box_b, tb, ta[2 * k], ta[2 * k + 1]):
            pts[n, 0], pts[n, 1] = ta[2 * k], ta[2 * k + 1]
            n += 1
    if n == 0:
        return zero
    sum_x, sum_y = zero, zero
    for s in range(n):
        sum_x += pts[s, 0]
        sum_y += pts[s, 1]
    centre_x, centre_y = sum_x / np.float32(n), sum_y / np.float32(n)
    for s in range(n):
        keys[s] = np.float32(math.atan2(float(pts[s, 1] - centre_y), float(pts[s, 0] - centre_x)))
    for s in range(1, n):  # stable insertion sort by angle (the kernel's bubble sort gives the same order)
        key, px, py = keys[s], pts[s, 0], pts[s, 1]
        t = s
        while t > 0 and keys[t - 1] > key:
            keys[t], pts[t, 0], pts[t, 1] = keys[t - 1], pts[t - 1, 0], pts[t - 1, 1]
            t -= 1
        keys[t], pts[t, 0], pts[t, 1] = key, px, py
    area = zero
    for s in range(n - 1):
        ux, uy = pts[s, 0] - pts[0, 0], pts[s, 1] - pts[0, 1]
        vx, vy = pts[s + 1, 0] - pts[0, 0], pts[s + 1, 1] - pts[0, 1]
        area += ux * vy - uy * vx
    return abs(area) / np.float32(2.0)


@njit(cache=True, inline="always")
def _may_overlap32(boxes_a: np.ndarray, i: int, boxes_b: np.ndarray, j: int) -> bool:
    """False when OpenPCDet's overlap is 0 for sure: disks grown by REACH apart, or an empty box."""
    if boxes_a[i, 3] <= 0 or boxes_a[i, 4] <= 0 or boxes_b[j, 3] <= 0 or boxes_b[j, 4] <= 0:
        return False
    ra = 0.5 * math.sqrt(float(boxes_a[i, 3]) ** 2 + float(boxes_a[i, 4]) ** 2)
    rb = 0.5 * math.sqrt(float(boxes_b[j, 3]) ** 2 + float(boxes_b[j, 4]) ** 2)
    dx, dy = float(boxes_a[i, 0]) - float(boxes_b[j, 0]), float(boxes_a[i, 1]) - float(boxes_b[j, 1])
    return dx * dx + dy * dy < (ra + rb + REACH) ** 2


@njit(cache=True)
def kernel_overlap_matrix(boxes_a: np.ndarray, ta: np.ndarray, boxes_b: np.ndarray, tb: np.ndarray,
                          out: np.ndarray) -> None:
    """out (N, M) float32, zero-initialised: OpenPCDet's overlap of boxes_a (N, 7) x boxes_b (M, 7)."""
    pts, keys = np.empty((24, 2), dtype=np.float32), np.empty(24, dtype=np.float32)
    for i in range(boxes_a.shape[0]):
        for j in range(boxes_b.shape[0]):
            if _may_overlap32(boxes_a, i, boxes_b, j):
                out[i, j] = kernel_overlap(boxes_a[i], ta[i], boxes_b[j], tb[j], pts, keys)


@njit(cache=True)
def kernel_overlap_rows(boxes_a: np.ndarray, ta: np.ndarray, boxes_b: np.ndarray, tb: np.ndarray,
                        out: np.ndarray) -> None:
    """out (N,) float32, zero-initialised: OpenPCDet's overlap of row i of boxes_a with row i of boxes_b."""
    pts, keys = np.empty((24, 2), dtype=np.float32), np.empty(24, dtype=np.float32)
    for i in range(boxes_a.shape[0]):
        if _may_overlap32(boxes_a, i, boxes_b, i):
            out[i] = kernel_overlap(boxes_a[i], ta[i], boxes_b[i], tb[i], pts, keys)


@njit(cache=True)
def _kernel_suppress_from(i: int, thresh, boxes: np.ndarray, table: np.ndarray, bounds: np.ndarray,
                          removed: np.ndarray, grid, pts: np.ndarray, keys: np.ndarray) -> None:
    """Mark every later box j with OpenPCDet's BEV IoU(i, j) > thresh (float32) as removed."""
    cx, cy, ny, order, sorted_keys = grid
    eps = np.float32(1e-8)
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
                if j <= i or removed[j] or not _may_overlap32(boxes, i, boxes, j):
                    continue
                area_j = boxes[j, 3] * boxes[j, 4]
                # the overlap's points lie in both boxes grown by MARGIN: their bounds' overlap (grown
                # further, bounds) caps it; when even that cap cannot pass thresh, j survives i
                w = min(bounds[i, 1], bounds[j, 1]) - max(bounds[i, 0], bounds[j, 0])
                h = min(bounds[i, 3], bounds[j, 3]) - max(bounds[i, 2], bounds[j, 2])
                cap = 1.001 * max(w, 0.0) * max(h, 0.0)
                if cap <= thresh * (float(area_i) + float(area_j) - cap) - 1e-9:
                    continue
                inter = kernel_overlap(boxes[i], table[i], boxes[j], table[j], pts, keys)
                if inter / max(area_i + area_j - inter, eps) > thresh:
                    removed[j] = True


@njit(cache=True)
def kernel_nms_sorted(boxes: np.ndarray, table: np.ndarray, thresh, max_keep: int = -1) -> np.ndarray:
    """Greedy rotated NMS with OpenPCDet's float32 BEV IoU over boxes (N, 7) float32 sorted by score.

    thresh is a float32 scalar; box j is dropped when IoU(kept box i, j) > thresh with i ranked first,
    as in OpenPCDet's nms_kernel (the overlap is evaluated with the higher-ranked box as box a).
    Returns the kept row indices (K,) int64 in order.
    """
    n = boxes.shape[0]
    removed = np.zeros(n, dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    if n == 0:
        return keep
    if thresh < 0:  # every IoU, 0 included, exceeds it: only the best box survives
        keep[0] = 0
        return keep[:1]
    bounds = np.empty((n, 4))
    radius = np.empty(n)
    for i in range(n):
        radius[i] = 0.5 * math.sqrt(float(boxes[i, 3]) ** 2 + float(boxes[i, 4]) ** 2)
        bounds[i, 0] = table[i, 0:8:2].min() - 0.015
        bounds[i, 1] = table[i, 0:8:2].max() + 0.015
        bounds[i, 2] = table[i, 1:8:2].min() - 0.015
        bounds[i, 3] = table[i, 1:8:2].max() + 0.015
    grid = _centre_grid(boxes.astype(np.float64), 2.0 * radius.max() + REACH + 1e-6)
    pts, keys = np.empty((24, 2), dtype=np.float32), np.empty(24, dtype=np.float32)
    num_keep = 0
    for i in range(n):
        if not removed[i]:
            keep[num_keep] = i
            num_keep += 1
            if num_keep == max_keep:  # the first max_keep kept boxes depend only on earlier boxes
                break
            _kernel_suppress_from(i, thresh, boxes, table, bounds, removed, grid, pts, keys)
    return keep[:num_keep]
