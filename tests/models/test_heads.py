"""Dense heads (AnchorHeadSingle, CenterHead), their target assigners, box coders, NMS and post-processing."""
import copy
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models.dense_heads import AnchorHeadSingle, CenterHead
from pcdet_trail.models.dense_heads.target_assigner.anchor_generator import AnchorGenerator
from pcdet_trail.models.model_utils import centernet_utils, model_nms_utils
from pcdet_trail.models.model_utils.post_processing import generate_recall_record, post_processing
from pcdet_trail.utils import box_coder_utils

KITTI_GRID = np.array([1408, 1600, 40])
KITTI_PCR = np.array([0, -40, -3, 70.4, 40, 1], dtype=np.float32)
DIR_OFFSET = 0.78539


def _load(cfg_file):
    return cfg_from_yaml_file(cfg_file, EasyDict())


def _reference_keys(reference_dir, cfg_name, prefix):
    """[(key, shape)] of the reference dump for `cfg_name`, keys under `prefix`, prefix removed."""
    rows, current = [], None
    with open(f"{reference_dir}/openpcdet_state_dict_keys.txt") as f:
        for line in f:
            if line.startswith("====="):
                current = line.split()[1]
                continue
            if current != cfg_name or not line.startswith(prefix):
                continue
            key, rest = line.split(" ", 1)
            shape = tuple(int(v) for v in rest.rsplit(")", 1)[0].strip("( ").split(",") if v.strip())
            rows.append((key[len(prefix):], shape))
    return rows


# --------------------------------------------------------------------------------------------- anchors
def test_kitti_anchors_count_order_and_values():
    cfg = _load("cfgs/kitti_models/second.yaml")
    head = AnchorHeadSingle(cfg.MODEL.DENSE_HEAD, 512, 3, cfg.CLASS_NAMES, KITTI_GRID, KITTI_PCR,
                            predict_boxes_when_training=False)
    assert [tuple(a.shape) for a in head.anchors] == [(1, 200, 176, 1, 2, 7)] * 3
    flat = head._flat_anchors()
    assert flat.shape == (211200, 7) and head.num_anchors_per_location == 6
    torch.testing.assert_close(flat[0], torch.tensor([0, -40, -1.0, 3.9, 1.6, 1.56, 0]))
    torch.testing.assert_close(flat[1], torch.tensor([0, -40, -1.0, 3.9, 1.6, 1.56, 1.57]))
    torch.testing.assert_close(flat[2], torch.tensor([0, -40, -0.6 + 1.73 / 2, 0.8, 0.6, 1.73, 0]))
    torch.testing.assert_close(flat[6, :2], torch.tensor([70.4 / 175, -40.0]))  # next x, stride range/(n-1)
    torch.testing.assert_close(flat[-1, :2], torch.tensor([70.4, 40.0]))  # the range is spanned inclusively
    assert not any(k.startswith("_anchors") for k in head.state_dict())


def test_anchor_generator_align_center():
    gen = AnchorGenerator([0, 0, -3, 4, 2, 1], [{"anchor_sizes": [[1, 1, 1], [2, 1, 1]], "anchor_rotations": [0],
                                                 "anchor_bottom_heights": [-1, 0], "align_center": True}])
    anchors, per_loc = gen.generate_anchors([[4, 2]])
    assert per_loc == [4] and anchors[0].shape == (2, 2, 4, 2, 1, 7)
    torch.testing.assert_close(anchors[0][0, 0, :, 0, 0, 0], torch.tensor([0.5, 1.5, 2.5, 3.5]))
    torch.testing.assert_close(anchors[0][1, 1, 0, 1, 0], torch.tensor([0.5, 1.5, 0.5, 2, 1, 1, 0]))
    with pytest.raises(ValueError, match="anchor_rotations"):
        AnchorGenerator([0, 0, 0, 1, 1, 1], [{"anchor_sizes": [[1, 1, 1]], "anchor_bottom_heights": [0]}])


