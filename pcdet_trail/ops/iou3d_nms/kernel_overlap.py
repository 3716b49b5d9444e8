"""Rotated BEV overlap area as OpenPCDet's kernels compute it, vectorised in torch (any device).

OpenPCDet's `box_overlap` (`pcdet/ops/iou3d_nms/src/iou3d_cpu.cpp` and `iou3d_nms_kernel.cu`), in float32:

* corners: `centre -/+ d/2` per axis, rotated about the centre by the heading;
* polygon points: every proper crossing of an edge of box a with an edge of box b (both cross products
  strictly non-zero and of opposite sign, after an axis-aligned bounding test of the two segments),
  followed, corner by corner, by b's corner k if it lies in box a and a's corner k if it lies in box b,
  where "in" means `|local x| < dx/2 + MARGIN` and `|local y| < dy/2 + MARGIN` with MARGIN = 1e-2;
* the points sorted by their angle about their mean (a stable sort), area by a fan from the first point.

So a corner up to 1 cm outside the other box counts as inside: the overlap of two boxes whose corners
lie just outside each other is larger than the exact one (on random pedestrian-size pairs the IoUs
differ by up to ~1e-2, on car-size ones by ~3e-3).
The per-box part (corners, cos/sin of -heading, the margin limits) is `box_table`; the numba CPU kernel
reads the same table, so both paths start from the same float32 numbers.
"""
from __future__ import annotations

import torch

MARGIN = 1e-2  # OpenPCDet's check_in_box2d margin (metres)
LINE_EPS = 1e-8  # OpenPCDet's EPS: below it the crossing falls back to the line-equation formula
# A pair can only have a non-zero overlap when its centres are closer than the sum of its circumscribed
# radii plus this much (each box grown by MARGIN on every side: radius + MARGIN * sqrt(2) < radius + 0.015).
REACH = 0.03
PAIR_CHUNK = 8192
_NUM_SLOTS = 24  # 16 edge crossings + 8 corners


def _cos_sin(angle: torch.Tensor):
    """float32 cos and sin of float32 angles via float64 maths, rounded: the same bits on every device.

    OpenPCDet's CPU kernel calls libm's cosf/sinf, which agree with this to an ulp (as do torch's float32
    cos/sin and CUDA's cosf); an ulp in a corner moves the IoU by ~1e-6."""
    wide = angle.double()
    return torch.cos(wide).float(), torch.sin(wide).float()


def box_table(boxes: torch.Tensor) -> torch.Tensor:
    """(N, 12) float32 per-box table of boxes (N, 7+): OpenPCDet's corners (4 x 2, counter-clockwise),
    cos(-heading), sin(-heading), dx/2 + MARGIN, dy/2 + MARGIN."""
    b = boxes[:, :7].float()
    x, y, heading = b[:, 0], b[:, 1], b[:, 6]
    half_x, half_y = b[:, 3] / 2, b[:, 4] / 2
    cos_h, sin_h = _cos_sin(heading)
    xs = torch.stack((x - half_x, x + half_x, x + half_x, x - half_x), dim=1)  # (N, 4) axis-aligned corners
    ys = torch.stack((y - half_y, y - half_y, y + half_y, y + half_y), dim=1)
    ex, ey = xs - x[:, None], ys - y[:, None]  # offsets from the centre, rounded as the kernel's
    corner_x = (ex * cos_h[:, None] + ey * (-sin_h)[:, None]) + x[:, None]
    corner_y = (ex * sin_h[:, None] + ey * cos_h[:, None]) + y[:, None]
    margin = torch.tensor(MARGIN, dtype=torch.float32, device=b.device)
    return torch.cat((torch.stack((corner_x, corner_y), dim=2).reshape(-1, 8),
                      torch.stack((*_cos_sin(-heading), half_x + margin, half_y + margin),
                                  dim=1)), dim=1)


def _cross(ox, oy, ax, ay, bx, by):
    """(a - o) x (b - o), evaluated as the kernel's cross(a, b, o)."""
    return (ax - ox) * (by - oy) - (bx - ox) * (ay - oy)


