"""PNG figures: BEV corners, bird's-eye views and the loss curve."""
import numpy as np
import pytest

from pcdet_trail.engine.visualization import bev_corners, save_bev_png, save_loss_curve, save_prediction_frames

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_bev_corners_follow_the_box_convention():
    corners = bev_corners(np.array([[10.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.0]]))
    np.testing.assert_allclose(corners[0], [[12, 6], [12, 4], [8, 4], [8, 6]], atol=1e-5)
    turned = bev_corners(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, np.pi / 2]]))
    np.testing.assert_allclose(turned[0][0], [-1.0, 2.0], atol=1e-5)  # the front-left corner now points +y
    assert bev_corners(np.zeros((0, 7))).shape == (0, 4, 2)


def test_bev_png_and_loss_curve_are_written(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.uniform([0, -20, -2, 0], [40, 20, 1, 1], size=(2000, 4)).astype(np.float32)
    gt = np.array([[10, 0, -1, 3.9, 1.6, 1.5, 0.3, 1]], dtype=np.float32)
    pred = np.array([[10.3, 0.2, -1, 3.8, 1.6, 1.5, 0.25], [20, 5, -1, 0.8, 0.6, 1.7, 0]], dtype=np.float32)
    path = save_bev_png(tmp_path / "bev.png", points, gt[:, :7], pred, [1, 2], ["Car", "Pedestrian"],
                        pc_range=[0, -20, -3, 40, 20, 1], title="frame 0")
    assert path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 10_000
    curve = save_loss_curve(tmp_path / "loss.png", {"train/loss": [(i, 5.0 / (i + 1)) for i in range(50)]})
    assert curve.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="no scalars for train/loss"):
        save_loss_curve(tmp_path / "none.png", {"meta_data/learning_rate": [(0, 1.0)]})


class _Frames:
    class_names = ["Car", "Pedestrian"]
    point_cloud_range = [0, -20, -3, 40, 20, 1]

    def __len__(self):
        return 3

    def __getitem__(self, index):
        points = np.random.default_rng(index).uniform([0, -20, -2, 0], [40, 20, 1, 1], size=(500, 4))
        return {"frame_id": f"{index:06d}", "points": points.astype(np.float32),
                "gt_boxes": np.array([[10, 0, -1, 3.9, 1.6, 1.5, 0.0, 1]], dtype=np.float32)}


def test_prediction_frames_match_annos_by_frame_id(tmp_path):
    annos = [{"frame_id": "000001", "name": np.array(["Car", "Pedestrian"]), "score": np.array([0.9, 0.1]),
              "boxes_lidar": np.array([[10, 0, -1, 3.9, 1.6, 1.5, 0], [5, 5, -1, .8, .6, 1.7, 0]])}]
    paths = save_prediction_frames(_Frames(), annos, tmp_path, num_frames=2, score_thresh=0.5)
    assert [p.name for p in paths] == ["bev_000000.png", "bev_000001.png"]
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in paths)


def test_ap_bars_and_two_model_comparison(tmp_path):
    from pcdet_trail.engine.visualization import save_ap_bars, save_bev_comparison, save_comparison_frames

    aps = {"scratch": {("Car", "easy"): 50.0, ("Car", "moderate"): 40.0}, "TraIL-Det": {("Car", "moderate"): 45.0}}
    bars = save_ap_bars(tmp_path / "ap.png", aps, ["Car", "Pedestrian"])
    assert bars.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="no model results"):
        save_ap_bars(tmp_path / "none.png", {}, ["Car"])
    frame = _Frames()[0]
    one = save_bev_comparison(tmp_path / "cmp.png", frame["points"], frame["gt_boxes"][:, :7],
                              {"a": (np.zeros((0, 7)), []), "b": (frame["gt_boxes"][:, :7], [1])}, ["Car"])
    assert one.read_bytes()[:8] == PNG_MAGIC
    annos = [{"frame_id": "000000", "name": np.array(["Car"]), "score": np.array([0.9]),
              "boxes_lidar": np.array([[10, 0, -1, 3.9, 1.6, 1.5, 0]])}]
    paths = save_comparison_frames(_Frames(), {"scratch": [], "TraIL-Det": annos}, tmp_path, num_frames=2)
    assert [p.name for p in paths] == ["bev_compare_000000.png", "bev_compare_000001.png"]
