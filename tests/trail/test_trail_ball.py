"""The TraIL over the whole ball (`DESCRIPTOR.POINTS cloud`, trail/proposals.py `ball_points`) and how its rows meet
the neighbour tokens (trail/rows.py): on a simulated LiDAR sweep, the same ball in two views gives the same TraIL,
a rigid motion of one view leaves it as it was, and a proposal finds its partner in the other view by the TraIL
alone; the 16 random slots of the shipped pool did not (BENCHMARKS.md, diagnostic 6)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pcdet_trail.datasets.synthetic import kitti_writer, sensor
from pcdet_trail.trail import proposals
from pcdet_trail.trail.descriptor import trail_descriptor
from pcdet_trail.trail.rows import point_rows

RADIUS, CAP, NUM_CENTRES = 1.0, 256, 128


@pytest.fixture(scope="module")
def sweep() -> np.ndarray:
    """(M, 3) float32: one simulated KITTI sweep, the points within 30 m."""
    _, scan = kitti_writer.simulate_frame(np.random.default_rng(3), sensor.hdl64e(1024))
    xyz = scan.points[np.linalg.norm(scan.points[:, :2], axis=1) < 30.0]
    return xyz.astype(np.float32)


def centres_of(xyz: np.ndarray) -> np.ndarray:
    """NUM_CENTRES BEV-FPS centres among the points off the road (indices into xyz)."""
    off_road = np.nonzero(~proposals.ransac_ground_mask(xyz, seed=0))[0]
    return off_road[proposals.bev_farthest_point_sample(xyz[off_road], NUM_CENTRES)]


def rigid(xyz: np.ndarray, yaw: float, shift) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (xyz.astype(np.float64) @ rot.T + np.asarray(shift)).astype(np.float32)


def ball_trail(xyz: np.ndarray, centre_idx: np.ndarray) -> torch.Tensor:
    """(N, 16, 7) TraIL of each centre's ball (every point within RADIUS, CAP nearest), resized."""
    points = torch.cat([torch.zeros(len(xyz), 1), torch.from_numpy(xyz)], dim=1)  # (M, 1 + 3)
    centres = torch.from_numpy(xyz[centre_idx])[None]  # (1, N, 3)
    ball, valid, _ = proposals.ball_points(points, 1, centres, RADIUS, CAP)
    return trail_descriptor(ball[0], valid[0], k=7, lexsort=True, out_size=(16, 7), radius=RADIUS)


def partner_match(a: torch.Tensor, b: torch.Tensor) -> float:
    """% of rows of a whose nearest row of b (Euclidean over the flattened TraIL) is their partner."""
    dist = torch.cdist(a.flatten(1).double(), b.flatten(1).double())
    return float((dist.argmin(dim=1) == torch.arange(a.shape[0])).double().mean() * 100)


def test_ball_points_are_the_nearest_points_within_the_radius(sweep):
    centre_idx = centres_of(sweep)[:8]
    points = torch.cat([torch.zeros(len(sweep), 1), torch.from_numpy(sweep)], dim=1)
    xyz, valid, rows = proposals.ball_points(points, 1, torch.from_numpy(sweep[centre_idx])[None], RADIUS, CAP)
    for j, c in enumerate(centre_idx):
        d = np.linalg.norm(sweep.astype(np.float64) - sweep[c].astype(np.float64), axis=1)
        inside = np.sort(d[d < RADIUS])[:CAP]
        got = np.linalg.norm(xyz[0, j][valid[0, j]].double().numpy() - sweep[c].astype(np.float64), axis=1)
        assert np.allclose(got, inside, atol=1e-5)  # the same points, nearest first
        assert torch.equal(xyz[0, j], points[rows[0, j], 1:4])
    with pytest.raises(ValueError, match="positive cap"):
        proposals.ball_points(points, 1, torch.zeros(1, 1, 3), RADIUS, 0)


