"""PointHeadTemplate / PointHeadSimple / PointHeadBox: hand-made point targets, losses, decoding, batch_dict keys."""
import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.models import dense_heads
from pcdet_trail.models.dense_heads import PointHeadBox, PointHeadSimple

MEAN_SIZE = [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]


def box_head_cfg():
    return EasyDict({
        'NAME': 'PointHeadBox', 'CLS_FC': [16, 16], 'REG_FC': [16], 'CLASS_AGNOSTIC': False,
        'USE_POINT_FEATURES_BEFORE_FUSION': False,
        'TARGET_CONFIG': {'GT_EXTRA_WIDTH': [0.2, 0.2, 0.2], 'BOX_CODER': 'PointResidualCoder',
                          'BOX_CODER_CONFIG': {'use_mean_size': True, 'mean_size': MEAN_SIZE}},
        'LOSS_CONFIG': {'LOSS_REG': 'WeightedSmoothL1Loss',
                        'LOSS_WEIGHTS': {'point_cls_weight': 1.0, 'point_box_weight': 1.0, 'code_weights': [1.0] * 8}},
    })


def simple_head_cfg():
    return EasyDict({'NAME': 'PointHeadSimple', 'CLS_FC': [16], 'CLASS_AGNOSTIC': True,
                     'USE_POINT_FEATURES_BEFORE_FUSION': False, 'TARGET_CONFIG': {'GT_EXTRA_WIDTH': [0.2, 0.2, 0.2]},
                     'LOSS_CONFIG': {'LOSS_REG': 'smooth-l1', 'LOSS_WEIGHTS': {'point_cls_weight': 1.0}}})


# frame 0: a car (4 x 2 x 2, heading 0) at the origin-ish, a pedestrian, a car rotated by pi/2, one padding row
GT_BOXES = torch.tensor([
    [[1.0, 1.0, 0.0, 4.0, 2.0, 2.0, 0.0, 1], [10.0, 0.0, 0.0, 1.0, 1.0, 2.0, 0.0, 2],
     [20.0, 0.0, 0.0, 4.0, 2.0, 2.0, np.pi / 2, 1], [0.0] * 8],
    [[5.0, 5.0, 0.0, 2.0, 2.0, 2.0, 0.3, 3], [0.0] * 8, [0.0] * 8, [0.0] * 8],
])
# (frame, x, y, z) -> expected class label (0 background, -1 in the 0.2 m band around a box)
POINTS_AND_LABELS = [
    ((0, 1.5, 1.5, 0.5), 1),      # inside the car
    ((0, 3.05, 1.0, 0.0), -1),    # 0.05 m beyond the car's +x face: inside the enlarged box only
    ((0, 3.5, 1.0, 0.0), 0),      # beyond the band
    ((0, 10.0, 0.2, 0.9), 2),     # inside the pedestrian
    ((0, 20.0, 1.8, 0.0), 1),     # inside the rotated car: its length runs along y
    ((0, 21.8, 0.0, 0.0), 0),     # 1.8 m along x would be inside unrotated, but the rotated box is 2 m wide
    ((0, 21.05, 0.0, 0.0), -1),   # in the band of the rotated box's side
    ((1, 5.0, 5.0, 0.0), 3),      # frame 1's cyclist
    ((1, 1.5, 1.5, 0.5), 0),      # frame 0's car does not exist in frame 1
]


def hand_made_points():
    points = torch.tensor([p for p, _ in POINTS_AND_LABELS], dtype=torch.float32)
    labels = torch.tensor([label for _, label in POINTS_AND_LABELS])
    return points, labels


def test_registered_under_openpcdet_names():
    for name in ('PointHeadTemplate', 'PointHeadSimple', 'PointHeadBox'):
        assert dense_heads.__all__[name].__name__ == name


def test_point_targets_on_a_hand_made_case():
    head = PointHeadBox(num_class=3, input_channels=8, model_cfg=box_head_cfg())
    points, expected = hand_made_points()
    targets = head.assign_targets({'point_coords': points, 'gt_boxes': GT_BOXES})
    assert targets['point_cls_labels'].tolist() == expected.tolist()
    box_labels = targets['point_box_labels']  # (N, 8)
    fg = expected > 0
    assert torch.all(box_labels[~fg] == 0)
    owner = torch.tensor([0, 1, 2, 0])  # gt row of each fg point, in order
    frame = torch.tensor([0, 0, 0, 1])
    gt = GT_BOXES[frame, owner]
    codes = head.box_coder.encode_torch(gt[:, :7], points[fg, 1:4], gt[:, 7].long())
    assert torch.allclose(box_labels[fg], codes)
    # the codes decode back to the gt boxes
    decoded = head.box_coder.decode_torch(box_labels[fg], points[fg, 1:4], gt[:, 7].long())
    assert torch.allclose(decoded, gt[:, :7], atol=1e-5)


