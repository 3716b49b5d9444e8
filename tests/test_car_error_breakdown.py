"""benchmarks/car_error_breakdown.py: recall at two IoUs and the errors of the boxes placed on cars, on crafted
predictions (perfect, flipped by π, shifted)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import car_error_breakdown as ceb  # noqa: E402

GT = np.array([[10.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.3], [20.0, 5.0, -1.0, 4.2, 1.7, 1.6, -1.2],
               [30.0, -5.0, -1.0, 0.8, 0.6, 1.7, 0.0]])
NAMES = np.array(["Car", "Car", "Pedestrian"])


def _infos():
    return [{"point_cloud": {"lidar_idx": "000001"}, "annos": {"name": NAMES, "gt_boxes_lidar": GT}}]


def _dets(boxes, names=("Car", "Car"), scores=(0.9, 0.8)):
    return [{"frame_id": "000001", "name": np.array(names), "score": np.array(scores), "boxes_lidar": boxes}]


def test_perfect_boxes_flipped_boxes_and_shifted_boxes():
    perfect = ceb.breakdown(_dets(GT[:2].copy()), _infos())
    assert perfect["gt_cars"] == 2 and perfect["recall_0.7"] == 1.0 and perfect["flipped_share"] == 0.0
    assert perfect["heading_err_deg"] == pytest.approx(0.0, abs=1e-6) and perfect["centre_err_m"] < 1e-6
    flipped = GT[:2].copy()
    flipped[:, 6] += np.pi  # same box, front and back swapped: 3D IoU does not see it, the heading error does
    out = ceb.breakdown(_dets(flipped), _infos())
    assert out["recall_0.7"] == 1.0 and out["flipped_share"] == 1.0
    assert out["heading_err_deg"] == pytest.approx(180.0, abs=1e-3)
    shifted = GT[:2].copy()
    shifted[:, 0] += 0.6 * np.cos(GT[:2, 6])  # 0.6 m along each car: 3D IoU (4 - 0.6) / (4 + 0.6) ~ 0.74 > 0.5
    shifted[:, 1] += 0.6 * np.sin(GT[:2, 6])
    out = ceb.breakdown(_dets(shifted), _infos())
    assert out["recall_0.5"] == 1.0 and out["centre_err_m"] == pytest.approx(0.6, abs=1e-5)
    low = ceb.breakdown(_dets(GT[:2].copy(), scores=(0.05, 0.05)), _infos())
    assert low["recall_0.5"] == 0.0 and np.isnan(low["heading_err_deg"])  # under --score_thresh: not a detection


def test_heading_error_wraps_to_half_a_turn():
    np.testing.assert_allclose(ceb.heading_error(np.array([0.1, 3.0, -3.0]), np.array([0.1 + 2 * np.pi, -3.0, 3.0])),
                               [0.0, 2 * np.pi - 6.0, 2 * np.pi - 6.0], atol=1e-9)