def _edge_crossings(corners_a: torch.Tensor, corners_b: torch.Tensor):
    """Proper crossings of the edges of a (P, 4, 2) with those of b: points (P, 16, 2), valid (P, 16).

    Slot i * 4 + j holds edge i of a (corner i -> i+1) against edge j of b, the kernel's loop order.
    """
    p0, p1 = corners_a[:, :, None, :], corners_a.roll(-1, dims=1)[:, :, None, :]  # (P, 4, 1, 2)
    q0, q1 = corners_b[:, None, :, :], corners_b.roll(-1, dims=1)[:, None, :, :]  # (P, 1, 4, 2)
    p0x, p0y, p1x, p1y = p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1]
    q0x, q0y, q1x, q1y = q0[..., 0], q0[..., 1], q1[..., 0], q1[..., 1]
    boxes_meet = ((torch.minimum(p0x, p1x) <= torch.maximum(q0x, q1x))
                  & (torch.minimum(q0x, q1x) <= torch.maximum(p0x, p1x))
                  & (torch.minimum(p0y, p1y) <= torch.maximum(q0y, q1y))
                  & (torch.minimum(q0y, q1y) <= torch.maximum(p0y, p1y)))  # (P, 4, 4)
    s1 = _cross(p0x, p0y, q0x, q0y, p1x, p1y)
    s2 = _cross(p0x, p0y, p1x, p1y, q1x, q1y)
    s3 = _cross(q0x, q0y, p0x, p0y, q1x, q1y)
    s4 = _cross(q0x, q0y, q1x, q1y, p1x, p1y)
    valid = boxes_meet & (s1 * s2 > 0) & (s3 * s4 > 0)
    s5 = _cross(p0x, p0y, q1x, q1y, p1x, p1y)
    denom = s5 - s1
    by_area = torch.abs(denom) > LINE_EPS
    safe = torch.where(by_area, denom, torch.ones_like(denom))
    area_x, area_y = (s5 * q0x - s1 * q1x) / safe, (s5 * q0y - s1 * q1y) / safe
    # nearly parallel: intersection of the two line equations a*x + b*y + c = 0
    a0, b0, c0 = p0y - p1y, p1x - p0x, p0x * p1y - p1x * p0y
    a1, b1, c1 = q0y - q1y, q1x - q0x, q0x * q1y - q1x * q0y
    det = a0 * b1 - a1 * b0
    det = torch.where(valid & ~by_area, det, torch.ones_like(det))
    line_x, line_y = (b0 * c1 - b1 * c0) / det, (a1 * c0 - a0 * c1) / det
    points = torch.stack((torch.where(by_area, area_x, line_x), torch.where(by_area, area_y, line_y)), dim=-1)
    return points.reshape(-1, 16, 2), valid.reshape(-1, 16)