def test_dense_head_state_dict_matches_reference(reference_dir):
    kitti = _load("cfgs/kitti_models/second.yaml")
    head = AnchorHeadSingle(kitti.MODEL.DENSE_HEAD, 512, 3, kitti.CLASS_NAMES, KITTI_GRID, KITTI_PCR)
    got = [(k, tuple(v.shape)) for k, v in head.state_dict().items()]
    assert got == _reference_keys(reference_dir, "cfgs/kitti_models/second.yaml", "dense_head.")

    waymo = _load("cfgs/waymo_models/centerpoint.yaml")
    pcr = np.array(waymo.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    head = CenterHead(waymo.MODEL.DENSE_HEAD, 512, 3, waymo.CLASS_NAMES, np.array([1504, 1504, 40]), pcr,
                      [0.1, 0.1, 0.15], predict_boxes_when_training=False)
    got = [(k, tuple(v.shape)) for k, v in head.state_dict().items()]
    assert got == _reference_keys(reference_dir, "cfgs/waymo_models/centerpoint.yaml", "dense_head.")


# --------------------------------------------------------------------------------- target assignment
def _small_anchor_head(num_class=3, class_names=("Car", "Pedestrian", "Cyclist")):
    """SECOND's head cfg on an 8 x 8 map, cell centres at 0.5, 1.5, ... (align_center)."""
    cfg = copy.deepcopy(_load("cfgs/kitti_models/second.yaml").MODEL.DENSE_HEAD)
    for anchor_cfg in cfg.ANCHOR_GENERATOR_CONFIG:
        anchor_cfg["align_center"] = True
        anchor_cfg["feature_map_stride"] = 2
    head = AnchorHeadSingle(cfg, input_channels=8, num_class=num_class, class_names=list(class_names),
                            grid_size=np.array([16, 16, 40]), point_cloud_range=np.array([0, -4, -3, 8, 4, 1.0]),
                            predict_boxes_when_training=False)
    return head


def _anchor_index(x_cell, y_cell, class_idx, rot_idx, width=8):
    return (y_cell * width + x_cell) * 6 + class_idx * 2 + rot_idx


def test_anchor_on_box_is_positive_and_encodes_to_zero():
    head = _small_anchor_head()
    anchors = head._flat_anchors()
    on_box = _anchor_index(2, 4, 0, 0)  # car anchor centred at (2.5, 0.5), heading 0
    torch.testing.assert_close(anchors[on_box, :2], torch.tensor([2.5, 0.5]))
    gt = torch.zeros(1, 2, 8)
    gt[0, 0, :7] = anchors[on_box]
    gt[0, 0, 7] = 1  # Car
    targets = head.assign_targets(gt)
    labels, reg, weights = targets["box_cls_labels"][0], targets["box_reg_targets"][0], targets["reg_weights"][0]

    assert labels.shape == (384,) and reg.shape == (384, 7)
    assert int(labels[on_box]) == 1 and float(weights[on_box]) == 1.0
    torch.testing.assert_close(reg[on_box], torch.zeros(7))
    # neighbour one cell along x: BEV IoU 2.9*1.6 / (2*3.9*1.6 - 2.9*1.6) = 0.59, between 0.45 and 0.6 -> ignored
    assert int(labels[_anchor_index(3, 4, 0, 0)]) == -1
    # two cells along x: IoU 0.32 -> negative; the 90-degree anchor on the box: IoU 0.26 -> negative
    assert int(labels[_anchor_index(4, 4, 0, 0)]) == 0 and int(labels[_anchor_index(2, 4, 0, 1)]) == 0
    assert int((labels > 0).sum()) == 1 and int((labels == -1).sum()) == 2  # +-1 cell along x
    # no Pedestrian/Cyclist gt: every anchor of those classes is negative
    assert bool((labels.view(64, 6)[:, 2:] == 0).all())
    assert torch.all(weights[labels <= 0] == 0)


def test_force_match_and_class_separation():
    head = _small_anchor_head()
    gt = torch.zeros(1, 3, 8)
    gt[0, 0] = torch.tensor([5.0, -1.0, -1.0, 2.0, 1.0, 1.5, 0.0, 1])  # small car between 4 anchor centres
    gt[0, 1] = torch.tensor([1.5, 2.5, 0.265, 0.8, 0.6, 1.73, 0.0, 2])  # pedestrian exactly on its anchor
    targets = head.assign_targets(gt)
    labels = targets["box_cls_labels"][0].view(8, 8, 3, 2)  # (y, x, class, rot)

    # the car's best IoU is 1.6 / 6.64 = 0.24 < 0.45 (up to float rounding, the same for the 4 surrounding
    # heading-0 anchors): its best anchor(s) are forced positive, nothing else is
    forced = (labels[..., 0, :] > 0).nonzero().tolist()
    assert 1 <= len(forced) <= 4 and all(f in [[2, 4, 0], [2, 5, 0], [3, 4, 0], [3, 5, 0]] for f in forced)
    # pedestrian: the anchor on it (IoU 1) and its 90-degree twin (0.36 / 0.6 = 0.6 >= 0.5), label 2
    assert (labels[..., 1, :] > 0).nonzero().tolist() == [[6, 1, 0], [6, 1, 1]]
    assert int(labels[6, 1, 1, 0]) == 2
    assert int((labels[..., 2, :] > 0).sum()) == 0  # cyclist anchors never take car/pedestrian gts

    reg = targets["box_reg_targets"][0].view(8, 8, 3, 2, 7)
    anchors = head._flat_anchors().view(8, 8, 3, 2, 7)
    for y, x, r in forced:
        decoded = head.box_coder.decode_torch(reg[y, x, 0, r][None], anchors[y, x, 0, r][None])[0]
        torch.testing.assert_close(decoded, gt[0, 0, :7], atol=1e-5, rtol=1e-5)


def test_empty_gt_gives_all_negative():
    head = _small_anchor_head()
    targets = head.assign_targets(torch.zeros(2, 4, 8))
    assert bool((targets["box_cls_labels"] == 0).all()) and float(targets["reg_weights"].sum()) == 0


def test_pos_fraction_subsampling_limits_positives():
    head = _small_anchor_head()
    head.target_assigner.pos_fraction = 0.25
    head.target_assigner.sample_size = 8
    gt = torch.zeros(1, 6, 8)
    for i in range(6):
        gt[0, i] = torch.tensor([0.5 + i * 1.3, -3.5 + i * 1.4, -1.0, 3.9, 1.6, 1.56, 0.0, 1])
    torch.manual_seed(0)
    labels = head.assign_targets(gt)["box_cls_labels"][0].view(64, 3, 2)  # (location, class, rot)
    car = labels[:, 0]
    assert int((car > 0).sum()) == 2  # 0.25 * 8 positives kept out of the 6 matched cars
    assert 3 <= int((car == 0).sum()) <= 6  # 8 - 2 negatives drawn (with replacement) per class
    assert int((labels[:, 1:] >= 0).sum()) <= 16 and int((labels[:, 1:] > 0).sum()) == 0


# ------------------------------------------------------------------------------------ losses, decoding
def test_direction_target_and_sin_difference():
    anchors = torch.zeros(1, 3, 7)
    reg = torch.zeros(1, 3, 7)
    reg[0, :, 6] = torch.tensor([0.0, math.pi, math.pi / 2])
    dir_t = AnchorHeadSingle.get_direction_target(anchors, reg, one_hot=False, dir_offset=DIR_OFFSET, num_bins=2)
    assert dir_t.tolist() == [[1, 0, 0]]
    a, b = AnchorHeadSingle.add_sin_difference(torch.tensor([[[0.0] * 6 + [1.0]]]), torch.tensor([[[0.0] * 6 + [0.4]]]))
    assert float(a[0, 0, 6] - b[0, 0, 6]) == pytest.approx(math.sin(0.6), rel=1e-6)


def test_generate_predicted_boxes_applies_direction_bins():
    head = _small_anchor_head()
    cls = torch.zeros(1, 8, 8, 18)
    box = torch.zeros(1, 8, 8, 42)
    dir_logits = torch.zeros(1, 8, 8, 12)
    dir_logits[..., 0::2] = 1.0  # bin 0: headings in [DIR_OFFSET, DIR_OFFSET + pi)
    batch_cls, batch_box = head.generate_predicted_boxes(1, cls, box, dir_logits)
    anchors = head._flat_anchors()
    assert batch_cls.shape == (1, 384, 3) and batch_box.shape == (1, 384, 7)
    torch.testing.assert_close(batch_box[0, :, :6], anchors[:, :6])
    heading = batch_box[0, :, 6]
    expected = torch.where(anchors[:, 6] < DIR_OFFSET, anchors[:, 6] + math.pi, anchors[:, 6])
    torch.testing.assert_close(heading, expected)


def test_anchor_head_loss_is_small_for_perfect_prediction():
    head = _small_anchor_head()
    head.train()
    anchors = head._flat_anchors()
    gt = torch.zeros(1, 1, 8)
    gt[0, 0, :7] = anchors[_anchor_index(2, 4, 0, 0)]
    gt[0, 0, 7] = 1
    features = torch.zeros(1, 8, 8, 8)
    head({"spatial_features_2d": features, "gt_boxes": gt, "batch_size": 1})
    labels = head.forward_ret_dict["box_cls_labels"]
    cls = torch.where(labels[..., None] == 1, torch.tensor([8.0, -8.0, -8.0]), torch.tensor(-8.0))
    dir_logits = torch.tensor([-8.0, 8.0]).repeat(1, 384, 1)  # heading 0 -> bin 1
    head.forward_ret_dict.update(cls_preds=cls.view(1, 8, 8, 18), box_preds=torch.zeros(1, 8, 8, 42),
                                 dir_cls_preds=dir_logits.view(1, 8, 8, 12))
    loss, tb = head.get_loss()
    assert set(tb) == {"rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir", "rpn_loss"}
    assert tb["rpn_loss_loc"] == pytest.approx(0.0, abs=1e-7) and tb["rpn_loss_dir"] < 1e-6
    assert float(loss) < 1e-3

    head.forward_ret_dict["box_preds"] = torch.full((1, 8, 8, 42), 0.3)
    worse, _ = head.get_loss()
    assert float(worse) > float(loss)


def test_anchor_head_forward_train_and_eval():
    torch.manual_seed(0)
    head = _small_anchor_head()
    features = torch.randn(2, 8, 8, 8)
    gt = torch.zeros(2, 2, 8)
    gt[0, 0] = torch.tensor([3.0, 0.0, -1.0, 3.9, 1.6, 1.56, 0.2, 1])
    head.train()
    out = head({"spatial_features_2d": features, "gt_boxes": gt, "batch_size": 2})
    assert "batch_cls_preds" not in out
    loss, _ = head.get_loss()
    loss.backward()
    assert head.conv_cls.weight.grad is not None and torch.isfinite(loss)
    head.eval()
    out = head({"spatial_features_2d": features, "batch_size": 2})
    assert out["batch_cls_preds"].shape == (2, 384, 3) and out["batch_box_preds"].shape == (2, 384, 7)
    assert out["cls_preds_normalized"] is False
    with pytest.raises(KeyError, match="gt_boxes"):
        head.train()
        head({"spatial_features_2d": features, "batch_size": 2})


# ----------------------------------------------------------------------------------------- box coders
def test_residual_coder_round_trip_and_sincos():
    g = torch.Generator().manual_seed(0)
    anchors = torch.cat([torch.randn(10, 3, generator=g), torch.rand(10, 3, generator=g) + 0.5,
                         torch.rand(10, 1, generator=g) * 3], dim=1)
    boxes = anchors + torch.randn(10, 7, generator=g) * 0.2
    for coder in (box_coder_utils.ResidualCoder(), box_coder_utils.ResidualCoder(encode_angle_by_sincos=True)):
        codes = coder.encode_torch(boxes, anchors)
        assert codes.shape == (10, coder.code_size)
        decoded = coder.decode_torch(codes, anchors)
        torch.testing.assert_close(decoded[:, :6], boxes[:, :6], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(torch.sin(decoded[:, 6]), torch.sin(boxes[:, 6]), atol=1e-5, rtol=1e-5)
    codes = box_coder_utils.ResidualCoder().encode_torch(anchors, anchors.clone())
    torch.testing.assert_close(codes, torch.zeros(10, 7), atol=1e-6, rtol=0)


def test_point_residual_coder_round_trip():
    coder = box_coder_utils.PointResidualCoder(mean_size=[[3.9, 1.6, 1.56], [0.8, 0.6, 1.73]])
    boxes = torch.tensor([[1.0, 2.0, -1.0, 4.0, 1.7, 1.5, 0.3], [5.0, -1.0, -0.5, 0.7, 0.6, 1.8, -2.0]])
    points = torch.tensor([[0.5, 2.2, -1.2], [5.1, -0.9, -0.4]])
    classes = torch.tensor([1, 2])
    codes = coder.encode_torch(boxes, points, classes)
    assert codes.shape == (2, 8)
    torch.testing.assert_close(coder.decode_torch(codes, points, classes), boxes, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="mean_size"):
        box_coder_utils.PointResidualCoder(use_mean_size=True)


# ------------------------------------------------------------------------------------------- CenterHead
def test_vectorised_gaussians_equal_the_per_object_loop():
    g = torch.Generator().manual_seed(3)
    centers = torch.rand(30, 2, generator=g) * torch.tensor([20.0, 12.0])
    centers[0] = torch.tensor([0.2, 0.1])  # clipped at the corner
    centers[1] = torch.tensor([19.7, 11.9])
    radii = torch.randint(0, 5, (30,), generator=g)
    classes = torch.randint(0, 3, (30,), generator=g)
    loop = torch.zeros(3, 12, 20)
    for c, center, r in zip(classes.tolist(), centers, radii.tolist()):
        centernet_utils.draw_gaussian_to_heatmap(loop[c], center, r)
    fast = centernet_utils.draw_gaussians_to_heatmap(torch.zeros(3, 12, 20), classes, centers, radii)
    torch.testing.assert_close(fast, loop, atol=0, rtol=0)
    peak = centers.int().long()
    assert torch.all(fast[classes, peak[:, 1], peak[:, 0]] == 1.0)


def _small_center_head(class_names=("Vehicle", "Pedestrian", "Cyclist"), heads=None):
    cfg = copy.deepcopy(_load("cfgs/waymo_models/centerpoint.yaml").MODEL.DENSE_HEAD)
    cfg.SHARED_CONV_CHANNEL = 8
    if heads is not None:
        cfg.CLASS_NAMES_EACH_HEAD = heads
    cfg.POST_PROCESSING.POST_CENTER_LIMIT_RANGE = [0, -8, -2, 16, 8, 4]
    return CenterHead(cfg, input_channels=4, num_class=len(class_names), class_names=list(class_names),
                      grid_size=np.array([160, 160, 40]), point_cloud_range=np.array([0, -8, -2, 16, 8, 4.0]),
                      voxel_size=[0.1, 0.1, 0.15], predict_boxes_when_training=False)


def test_center_head_targets_hand_case():
    head = _small_center_head()
    gt = torch.zeros(1, 3, 8)
    gt[0, 0] = torch.tensor([4.4, 0.4, 0.5, 4.8, 2.0, 1.6, 0.5, 1])  # cell (5.5, 10.5) of the 20 x 20 map
    gt[0, 1] = torch.tensor([10.0, -4.0, 0.1, 0.8, 0.8, 1.7, -0.2, 2])
    targets = head.assign_targets(gt, feature_map_size=[20, 20])
    heatmap, boxes = targets["heatmaps"][0][0], targets["target_boxes"][0][0]
    inds, masks = targets["inds"][0][0], targets["masks"][0][0]
    assert heatmap.shape == (3, 20, 20) and boxes.shape == (500, 8)
    assert float(heatmap[0, 10, 5]) == 1.0 and float(heatmap[1, 5, 12]) == 1.0 and float(heatmap[2].max()) == 0
    assert masks[:3].tolist() == [1, 1, 0] and inds[:2].tolist() == [10 * 20 + 5, 5 * 20 + 12]
    torch.testing.assert_close(boxes[0], torch.tensor([0.5, 0.5, 0.5, math.log(4.8), math.log(2.0), math.log(1.6),
                                                       math.cos(0.5), math.sin(0.5)]), atol=1e-5, rtol=1e-5)
    radius = int(centernet_utils.gaussian_radius(torch.tensor(6.0), torch.tensor(2.5), 0.1).int())
    assert float(heatmap[0, 10, 5 + max(radius, 2) + 1]) == 0 and float(heatmap[0, 10, 5 + max(radius, 2)]) > 0


def test_center_head_multi_head_split_and_max_objs():
    head = _small_center_head(heads=[["Vehicle"], ["Pedestrian", "Cyclist"]])
    head.model_cfg.TARGET_ASSIGNER_CONFIG.NUM_MAX_OBJS = 2
    gt = torch.zeros(1, 4, 8)
    gt[0, 0] = torch.tensor([2.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 3])  # cyclist -> head 1, class 2
    gt[0, 1] = torch.tensor([6.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 1])  # vehicle -> head 0
    gt[0, 2] = torch.tensor([9.0, 3.0, 0.0, 0.8, 0.8, 1.7, 0.0, 2])  # pedestrian -> head 1, class 1
    gt[0, 3] = torch.tensor([12.0, 3.0, 0.0, 0.8, 0.8, 1.7, 0.0, 2])  # third object of head 1: beyond max objs
    targets = head.assign_targets(gt, feature_map_size=[20, 20])
    assert [t.shape[1] for t in targets["heatmaps"]] == [1, 2]
    assert targets["masks"][0][0].tolist() == [1, 0] and targets["masks"][1][0].tolist() == [1, 1]
    assert targets["target_boxes_src"][1][0][:, -1].tolist() == [2, 1]
    assert float(targets["heatmaps"][1][0][1].max()) == 1.0 and float(targets["heatmaps"][1][0][0].max()) == 1.0
    assert int((targets["heatmaps"][1][0][0] == 1).sum()) == 1  # the 4th box was not drawn
    assert torch.all(gt[0, :, 7] == torch.tensor([3.0, 1.0, 2.0, 2.0]))  # the batch gt is not modified


def test_center_head_decode_planted_peak_and_filters():
    head = _small_center_head()
    head.eval()
    pred = {
        "center": torch.zeros(1, 2, 20, 20), "center_z": torch.zeros(1, 1, 20, 20),
        "dim": torch.zeros(1, 3, 20, 20), "rot": torch.zeros(1, 2, 20, 20), "hm": torch.full((1, 3, 20, 20), -9.0),
    }
    pred["hm"][0, 1, 4, 7] = 3.0  # a pedestrian peak at cell (x 7, y 4)
    pred["hm"][0, 0, 12, 15] = -1.0  # sigmoid 0.27 > SCORE_THRESH 0.1
    pred["center"][0, :, 4, 7] = torch.tensor([0.25, 0.5])
    pred["center_z"][0, 0, 4, 7] = 0.7
    pred["dim"][0, :, 4, 7] = torch.log(torch.tensor([0.8, 0.6, 1.7]))
    pred["rot"][0, :, 4, 7] = torch.tensor([0.0, 1.0])  # cos 0, sin 1 -> pi / 2
    out = head.generate_predicted_boxes(1, [pred])[0]
    assert out["pred_labels"].tolist() == [2, 1]
    torch.testing.assert_close(out["pred_boxes"][0], torch.tensor([7.25 * 0.8, 4.5 * 0.8 - 8, 0.7, 0.8, 0.6, 1.7,
                                                                   math.pi / 2]), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["pred_scores"], torch.sigmoid(torch.tensor([3.0, -1.0])))

    head.model_cfg.POST_PROCESSING.SCORE_THRESH = 0.5
    assert head.generate_predicted_boxes(1, [pred])[0]["pred_labels"].tolist() == [2]
    head.model_cfg.POST_PROCESSING.POST_CENTER_LIMIT_RANGE = [0, -8, 1.0, 16, 8, 4]  # z 0.7 out of range
    assert len(head.generate_predicted_boxes(1, [pred])[0]["pred_boxes"]) == 0


def test_center_head_forward_train_loss_and_eval():
    torch.manual_seed(0)
    head = _small_center_head()
    features = torch.randn(2, 4, 20, 20)
    gt = torch.zeros(2, 2, 8)
    gt[0, 0] = torch.tensor([4.4, 0.4, 0.5, 4.8, 2.0, 1.6, 0.5, 1])
    gt[1, 0] = torch.tensor([10.0, -4.0, 0.1, 0.8, 0.8, 1.7, -0.2, 2])
    head.train()
    head({"spatial_features_2d": features, "gt_boxes": gt, "batch_size": 2})
    loss, tb = head.get_loss()
    assert set(tb) == {"hm_loss_head_0", "loc_loss_head_0", "rpn_loss"} and torch.isfinite(loss)
    loss.backward()
    assert head.heads_list[0].hm[-1].weight.grad is not None
    head.eval()
    with torch.no_grad():
        out = head({"spatial_features_2d": features, "batch_size": 2})
    assert len(out["final_box_dicts"]) == 2
    for d in out["final_box_dicts"]:
        assert d["pred_boxes"].shape[1] == 7 and d["pred_labels"].min() >= 1 and d["pred_labels"].max() <= 3


def test_center_head_rejects_bad_class_split():
    with pytest.raises(ValueError, match="CLASS_NAMES_EACH_HEAD"):
        _small_center_head(heads=[["Vehicle"]])


# -------------------------------------------------------------------------------------- NMS, post-proc
def _nms_cfg(thresh, pre=100, post=100, nms_type="nms_gpu"):
    return EasyDict(NMS_TYPE=nms_type, NMS_THRESH=thresh, NMS_PRE_MAXSIZE=pre, NMS_POST_MAXSIZE=post,
                    MULTI_CLASSES_NMS=False)


def _overlapping_boxes():
    """Box 0 and 1 overlap with BEV IoU 1/3 (a 4x2 box shifted by 2 m); box 2 is far away."""
    boxes = torch.tensor([[0.0, 0, 0, 4, 2, 1.5, 0], [2.0, 0, 0, 4, 2, 1.5, 0], [20.0, 5, 0, 4, 2, 1.5, 0.3]])
    return boxes, torch.tensor([0.9, 0.8, 0.3])


def test_class_agnostic_nms_thresholds_honoured():
    boxes, scores = _overlapping_boxes()
    keep, kept_scores = model_nms_utils.class_agnostic_nms(scores, boxes, _nms_cfg(0.5))
    assert keep.tolist() == [0, 1, 2]
    keep, kept_scores = model_nms_utils.class_agnostic_nms(scores, boxes, _nms_cfg(0.3))
    assert keep.tolist() == [0, 2] and kept_scores.tolist() == pytest.approx([0.9, 0.3])
    keep, _ = model_nms_utils.class_agnostic_nms(scores, boxes, _nms_cfg(0.5), score_thresh=0.5)
    assert keep.tolist() == [0, 1]
    keep, _ = model_nms_utils.class_agnostic_nms(scores, boxes, _nms_cfg(0.5, post=2))
    assert keep.tolist() == [0, 1]
    keep, _ = model_nms_utils.class_agnostic_nms(scores, boxes, _nms_cfg(0.5, pre=1))
    assert keep.tolist() == [0]
    keep, _ = model_nms_utils.class_agnostic_nms(scores, boxes, _nms_cfg(0.5), score_thresh=0.95)
    assert keep.numel() == 0
    with pytest.raises(ValueError, match="NMS_TYPE"):
        model_nms_utils.class_agnostic_nms(scores, boxes, _nms_cfg(0.5, nms_type="no_such_nms"))


def test_multi_classes_and_class_specific_nms():
    boxes, _ = _overlapping_boxes()
    cls_scores = torch.tensor([[0.9, 0.05], [0.8, 0.7], [0.05, 0.6]])
    scores, labels, kept = model_nms_utils.multi_classes_nms(cls_scores, boxes, _nms_cfg(0.3), score_thresh=0.1)
    assert labels.tolist() == [0, 1, 1] and scores.tolist() == pytest.approx([0.9, 0.7, 0.6])
    torch.testing.assert_close(kept, boxes[[0, 1, 2]])

    cfg = EasyDict(NMS_THRESH=[0.3, 0.5], NMS_PRE_MAXSIZE=[10, 10], NMS_POST_MAXSIZE=[10, 1])
    selected, sel_scores = model_nms_utils.class_specific_nms(torch.tensor([0.9, 0.8, 0.7]), boxes,
                                                              torch.tensor([0, 0, 1]), cfg)
    assert selected.tolist() == [0, 2]


def _fake_model(num_class=3, multi=False, score=0.1, thresh=0.3):
    post = EasyDict(RECALL_THRESH_LIST=[0.3, 0.7], SCORE_THRESH=score, OUTPUT_RAW_SCORE=False,
                    NMS_CONFIG=_nms_cfg(thresh))
    post.NMS_CONFIG.MULTI_CLASSES_NMS = multi
    return SimpleNamespace(model_cfg=EasyDict(POST_PROCESSING=post), num_class=num_class)


def test_post_processing_class_agnostic_and_recall():
    boxes, _ = _overlapping_boxes()
    logits = torch.logit(torch.tensor([[[0.9, 0.1, 0.1], [0.2, 0.8, 0.1], [0.05, 0.05, 0.08]]]))
    gt = torch.zeros(1, 3, 8)
    gt[0, 0] = torch.cat([boxes[0], torch.tensor([1.0])])
    gt[0, 1] = torch.tensor([40.0, 0, 0, 4, 2, 1.5, 0, 2])
    batch = {"batch_size": 1, "batch_box_preds": boxes[None], "batch_cls_preds": logits,
             "cls_preds_normalized": False, "gt_boxes": gt}
    preds, recall = post_processing(_fake_model(), batch)
    assert preds[0]["pred_labels"].tolist() == [1]  # box 1 suppressed (IoU 1/3 > 0.3), box 2 below SCORE_THRESH
    assert preds[0]["pred_scores"].tolist() == pytest.approx([0.9])
    assert recall == {"gt": 2, "roi_0.3": 0, "rcnn_0.3": 1, "roi_0.7": 0, "rcnn_0.7": 1}

    preds, _ = post_processing(_fake_model(thresh=0.5, score=0.01), batch)
    assert preds[0]["pred_labels"].tolist() == [1, 2, 3]


def test_post_processing_multi_class_labels_are_one_based():
    boxes, _ = _overlapping_boxes()
    probs = torch.tensor([[[0.9, 0.05, 0.0], [0.8, 0.7, 0.0], [0.05, 0.6, 0.2]]])
    batch = {"batch_size": 1, "batch_box_preds": boxes[None], "batch_cls_preds": probs, "cls_preds_normalized": True}
    preds, recall = post_processing(_fake_model(multi=True), batch)
    assert preds[0]["pred_labels"].tolist() == [1, 2, 2, 3] and recall == {}


def test_generate_recall_record_counts_only_real_gt():
    gt = torch.zeros(2, 3, 8)
    gt[0, 0] = torch.tensor([0.0, 0, 0, 4, 2, 1.5, 0, 1])
    pred = torch.tensor([[0.5, 0, 0, 4, 2, 1.5, 0]])  # 3D IoU 3.5/4.5 = 0.78
    recall = generate_recall_record(pred, {}, 0, {"gt_boxes": gt}, [0.5, 0.8])
    recall = generate_recall_record(torch.zeros(0, 7), recall, 1, {"gt_boxes": gt}, [0.5, 0.8])
    assert recall == {"gt": 1, "roi_0.5": 0, "rcnn_0.5": 1, "roi_0.8": 0, "rcnn_0.8": 0}
    assert generate_recall_record(pred, {}, 0, {}, [0.5]) == {}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU; the CPU path is tested above")
@pytest.mark.cuda
def test_heads_on_cuda_match_cpu():
    torch.manual_seed(0)
    gt = torch.zeros(1, 2, 8)
    gt[0, 0] = torch.tensor([4.4, 0.4, 0.5, 4.8, 2.0, 1.6, 0.5, 1])
    gt[0, 1] = torch.tensor([3.0, -1.0, -1.0, 3.9, 1.6, 1.56, 0.2, 2])
    for head, features in ((_small_anchor_head(), torch.randn(1, 8, 8, 8)),
                           (_small_center_head(), torch.randn(1, 4, 20, 20))):
        head.train()
        head({"spatial_features_2d": features, "gt_boxes": gt, "batch_size": 1})
        cpu_loss, _ = head.get_loss()
        head.cuda()
        head({"spatial_features_2d": features.cuda(), "gt_boxes": gt.cuda(), "batch_size": 1})
        gpu_loss, _ = head.get_loss()
        torch.testing.assert_close(gpu_loss.cpu(), cpu_loss, rtol=1e-4, atol=1e-5)
        head.eval()
        with torch.no_grad():
            out = head({"spatial_features_2d": features.cuda(), "batch_size": 1})
        assert all(t.is_cuda for t in out.values() if isinstance(t, torch.Tensor))
