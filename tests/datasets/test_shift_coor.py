"""DATA_CONFIG.SHIFT_COOR (ST3D's cross-dataset convention): points and boxes are moved when a frame is prepared,
predictions are moved back before evaluation and output, so a perfect detector still scores 100 AP."""
import copy
import logging

import numpy as np
import pytest
import torch
from easydict import EasyDict
from scipy.spatial import cKDTree

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.datasets import KittiDataset, build_dataloader
from pcdet_trail.datasets import dataset as dataset_module
from pcdet_trail.datasets.dataset import ROOT_DIR, shift_coor_of, undo_shift_coor
from pcdet_trail.engine import eval_utils
from pcdet_trail.utils.errors import ConfigError

CLASSES = ["Car", "Pedestrian", "Cyclist"]
SHIFT = [0.5, -0.25, 1.6]


def _kitti(kitti_cfg, root, shift, training=False):
    cfg = copy.deepcopy(kitti_cfg)
    if shift is not None:
        cfg.SHIFT_COOR = shift
    return KittiDataset(dataset_cfg=cfg, class_names=CLASSES, training=training, root_path=root,
                        logger=logging.getLogger("tests.shift"))


def test_points_and_boxes_move_by_the_vector(kitti_root, kitti_cfg):
    plain, shifted = _kitti(kitti_cfg, kitti_root, None), _kitti(kitti_cfg, kitti_root, SHIFT)
    a, b = plain[0], shifted[0]
    raw = plain.get_lidar(plain.kitti_infos[0]["point_cloud"]["lidar_idx"])  # (M, 4) as loaded
    unshifted = b["points"].copy()
    unshifted[:, :3] -= np.array(SHIFT, dtype=np.float32)
    dist, rows = cKDTree(raw[:, :3]).query(unshifted[:, :3])  # every prepared point is a loaded one, moved
    assert dist.max() < 1e-4 and np.array_equal(raw[rows, 3], b["points"][:, 3])
    assert abs(len(b["points"]) - len(a["points"])) < 0.01 * len(a["points"])
    assert b["points"][:, 0].min() >= kitti_cfg.POINT_CLOUD_RANGE[0] + SHIFT[0] - 1e-6  # range: shifted frame
    np.testing.assert_allclose(b["gt_boxes"][:, :3], a["gt_boxes"][:, :3] + SHIFT, atol=1e-5)
    np.testing.assert_array_equal(b["gt_boxes"][:, 3:], a["gt_boxes"][:, 3:])
    np.testing.assert_allclose(b["lidar_aug_matrix"][:3, 3], SHIFT, atol=1e-6)


def test_training_frames_are_shifted_after_augmentation(kitti_root, kitti_cfg):
    """gt sampling pastes database objects of the dataset's own frame: the shift comes after, so the road of a
    training frame sits at its shifted height and every box holds points."""
    shifted = _kitti(kitti_cfg, kitti_root, [0.0, 0.0, 1.73], training=True)
    np.random.seed(0)
    sample = next(s for s in (shifted[i] for i in range(len(shifted))) if s is not None)
    road = np.median(sample["points"][:, 2])
    assert -0.5 < road < 0.5  # the simulated road, 1.73 m below the sensor, is near z = 0
    from pcdet_trail.ops.roiaware_pool3d.roiaware_pool3d_utils import points_in_boxes_cpu
    inside = points_in_boxes_cpu(sample["points"][:, :3], sample["gt_boxes"][:, :7]).sum(axis=1)
    assert (inside > 0).mean() > 0.8


def test_undo_moves_predictions_back_and_keeps_the_models_dicts():
    boxes = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.5, 0.3]])
    preds = [{"pred_boxes": boxes, "pred_scores": torch.ones(1), "pred_labels": torch.ones(1, dtype=torch.long)}]
    out = undo_shift_coor(preds, np.array(SHIFT, dtype=np.float32))
    np.testing.assert_allclose(out[0]["pred_boxes"][0, :3].numpy(), [0.5, 2.25, 1.4], atol=1e-6)
    assert torch.equal(preds[0]["pred_boxes"], boxes)  # not changed in place
    assert undo_shift_coor(preds, None) is preds


def test_bad_shift_is_a_one_line_error():
    for bad in ([0.0, 1.0], "up", [0.0, 0.0, float("nan")]):
        with pytest.raises(ConfigError, match="DATA_CONFIG.SHIFT_COOR: expected \\[dx, dy, dz\\]"):
            shift_coor_of(EasyDict(SHIFT_COOR=bad))
    assert shift_coor_of(EasyDict(SHIFT_COOR=[0, 0, 0])) is None and shift_coor_of(EasyDict()) is None


class _GroundTruthDetector(torch.nn.Module):
    """Predicts the (shifted) ground-truth boxes of each frame with score 1: a perfect detector."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))

    def forward(self, batch_dict):
        preds = []
        for b in range(batch_dict["batch_size"]):
            gt = batch_dict["gt_boxes"][b]
            gt = gt[gt[:, 3] > 0]
            preds.append({"pred_boxes": gt[:, :7].clone(), "pred_scores": torch.ones(len(gt)),
                          "pred_labels": gt[:, 7].long()})
        return preds, {}


def _perfect_car_ap(kitti_root, shift) -> float:
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml", EasyDict())
    cfg.DATA_CONFIG.DATA_PATH = str(kitti_root)
    if shift is not None:
        cfg.DATA_CONFIG.SHIFT_COOR = shift
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, CLASSES, batch_size=2, dist=False, workers=0,
                                          training=False)
    det_annos, _ = eval_utils._infer_batches(cfg, _GroundTruthDetector(), loader, 0, None, False,
                                             logging.getLogger("tests.shift"))
    result_str, _ = dataset.evaluation(det_annos, CLASSES)
    return eval_utils.parse_kitti_result_str(result_str)[("Car", "R40", "3d")]


def test_a_perfect_detector_keeps_its_ap_only_when_predictions_are_moved_back(kitti_root, monkeypatch):
    """(With a handful of val cars the R40 metric caps even perfect boxes below 100: compare with no shift.)"""
    reference = _perfect_car_ap(kitti_root, None)
    assert max(reference) > 0
    assert _perfect_car_ap(kitti_root, [0.0, 0.0, 1.6]) == pytest.approx(reference, abs=0.01)
    monkeypatch.setattr(eval_utils, "undo_shift_coor", lambda preds, shift: preds)
    broken = _perfect_car_ap(kitti_root, [0.0, 0.0, 1.6])
    assert max(broken) < 0.5 * max(reference)  # 1.6 m off in z: little 3D overlap left at IoU 0.7


def test_shift_is_in_the_module_namespace():
    assert dataset_module.apply_shift_coor({"points": None}, None) == {"points": None}