def _inside(points: torch.Tensor, boxes: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """(P, 4) whether points (P, 4, 2) lie within MARGIN of the boxes (P, 7) (OpenPCDet's check_in_box2d)."""
    dx, dy = points[..., 0] - boxes[:, 0:1], points[..., 1] - boxes[:, 1:2]
    cos_n, sin_n = table[:, 8:9], table[:, 9:10]
    local_x = dx * cos_n + dy * (-sin_n)
    local_y = dx * sin_n + dy * cos_n
    return (torch.abs(local_x) < table[:, 10:11]) & (torch.abs(local_y) < table[:, 11:12])


def pair_overlap(boxes_a: torch.Tensor, table_a: torch.Tensor, boxes_b: torch.Tensor,
                 table_b: torch.Tensor) -> torch.Tensor:
    """OpenPCDet's overlap area (P,) float32 of row-paired boxes (P, 7) with their tables (P, 12)."""
    a, b = boxes_a[:, :7].float(), boxes_b[:, :7].float()
    corners_a, corners_b = table_a[:, :8].reshape(-1, 4, 2), table_b[:, :8].reshape(-1, 4, 2)
    cross_pts, cross_ok = _edge_crossings(corners_a, corners_b)
    b_in_a, a_in_b = _inside(corners_b, a, table_a), _inside(corners_a, b, table_b)  # (P, 4)
    corner_pts = torch.stack((corners_b, corners_a), dim=2).reshape(-1, 8, 2)  # b0, a0, b1, a1, ...
    corner_ok = torch.stack((b_in_a, a_in_b), dim=2).reshape(-1, 8)
    pts = torch.cat((cross_pts, corner_pts), dim=1)  # (P, 24, 2) in the kernel's order
    ok = torch.cat((cross_ok, corner_ok), dim=1)  # (P, 24)
    zero = pts.new_zeros(())
    sum_x, sum_y = pts.new_zeros(pts.shape[0]), pts.new_zeros(pts.shape[0])
    for s in range(_NUM_SLOTS):  # sequential float32 sums, in the kernel's order
        sum_x = sum_x + torch.where(ok[:, s], pts[:, s, 0], zero)
        sum_y = sum_y + torch.where(ok[:, s], pts[:, s, 1], zero)
    count = ok.sum(dim=1)
    count_f = count.clamp(min=1).float()
    centre_x, centre_y = sum_x / count_f, sum_y / count_f
    # sort keys: atan2 of the float32 offsets, evaluated in float64 and rounded (the same on every device)
    angle = torch.atan2((pts[..., 1] - centre_y[:, None]).double(), (pts[..., 0] - centre_x[:, None]).double()).float()
    angle = torch.where(ok, angle, torch.full_like(angle, float("inf")))
    order = torch.sort(angle, dim=1, stable=True).indices  # the kernel's bubble sort is stable too
    sorted_pts = torch.gather(pts, 1, order[..., None].expand(-1, -1, 2))  # valid points first
    first_x, first_y = sorted_pts[:, 0, 0], sorted_pts[:, 0, 1]
    area = pts.new_zeros(pts.shape[0])
    for k in range(_NUM_SLOTS - 1):
        ux, uy = sorted_pts[:, k, 0] - first_x, sorted_pts[:, k, 1] - first_y
        vx, vy = sorted_pts[:, k + 1, 0] - first_x, sorted_pts[:, k + 1, 1] - first_y
        area = area + torch.where(k + 1 < count, ux * vy - uy * vx, zero)
    return torch.abs(area) / 2


def candidates_near(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, M) bool: pairs that can have a non-zero overlap (disks grown by REACH meet, both have an area)."""
    radius_a = 0.5 * torch.sqrt(a[:, 3] ** 2 + a[:, 4] ** 2)  # (N,)
    radius_b = 0.5 * torch.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2)  # (M,)
    dist2 = (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2
    near = dist2 < (radius_a[:, None] + radius_b[None, :] + REACH) ** 2
    return near & ((a[:, 3] > 0) & (a[:, 4] > 0))[:, None] & ((b[:, 3] > 0) & (b[:, 4] > 0))[None, :]


def overlap_matrix(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """OpenPCDet's overlap areas (N, M) float32 of boxes_a (N, 7+) and boxes_b (M, 7+), on their device.

    Boxes with dx <= 0 or dy <= 0 (zero padding) overlap nothing.
    """
    a, b = boxes_a[:, :7].float(), boxes_b[:, :7].float()
    out = a.new_zeros(a.shape[0], b.shape[0])
    if out.numel() == 0:
        return out
    table_a, table_b = box_table(a), box_table(b)
    ia, ib = torch.nonzero(candidates_near(a, b), as_tuple=True)  # (Q,), (Q,)
    for start in range(0, ia.numel(), PAIR_CHUNK):
        sa, sb = ia[start:start + PAIR_CHUNK], ib[start:start + PAIR_CHUNK]
        out[sa, sb] = pair_overlap(a[sa], table_a[sa], b[sb], table_b[sb])
    return out


def nms_over_thresh(boxes: torch.Tensor, thresh: float, row_chunk: int = 1024) -> torch.Tensor:
    """(N, N) bool, True at (i, j), j > i, where OpenPCDet's float32 BEV IoU of box i (as box a) with box j
    is > thresh; boxes (N, 7+) sorted by score. The matrix OpenPCDet's nms_kernel builds, on boxes' device.

    Only pairs that may pass are clipped: near pairs whose cap (the overlap of the boxes' bounds grown
    beyond MARGIN, which bounds the kernel's overlap) leaves an IoU above thresh possible.
    """
    b = boxes[:, :7].float()
    n = b.shape[0]
    over = torch.zeros((n, n), dtype=torch.bool, device=b.device)
    if n == 0 or thresh < 0:  # with thresh < 0 every IoU (0 included) passes
        return over if n == 0 else torch.ones_like(over).triu(1)
    table = box_table(b)
    xs, ys = table[:, 0:8:2].double(), table[:, 1:8:2].double()
    low_x, high_x = xs.min(dim=1).values - 0.015, xs.max(dim=1).values + 0.015
    low_y, high_y = ys.min(dim=1).values - 0.015, ys.max(dim=1).values + 0.015
    area = b[:, 3] * b[:, 4]  # (N,) float32
    limit = torch.tensor(thresh, dtype=torch.float32, device=b.device)
    cols = torch.arange(n, device=b.device)
    for start in range(0, n, row_chunk):
        stop = min(start + row_chunk, n)
        near = candidates_near(b[start:stop], b) & (cols[None, :] > cols[start:stop, None])
        i, j = torch.nonzero(near, as_tuple=True)
        i = i + start
        w = (torch.minimum(high_x[i], high_x[j]) - torch.maximum(low_x[i], low_x[j])).clamp(min=0)
        h = (torch.minimum(high_y[i], high_y[j]) - torch.maximum(low_y[i], low_y[j])).clamp(min=0)
        cap = 1.001 * w * h
        possible = cap > thresh * (area[i].double() + area[j].double() - cap) - 1e-9
        i, j = i[possible], j[possible]
        for p in range(0, i.numel(), PAIR_CHUNK):
            si, sj = i[p:p + PAIR_CHUNK], j[p:p + PAIR_CHUNK]
            inter = pair_overlap(b[si], table[si], b[sj], table[sj])
            passed = inter / torch.clamp(area[si] + area[sj] - inter, min=1e-8) > limit
            over[si[passed], sj[passed]] = True
    return over


def paired_overlap(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """OpenPCDet's overlap areas (P,) float32 of row-paired boxes (P, 7+)."""
    a, b = boxes_a[:, :7].float(), boxes_b[:, :7].float()
    out = a.new_zeros(a.shape[0])
    radius_a = 0.5 * torch.sqrt(a[:, 3] ** 2 + a[:, 4] ** 2)
    radius_b = 0.5 * torch.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2)
    dist2 = (a[:, 0] - b[:, 0]) ** 2 + (a[:, 1] - b[:, 1]) ** 2
    near = (dist2 < (radius_a + radius_b + REACH) ** 2) & (a[:, 3] > 0) & (a[:, 4] > 0) & (b[:, 3] > 0) & (b[:, 4] > 0)
    idx = torch.nonzero(near).squeeze(1)
    for start in range(0, idx.numel(), PAIR_CHUNK):
        rows = idx[start:start + PAIR_CHUNK]
        out[rows] = pair_overlap(a[rows], box_table(a[rows]), b[rows], box_table(b[rows]))
    return out
