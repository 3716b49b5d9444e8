"""Vectorised torch geometry of rotated BEV rectangles (the device path: CUDA, or CPU as a reference).

Same algorithm as the numba kernels (Sutherland-Hodgman clipping of box a's corners by the four edges
of box b) for all candidate pairs at once. Corners are taken relative to box a's centre, which keeps
float32 accurate at KITTI ranges; pairs whose circumscribed circles are disjoint are skipped, and the
rest are processed in chunks to keep temporaries small.
"""
from __future__ import annotations

import torch

PAIR_CHUNK = 8192


def bev_corners(boxes_bev: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """Counter-clockwise corners (P, 4, 2) of boxes (P, 5) [x, y, dx, dy, heading], shifted by -origin (P, 2)."""
    signs = boxes_bev.new_tensor([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])  # (4, 2)
    local = signs[None] * boxes_bev[:, None, 2:4]  # (P, 4, 2)
    cos_a, sin_a = torch.cos(boxes_bev[:, 4:5]), torch.sin(boxes_bev[:, 4:5])  # (P, 1)
    x = local[..., 0] * cos_a - local[..., 1] * sin_a
    y = local[..., 0] * sin_a + local[..., 1] * cos_a
    centre = boxes_bev[:, 0:2] - origin  # (P, 2)
    return torch.stack((x + centre[:, 0:1], y + centre[:, 1:2]), dim=-1)


def _clip_by_edge(poly: torch.Tensor, count: torch.Tensor, e0: torch.Tensor, e1: torch.Tensor):
    """Clip polygons poly (P, K, 2) with `count` (P,) valid vertices by the half-plane left of e0 -> e1 (P, 2).

    Returns the clipped polygons (P, K', 2) and their vertex counts (P,).
    """
    num, width = poly.shape[0], poly.shape[1]
    slot = torch.arange(width, device=poly.device)  # (K,)
    valid = slot[None] < count[:, None]  # (P, K)
    nxt_idx = torch.where(slot[None] + 1 < count[:, None], slot[None] + 1, torch.zeros_like(valid, dtype=torch.long))
    nxt = torch.gather(poly, 1, nxt_idx[..., None].expand(-1, -1, 2))  # (P, K, 2)
    edge = (e1 - e0)[:, None]  # (P, 1, 2)
    side_cur = edge[..., 0] * (poly[..., 1] - e0[:, None, 1]) - edge[..., 1] * (poly[..., 0] - e0[:, None, 0])
    side_nxt = edge[..., 0] * (nxt[..., 1] - e0[:, None, 1]) - edge[..., 1] * (nxt[..., 0] - e0[:, None, 0])
    in_cur, in_nxt = side_cur >= 0, side_nxt >= 0
    crossing = (in_cur != in_nxt) & valid
    t = side_cur / torch.where(crossing, side_cur - side_nxt, torch.ones_like(side_cur))
    cross_pt = poly + t[..., None] * (nxt - poly)  # (P, K, 2)
    cand = torch.stack((poly, cross_pt), dim=2).reshape(num, 2 * width, 2)  # vertex then crossing
    keep = torch.stack((in_cur & valid, crossing), dim=2).reshape(num, 2 * width)
    new_count = keep.sum(dim=1)
    new_width = max(int(new_count.max()), 1) if num > 0 else 1
    target = torch.where(keep, keep.long().cumsum(dim=1) - 1, torch.full_like(keep, new_width, dtype=torch.long))
    out = poly.new_zeros(num, new_width + 1, 2)  # last column collects the dropped candidates
    out.scatter_(1, target[..., None].expand(-1, -1, 2), cand)
    return out[:, :new_width], new_count


def _polygon_area(poly: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """Shoelace area (P,) of polygons poly (P, K, 2) with `count` valid vertices each."""
    width = poly.shape[1]
    slot = torch.arange(width, device=poly.device)
    valid = slot[None] < count[:, None]
    nxt_idx = torch.where(slot[None] + 1 < count[:, None], slot[None] + 1, torch.zeros_like(valid, dtype=torch.long))
    nxt = torch.gather(poly, 1, nxt_idx[..., None].expand(-1, -1, 2))
    cross = poly[..., 0] * nxt[..., 1] - nxt[..., 0] * poly[..., 1]
    return 0.5 * torch.where(valid, cross, torch.zeros_like(cross)).sum(dim=1).abs()


def quad_intersection_area(quad_a: torch.Tensor, quad_b: torch.Tensor) -> torch.Tensor:
    """Intersection area (P,) of convex counter-clockwise quads quad_a, quad_b (P, 4, 2)."""
    poly = quad_a
    count = torch.full((quad_a.shape[0],), 4, dtype=torch.long, device=quad_a.device)
    for e in range(4):  # four clip edges, not a loop over boxes
        poly, count = _clip_by_edge(poly, count, quad_b[:, e], quad_b[:, (e + 1) % 4])
    return _polygon_area(poly, count)


def _has_area(boxes_bev: torch.Tensor) -> torch.Tensor:
    """(P,) False for boxes with dx <= 0 or dy <= 0 (zero padding): empty rectangles, whose zero-length
    edges would clip nothing away."""
    return (boxes_bev[:, 2] > 0) & (boxes_bev[:, 3] > 0)


def paired_intersection_area(bev_a: torch.Tensor, bev_b: torch.Tensor) -> torch.Tensor:
    """Intersection area (P,) of row-paired boxes bev_a, bev_b (P, 5) [x, y, dx, dy, heading]."""
    out = bev_a.new_zeros(bev_a.shape[0])
    radius_a = 0.5 * torch.linalg.norm(bev_a[:, 2:4], dim=1)
    radius_b = 0.5 * torch.linalg.norm(bev_b[:, 2:4], dim=1)
    dist2 = ((bev_a[:, 0:2] - bev_b[:, 0:2]) ** 2).sum(dim=1)
    near = (dist2 < (radius_a + radius_b) ** 2) & _has_area(bev_a) & _has_area(bev_b)
    cand = torch.nonzero(near).squeeze(1)  # (Q,)
    for start in range(0, cand.numel(), PAIR_CHUNK):
        idx = cand[start:start + PAIR_CHUNK]
        origin = bev_a[idx, 0:2]
        area = quad_intersection_area(bev_corners(bev_a[idx], origin), bev_corners(bev_b[idx], origin))
        out[idx] = area
    return out


def intersection_matrix(bev_a: torch.Tensor, bev_b: torch.Tensor) -> torch.Tensor:
    """Intersection areas (N, M) of boxes bev_a (N, 5) and bev_b (M, 5) [x, y, dx, dy, heading]."""
    out = bev_a.new_zeros(bev_a.shape[0], bev_b.shape[0])
    if out.numel() == 0:
        return out
    radius_a = 0.5 * torch.linalg.norm(bev_a[:, 2:4], dim=1)  # (N,)
    radius_b = 0.5 * torch.linalg.norm(bev_b[:, 2:4], dim=1)  # (M,)
    centre_diff = bev_a[:, None, 0:2] - bev_b[None, :, 0:2]  # (N, M, 2)
    near = (centre_diff ** 2).sum(dim=-1) < (radius_a[:, None] + radius_b[None, :]) ** 2
    near &= _has_area(bev_a)[:, None] & _has_area(bev_b)[None, :]
    ia, ib = torch.nonzero(near, as_tuple=True)  # (Q,), (Q,)
    for start in range(0, ia.numel(), PAIR_CHUNK):
        sa, sb = ia[start:start + PAIR_CHUNK], ib[start:start + PAIR_CHUNK]
        origin = bev_a[sa, 0:2]
        out[sa, sb] = quad_intersection_area(bev_corners(bev_a[sa], origin), bev_corners(bev_b[sb], origin))
    return out
