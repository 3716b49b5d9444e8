"""Proposals: RANSAC road plane, ego box, BEV farthest point sampling, ball query with distinct-slot masks."""
import numpy as np
import pytest
import torch

from pcdet_trail.trail import proposals


def _plane_and_objects(seed: int = 0):
    """A tilted road plane (20 000 points, 2 cm noise) and 6 box-shaped objects standing on it."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-40, 40, size=(20000, 2))
    plane_z = 0.02 * xy[:, 0] - 0.01 * xy[:, 1] - 1.7
    ground = np.column_stack([xy, plane_z + rng.normal(0, 0.02, len(xy))])
    objects = []
    for _ in range(6):
        cx, cy = rng.uniform(-30, 30, 2)
        pts = rng.uniform([-2, -1, 0.4], [2, 1, 1.8], size=(1500, 3))  # 0.4-1.8 m above the road
        pts[:, :2] += (cx, cy)
        pts[:, 2] += 0.02 * pts[:, 0] - 0.01 * pts[:, 1] - 1.7
        objects.append(pts)
    objects = np.concatenate(objects)
    xyz = np.concatenate([ground, objects]).astype(np.float32)
    is_ground = np.r_[np.ones(len(ground), bool), np.zeros(len(objects), bool)]
    return xyz, is_ground


def test_ransac_finds_the_road_plane_and_not_the_objects():
    xyz, is_ground = _plane_and_objects()
    mask = proposals.ransac_ground_mask(xyz, distance_threshold=0.2, fit_points=5000, seed=0)
    assert mask[is_ground].mean() > 0.99
    assert mask[~is_ground].mean() == 0.0


def test_ransac_is_deterministic_for_a_seed():
    xyz, _ = _plane_and_objects(1)
    first = proposals.ransac_ground_mask(xyz, seed=3, fit_points=4000)
    again = proposals.ransac_ground_mask(xyz, seed=3, fit_points=4000)
    np.testing.assert_array_equal(first, again)


def test_ego_mask():
    xyz = np.array([[0.0, 0.0, 0.0], [2.9, -2.9, 1.0], [3.1, 0.0, 0.0], [0.0, -3.0, 0.0]])
    np.testing.assert_array_equal(proposals.ego_mask(xyz, 3.0), [True, True, False, False])


def _fps_reference(xy: np.ndarray, n: int) -> np.ndarray:
    """Plain numpy FPS in 2D, seeded at index 0, first index of the maximum."""
    picked = [0]
    d2 = ((xy - xy[0]) ** 2).sum(1)
    for _ in range(n - 1):
        nxt = int(np.argmax(d2))
        picked.append(nxt)
        d2 = np.minimum(d2, ((xy - xy[nxt]) ** 2).sum(1))
    return np.array(picked)


def test_bev_fps_ignores_z_and_matches_a_reference():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-20, 20, size=(3000, 3)).astype(np.float32)
    idx = proposals.bev_farthest_point_sample(xyz, 64)
    assert idx[0] == 0 and len(np.unique(idx)) == 64
    np.testing.assert_array_equal(idx, _fps_reference(xyz[:, :2].astype(np.float64), 64))
    shifted = xyz.copy()
    shifted[:, 2] = rng.uniform(-100, 100, len(xyz))
    np.testing.assert_array_equal(proposals.bev_farthest_point_sample(shifted, 64), idx)


def test_bev_fps_refuses_too_many_centres():
    with pytest.raises(ValueError, match="5 centres requested from 4 points"):
        proposals.bev_farthest_point_sample(np.zeros((4, 3), np.float32), 5)


def test_group_proposals_pointnet2_semantics_and_valid_slots():
    pool = torch.tensor([[[0.0, 0, 0], [5, 5, 5], [0.5, 0, 0], [0, 0.5, 0], [0.5, 0, 0], [9, 9, 9]]])
    centers = torch.tensor([[[0.0, 0, 0], [20.0, 20, 20]]])
    idx, valid = proposals.group_proposals(pool, centers, radius=1.0, nsample=5)
    # first points in storage order within r (0, 2, 3, 4), padded with the first found (0)
    assert idx[0, 0].tolist() == [0, 2, 3, 4, 0]
    # slot 3 repeats the coordinates of slot 1, slot 4 is padding -> invalid
    assert valid[0, 0].tolist() == [True, True, True, False, False]
    # an empty ball: index 0 everywhere, nothing valid
    assert idx[0, 1].tolist() == [0] * 5 and not valid[0, 1].any()


def test_neighbour_pool_puts_centres_first_and_pads_small_frames():
    points = torch.cat([torch.zeros(10, 1), torch.rand(10, 4)], 1)
    points = torch.cat([points, torch.cat([torch.ones(3, 1), torch.rand(3, 4)], 1)])
    centers = torch.rand(2, 2, 3)
    gen = torch.Generator().manual_seed(0)
    pool_xyz, rows = proposals.neighbour_pool(points, 2, 8, centers, generator=gen)
    assert pool_xyz.shape == (2, 8, 3)
    torch.testing.assert_close(pool_xyz[:, :2], centers)
    assert (rows[:, :2] == -1).all()
    assert len(set(rows[0, 2:].tolist())) == 6 and all(r < 10 for r in rows[0, 2:].tolist())  # drawn, no repeat
    assert set(rows[1, 2:].tolist()) == {10, 11, 12}  # 3 points padded with repeats
    torch.testing.assert_close(pool_xyz[1, 2:], points[rows[1, 2:], 1:4])


def test_ransac_agrees_with_scikit_learn():
    sklearn_linear = pytest.importorskip("sklearn.linear_model", reason="scikit-learn is the oracle")
    xyz, _ = _plane_and_objects(2)
    ours = proposals.ransac_ground_mask(xyz, distance_threshold=0.2, fit_points=len(xyz), seed=0)
    ransac = sklearn_linear.RANSACRegressor(sklearn_linear.LinearRegression(), min_samples=3, residual_threshold=0.2,
                                            max_trials=100, random_state=0).fit(xyz[:, :2], xyz[:, 2])
    theirs = np.abs(ransac.predict(xyz[:, :2]) - xyz[:, 2]) < 0.2
    assert (ours == theirs).mean() > 0.995