def test_identical_views_give_identical_trail_whatever_the_storage_order(sweep):
    centre_idx = centres_of(sweep)
    order = np.random.default_rng(0).permutation(len(sweep))  # the other view stores its points shuffled
    where = np.argsort(order)
    first, second = ball_trail(sweep, centre_idx), ball_trail(sweep[order], where[centre_idx])
    assert torch.equal(first, second)
    assert partner_match(first, second) >= 99.0


def test_a_rigid_motion_of_one_view_leaves_the_trail_and_its_partner_match(sweep):
    centre_idx = centres_of(sweep)
    moved = rigid(sweep, yaw=2.1, shift=(4.0, -7.5, 0.3))
    first, second = ball_trail(sweep, centre_idx), ball_trail(moved, centre_idx)
    assert partner_match(first, second) >= 99.0
    assert float((first - second).abs().median()) < 1e-5  # float32 rounding of the moved coordinates


def test_sixteen_random_slots_of_a_pool_do_not_find_their_partner(sweep):
    """The control: the shipped TraIL before POINTS cloud, over 16 slots drawn from a random pool per view."""
    centre_idx = centres_of(sweep)
    trails = []
    for seed in (0, 1):
        points = torch.cat([torch.zeros(len(sweep), 1), torch.from_numpy(sweep)], dim=1)
        centres = torch.from_numpy(sweep[centre_idx])[None]
        pool, _ = proposals.neighbour_pool(points, 1, 8192, centres, generator=torch.Generator().manual_seed(seed))
        idx, valid = proposals.group_proposals(pool, centres, RADIUS, 16)
        trails.append(trail_descriptor(proposals.gather_points(pool, idx)[0], valid[0], k=7, lexsort=True,
                                       out_size=(16, 7), radius=RADIUS))
    assert partner_match(*trails) < 50.0


def test_point_rows_are_each_slot_points_own_pdd_row(sweep):
    centre_idx = centres_of(sweep)[:16]
    points = torch.cat([torch.zeros(len(sweep), 1), torch.from_numpy(sweep)], dim=1)
    ball, valid, _ = proposals.ball_points(points, 1, torch.from_numpy(sweep[centre_idx])[None], RADIUS, CAP)
    ball, valid = ball[0], valid[0]
    slots = ball[:, :16]  # the 16 nearest points of each ball as the neighbour slots
    rows = point_rows(slots, ball, valid, 7)  # (16, 16, 7)
    # the same rows, unsorted, from the descriptor: PDD row of point j of the ball
    pdd = trail_descriptor(ball, valid, k=7, lexsort=False)  # (16, CAP, 7), point-aligned
    present = valid[:, :16]
    assert torch.allclose(rows[present], pdd[:, :16][present], atol=1e-6)
    moved = rigid(sweep, yaw=-0.7, shift=(1.0, 2.0, 0.0))
    points_m = torch.cat([torch.zeros(len(moved), 1), torch.from_numpy(moved)], dim=1)
    ball_m, valid_m, _ = proposals.ball_points(points_m, 1, torch.from_numpy(moved[centre_idx])[None], RADIUS, CAP)
    rows_m = point_rows(ball_m[0][:, :16], ball_m[0], valid_m[0], 7)
    assert torch.allclose(rows[present], rows_m[present], atol=1e-5)


def test_point_rows_fill_and_errors():
    slots = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])  # (1, 2, 3)
    ball = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]])  # (1, 3, 3)
    rows = point_rows(slots, ball, torch.tensor([[True, True, False]]), 3)
    # slot 0 sees only the point at 1 m (the 2 m point is not valid): the row repeats its last distance
    assert torch.allclose(rows[0, 0], torch.tensor([1.0, 1.0, 1.0]))
    rows = point_rows(slots, ball, torch.tensor([[True, True, True]]), 2)
    assert torch.allclose(rows[0, 1], torch.tensor([1.0, math.sqrt(5.0)]))
    assert torch.equal(point_rows(slots, ball, torch.tensor([[True, False, False]]), 2)[0, 0], torch.zeros(2))
    with pytest.raises(ValueError, match="point_rows"):
        point_rows(slots[0], ball, torch.ones(1, 3, dtype=torch.bool), 2)
