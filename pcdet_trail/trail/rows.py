"""How the TraIL meets the attention's neighbours (`MODEL.TRAIL.DESCRIPTOR.ROWS`), a choice the paper leaves open.

The TraIL of a proposal is PDD(X; k) over the points X of its ball (paper eq. 2), lexsorted and resized to
(R, W) = RESIZE. The TraIL MAE attends from the centre to K neighbour tokens (ProposalContrast's K = 16 points of
the ball, each with its backbone feature). Three ways to join the two:

* `rank`: row r of the resized matrix is concatenated to neighbour slot r (R = K). The pairing is by rank, not
  by point: slot r's feature and row r describe different points. (The shipped behaviour up to 2026-12-24.)
* `point`: each of the K neighbour points carries its own PDD row, the ascending distances to its k nearest
  other points of the ball (`point_rows`); the resized matrix gives the centre's row only. Point-aligned and,
  like the TraIL, unchanged by a rigid motion of the view.
* `tokens`: the R resized rows themselves are the keys and values; each token's feature part is the centre's
  backbone feature, so with `MAE.RELATIVE_TO input` (keys = token - query) the encoder sees the rows' geometry
  relative to the centre's row and the backbone only through the query.
"""
from __future__ import annotations

import torch

ROWS_MODES = ("rank", "point", "tokens")
_CHUNK = 256  # proposals per block of `point_rows` (a block holds (chunk, K, K_t, 3) differences)


def point_rows(slots: torch.Tensor, ball: torch.Tensor, ball_valid: torch.Tensor, k: int) -> torch.Tensor:
    """Each slot point's PDD row within its ball.

    slots (P, K, 3), ball (P, K_t, 3), ball_valid (P, K_t) bool -> (P, K, k): the ascending distances from slot j
    to its k nearest valid ball points other than itself (points at distance 0, i.e. the slot's own point and
    exact repeats, are left out, as the descriptor's dedup does); missing entries repeat the row's last
    distance, 0 when the ball holds no other point (the descriptor's fill='last'). Squared distances are summed
    from coordinate differences (no Gram-matrix form) and the square root is taken in float64, as the
    descriptor does.
    """
    if slots.ndim != 3 or ball.ndim != 3 or slots.shape[0] != ball.shape[0] or ball_valid.shape != ball.shape[:2]:
        raise ValueError(f"point_rows: expected slots (P, K, 3), ball (P, K_t, 3), ball_valid (P, K_t), got "
                         f"{tuple(slots.shape)}, {tuple(ball.shape)}, {tuple(ball_valid.shape)}")
    out = slots.new_zeros(slots.shape[:2] + (int(k),), dtype=torch.float32)
    for start in range(0, slots.shape[0], _CHUNK):
        stop = start + _CHUNK
        out[start:stop] = _rows_of_block(slots[start:stop].float(), ball[start:stop].float(),
                                         ball_valid[start:stop], int(k))
    return out


def _rows_of_block(slots: torch.Tensor, ball: torch.Tensor, ball_valid: torch.Tensor, k: int) -> torch.Tensor:
    diff = slots[:, :, None, :] - ball[:, None, :, :]  # (P, K, K_t, 3)
    d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]  # (P, K, K_t)
    usable = ball_valid[:, None, :] & (d2 > 0)
    d2 = torch.where(usable, d2, torch.full_like(d2, float("inf")))
    width = min(k, d2.shape[-1])
    nearest = torch.topk(d2, width, dim=-1, largest=False, sorted=True).values  # (P, K, width)
    if width < k:
        nearest = torch.cat([nearest, nearest.new_full(nearest.shape[:2] + (k - width,), float("inf"))], dim=-1)
    found = torch.isfinite(nearest)
    dist = torch.sqrt(torch.where(found, nearest, torch.zeros_like(nearest)).double()).float()
    count = found.sum(-1, keepdim=True)  # (P, K, 1)
    last = dist.gather(-1, (count - 1).clamp_min(0))  # (P, K, 1): the last found distance (0 when none)
    last = torch.where(count > 0, last, torch.zeros_like(last))
    return torch.where(found, dist, last.expand_as(dist))