def test_single_class_head_labels_foreground_as_one():
    head = PointHeadSimple(num_class=1, input_channels=8, model_cfg=simple_head_cfg())
    points, expected = hand_made_points()
    labels = head.assign_targets({'point_coords': points, 'gt_boxes': GT_BOXES})['point_cls_labels']
    assert labels.tolist() == torch.where(expected > 0, 1, expected).tolist()


def test_ball_constraint_drops_points_far_from_the_centre():
    head = PointHeadBox(num_class=3, input_channels=8, model_cfg=box_head_cfg())
    points = torch.tensor([[0, 1.2, 1.0, 0.0], [0, 2.9, 1.0, 0.0]])  # both inside the car; 1.02 m and 2.15 m from (x, y, z + dz / 2)
    out = head.assign_stack_targets(points, GT_BOXES, set_ignore_flag=False, use_ball_constraint=True,
                                    central_radius=1.5, ret_part_labels=True)
    assert out['point_cls_labels'].tolist() == [1, 0]
    assert torch.allclose(out['point_part_labels'][0], torch.tensor([0.55, 0.5, 0.5]))


def test_forward_keys_eval_and_train():
    torch.manual_seed(0)
    points, _ = hand_made_points()
    features = torch.randn(points.shape[0], 8)
    head = PointHeadBox(num_class=3, input_channels=8, model_cfg=box_head_cfg(), predict_boxes_when_training=True)
    head.eval()
    out = head({'point_features': features, 'point_coords': points, 'batch_size': 2})
    assert out['point_cls_scores'].shape == (9,)
    assert out['batch_cls_preds'].shape == (9, 3) and out['batch_box_preds'].shape == (9, 7)
    assert torch.equal(out['batch_index'], points[:, 0]) and out['cls_preds_normalized'] is False
    head.train()
    head({'point_features': features, 'point_coords': points, 'batch_size': 2, 'gt_boxes': GT_BOXES})
    assert set(head.forward_ret_dict) == {'point_cls_preds', 'point_box_preds', 'point_cls_labels', 'point_box_labels'}
    loss, tb = head.get_loss()
    assert set(tb) == {'point_loss_cls', 'point_pos_num', 'point_loss_box'} and tb['point_pos_num'] == 4
    assert torch.isfinite(loss) and loss.item() == pytest.approx(tb['point_loss_cls'] + tb['point_loss_box'], rel=1e-5)

    simple = PointHeadSimple(num_class=1, input_channels=8, model_cfg=simple_head_cfg())
    out = simple.eval()({'point_features': features, 'point_coords': points, 'batch_size': 2})
    assert out['point_cls_scores'].shape == (9,) and 'batch_box_preds' not in out


def test_cls_loss_matches_a_hand_computed_focal_loss():
    head = PointHeadSimple(num_class=1, input_channels=8, model_cfg=simple_head_cfg())
    logits = torch.tensor([[2.0], [-1.0], [0.5], [3.0]])
    labels = torch.tensor([1, 0, -1, 1])
    head.forward_ret_dict = {'point_cls_preds': logits, 'point_cls_labels': labels}
    loss, tb = head.get_cls_layer_loss()
    p = torch.sigmoid(logits[:, 0])
    target = torch.tensor([1.0, 0.0, 0.0, 1.0])
    alpha = torch.where(target > 0, 0.25, 0.75)
    pt = torch.where(target > 0, 1 - p, p)
    bce = -(target * torch.log(p) + (1 - target) * torch.log(1 - p))
    expected = (alpha * pt ** 2 * bce * torch.tensor([1.0, 1.0, 0.0, 1.0])).sum() / 2  # 2 positives
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5) and tb['point_pos_num'] == 2


def test_loss_falls_in_a_few_steps():
    torch.manual_seed(0)
    points, _ = hand_made_points()
    features = torch.randn(points.shape[0], 8)
    head = PointHeadBox(num_class=3, input_channels=8, model_cfg=box_head_cfg())
    head.train()
    optimizer = torch.optim.Adam(head.parameters(), lr=0.01)
    losses = []
    for _ in range(20):
        optimizer.zero_grad()
        head({'point_features': features, 'point_coords': points, 'batch_size': 2, 'gt_boxes': GT_BOXES})
        loss, _ = head.get_loss()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_bad_inputs_raise_clear_errors():
    head = PointHeadBox(num_class=3, input_channels=8, model_cfg=box_head_cfg())
    points, _ = hand_made_points()
    with pytest.raises(ValueError, match=r"gt_boxes: expected \(B, M, 8\)"):
        head.assign_stack_targets(points, GT_BOXES[..., :7], extend_gt_boxes=GT_BOXES[..., :7])
    with pytest.raises(KeyError, match="gt_boxes"):
        head.assign_targets({'point_coords': points})
    cfg = box_head_cfg()
    cfg.TARGET_CONFIG.BOX_CODER = 'NoSuchCoder'
    with pytest.raises(ValueError, match="BOX_CODER 'NoSuchCoder'"):
        PointHeadBox(num_class=3, input_channels=8, model_cfg=cfg)
