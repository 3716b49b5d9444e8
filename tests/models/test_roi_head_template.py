"""RoIHeadTemplate and ProposalTargetLayer: sampling ratios on crafted IoUs, IoU-guided labels, seeded
sampling, the canonical RoI frame, NMS proposals, box decoding and the losses."""
import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.models.roi_heads import RoIHeadTemplate, __all__ as ROI_HEADS
from pcdet_trail.models.roi_heads.target_assigner.proposal_target_layer import ProposalTargetLayer


def target_cfg(**overrides) -> EasyDict:
    cfg = dict(BOX_CODER='ResidualCoder', ROI_PER_IMAGE=128, FG_RATIO=0.5, SAMPLE_ROI_BY_EACH_CLASS=True,
               CLS_SCORE_TYPE='roi_iou', CLS_FG_THRESH=0.75, CLS_BG_THRESH=0.25, CLS_BG_THRESH_LO=0.1,
               HARD_BG_RATIO=0.8, REG_FG_THRESH=0.55)
    cfg.update(overrides)
    return EasyDict(cfg)


def head_cfg(**target_overrides) -> EasyDict:
    return EasyDict(dict(
        DP_RATIO=0.3, TARGET_CONFIG=target_cfg(**target_overrides),
        NMS_CONFIG=dict(TRAIN=dict(NMS_TYPE='nms_gpu', MULTI_CLASSES_NMS=False, NMS_PRE_MAXSIZE=50,
                                   NMS_POST_MAXSIZE=8, NMS_THRESH=0.7)),
        LOSS_CONFIG=dict(CLS_LOSS='BinaryCrossEntropy', REG_LOSS='smooth-l1', CORNER_LOSS_REGULARIZATION=True,
                         LOSS_WEIGHTS=dict(rcnn_cls_weight=1.0, rcnn_reg_weight=1.0, rcnn_corner_weight=1.0,
                                           code_weights=[1.0] * 7))))


def crafted_overlaps(num_fg: int, num_hard: int, num_easy: int) -> torch.Tensor:
    """IoUs 0.8 (fg), 0.3 (hard bg: 0.1 <= IoU < 0.55), 0.05 (easy bg), shuffled."""
    values = torch.cat([torch.full((num_fg,), 0.8), torch.full((num_hard,), 0.3), torch.full((num_easy,), 0.05)])
    return values[torch.randperm(len(values), generator=torch.Generator().manual_seed(0))]


@pytest.mark.parametrize("num_fg, num_hard, num_easy, want_fg, want_hard", [
    (100, 80, 200, 64, 51),   # fg capped at FG_RATIO * 128; hard = int(64 * 0.8)
    (100, 20, 200, 64, 20),   # too few hard bg: all of them (drawn with replacement to 20 draws), rest easy
    (10, 100, 200, 10, 94),   # few fg: the bg fills up, 80 % of it hard
    (0, 120, 200, 0, 102),    # no fg
    (30, 0, 200, 30, 0),      # no hard bg: all bg easy
    (30, 50, 0, 30, 98),      # no easy bg: all bg hard
    (5, 0, 0, 128, 0),        # fg only: 128 fg draws with replacement
])
def test_subsample_rois_fractions(num_fg, num_hard, num_easy, want_fg, want_hard):
    layer = ProposalTargetLayer(target_cfg())
    overlaps = crafted_overlaps(num_fg, num_hard, num_easy)
    np.random.seed(0), torch.manual_seed(0)
    sampled = layer.subsample_rois(overlaps)
    picked = overlaps[sampled]
    assert sampled.shape == (128,)
    assert int((picked == 0.8).sum()) == want_fg and int((picked == 0.3).sum()) == want_hard
    assert int((picked == 0.05).sum()) == 128 - want_fg - want_hard
    fg = sampled[picked == 0.8]
    if num_fg >= want_fg:  # fg drawn without replacement while enough exist
        assert len(torch.unique(fg)) == len(fg)
    assert (picked[:want_fg] == 0.8).all()  # order: fg, then hard bg, then easy bg
    assert (picked[want_fg:want_fg + want_hard] == 0.3).all()


def test_subsample_without_fg_or_bg_is_a_clear_error():
    with pytest.raises(ValueError, match="no RoI is fg or bg"):
        ProposalTargetLayer(target_cfg()).subsample_rois(torch.zeros(0))  # a frame without RoIs
    with pytest.raises(KeyError, match="TARGET_CONFIG is missing ROI_PER_IMAGE"):
        ProposalTargetLayer(EasyDict({k: v for k, v in target_cfg().items() if k != 'ROI_PER_IMAGE'}))


def test_seeded_sampling_is_reproducible():
    overlaps = crafted_overlaps(100, 80, 200)
    draws = []
    for _ in range(2):
        np.random.seed(3), torch.manual_seed(3)
        draws.append(ProposalTargetLayer(target_cfg()).subsample_rois(overlaps))
    assert torch.equal(draws[0], draws[1])
    private = [ProposalTargetLayer(target_cfg(), generator=torch.Generator().manual_seed(5)).subsample_rois(overlaps)
               for _ in range(2)]
    assert torch.equal(private[0], private[1])


def box(x, y=0.0, heading=0.0, label=1):
    return [x, y, 0.0, 4.0, 2.0, 1.5, heading, label]


def test_forward_labels_from_ious_and_targets_in_roi_frame():
    """RoIs equal to a gt box (IoU 1), shifted by half its length (IoU 1/3) and far away (IoU 0)."""
    gt = torch.tensor([[box(10.0, heading=np.pi / 2), [0.0] * 8]])  # one padded row
    rois = torch.tensor([[box(10.0, heading=np.pi / 2)[:7], box(10.0, y=2.0, heading=np.pi / 2)[:7],
                          box(40.0)[:7]]])
    batch = dict(batch_size=1, rois=rois, roi_scores=torch.zeros(1, 3), roi_labels=torch.ones(1, 3, dtype=torch.long),
                 gt_boxes=gt)
    head = RoIHeadTemplate(num_class=1, model_cfg=head_cfg(ROI_PER_IMAGE=3, FG_RATIO=0.34))
    np.random.seed(0), torch.manual_seed(0)
    targets = head.assign_targets(batch)
    ious = targets['gt_iou_of_rois'][0]
    by_iou = {round(float(i), 3): k for k, i in enumerate(ious)}
    assert set(by_iou) == {1.0, 0.333, 0.0}
    labels = targets['rcnn_cls_labels'][0]
    assert labels[by_iou[1.0]] == 1 and labels[by_iou[0.0]] == 0
    assert labels[by_iou[0.333]] == pytest.approx((1 / 3 - 0.25) / 0.5, abs=1e-3)  # linear between the thresholds
    assert targets['reg_valid_mask'][0].tolist() == [int(float(i) > 0.55) for i in ious]
    # the shifted RoI sees the gt centre at (-2, 0) rotated into its frame (heading pi/2): (-2, 0) -> (-2 * 0, ...)
    k = by_iou[0.333]
    local = targets['gt_of_rois'][0, k]
    assert local[0:3].tolist() == pytest.approx([-2.0, 0.0, 0.0], abs=1e-5)
    assert local[6].item() == pytest.approx(0.0, abs=1e-5)
    assert torch.equal(targets['gt_of_rois_src'][0, k], gt[0, 0])


def test_opposite_heading_is_flipped_into_half_pi():
    gt = torch.tensor([[box(10.0, heading=np.pi / 2 + np.pi + 0.1)]])
    rois = torch.tensor([[box(10.0, heading=np.pi / 2)[:7]]])
    batch = dict(batch_size=1, rois=rois, roi_scores=torch.zeros(1, 1), roi_labels=torch.ones(1, 1, dtype=torch.long),
                 gt_boxes=gt)
    head = RoIHeadTemplate(num_class=1, model_cfg=head_cfg(ROI_PER_IMAGE=1))
    targets = head.assign_targets(batch)
    assert targets['gt_of_rois'][0, 0, 6].item() == pytest.approx(0.1, abs=1e-5)


def test_proposal_layer_nms_padding_and_labels():
    torch.manual_seed(0)
    centres = torch.tensor([[5.0, 0], [5.1, 0.05], [15, 3], [30, -4]])
    boxes = torch.cat([centres, torch.zeros(4, 1), torch.tensor([[4.0, 2.0, 1.5, 0.0]]).expand(4, 4)], dim=1)
    cls = torch.tensor([[0.9, 0.1], [0.8, 0.2], [0.1, 0.7], [0.3, 0.2]])
    head = RoIHeadTemplate(num_class=1, model_cfg=head_cfg())
    batch = head.proposal_layer(dict(batch_size=2, batch_box_preds=torch.stack([boxes, boxes.flip(0)]),
                                     batch_cls_preds=torch.stack([cls, cls.flip(0)])),
                                nms_config=head.model_cfg.NMS_CONFIG.TRAIN)
    assert batch['rois'].shape == (2, 8, 7) and batch['has_class_labels'] is True
    # the near-duplicate of the best box is suppressed; order by score; labels are 1-based
    assert batch['rois'][0, :3, 0].tolist() == pytest.approx([5.0, 15.0, 30.0])
    assert batch['roi_scores'][0, :3].tolist() == pytest.approx([0.9, 0.7, 0.3])
    assert batch['roi_labels'][0, :3].tolist() == [1, 2, 1] and (batch['roi_labels'][0, 3:] == 1).all()
    assert (batch['rois'][:, 3:] == 0).all() and torch.equal(batch['rois'][0], batch['rois'][1])
    flat = head.proposal_layer(dict(batch_size=2, batch_box_preds=torch.cat([boxes, boxes]),
                                    batch_cls_preds=torch.cat([cls, cls])[:, :1],
                                    batch_index=torch.tensor([0] * 4 + [1] * 4)),
                               nms_config=head.model_cfg.NMS_CONFIG.TRAIN)
    assert flat['has_class_labels'] is False and 'batch_index' not in flat
    with pytest.raises(ValueError, match="batch_cls_preds must have 2 dims"):
        head.proposal_layer(dict(batch_size=1, batch_box_preds=boxes, batch_cls_preds=cls[None],
                                 batch_index=torch.zeros(4)), nms_config=head.model_cfg.NMS_CONFIG.TRAIN)


def test_decoding_inverts_the_encoding_and_perfect_predictions_cost_nothing():
    torch.manual_seed(0)
    rois = torch.cat([torch.rand(1, 6, 3) * 20, torch.rand(1, 6, 3) + 1.5, torch.rand(1, 6, 1) * 6 - 3], dim=2)
    gt = rois + torch.cat([torch.randn(1, 6, 3) * 0.2, torch.randn(1, 6, 3) * 0.05, torch.randn(1, 6, 1) * 0.2], 2)
    gt = torch.cat([gt, torch.ones(1, 6, 1)], dim=2)
    batch = dict(batch_size=1, rois=rois, roi_scores=torch.zeros(1, 6), roi_labels=torch.ones(1, 6, dtype=torch.long),
                 gt_boxes=gt)
    head = RoIHeadTemplate(num_class=1, model_cfg=head_cfg(ROI_PER_IMAGE=6, FG_RATIO=1.0, REG_FG_THRESH=0.3))
    np.random.seed(0), torch.manual_seed(0)
    targets = head.assign_targets(batch)
    anchors = targets['rois'].view(-1, 7).clone()
    anchors[:, 0:3], anchors[:, 6] = 0, 0
    codes = head.box_coder.encode_torch(targets['gt_of_rois'][0, :, :7], anchors)  # perfect residuals
    _, decoded = head.generate_predicted_boxes(1, targets['rois'], torch.zeros(6, 1), codes)
    src = targets['gt_of_rois_src'][0, :, :7]
    assert torch.allclose(decoded[0, :, :6], src[:, :6], atol=1e-4)
    heading_diff = torch.remainder(decoded[0, :, 6] - src[:, 6] + np.pi / 2, np.pi) - np.pi / 2  # mod pi
    assert heading_diff.abs().max() < 1e-4
    targets.update(rcnn_reg=codes, rcnn_cls=torch.full((6, 1), 20.0))
    head.forward_ret_dict = targets
    loss, tb = head.get_loss()
    assert tb['rcnn_loss_reg'] < 1e-4 and tb['rcnn_loss_corner'] < 1e-4
    assert set(tb) == {'rcnn_loss_cls', 'rcnn_loss_reg', 'rcnn_loss_corner', 'rcnn_loss'}
    assert tb['rcnn_loss'] == pytest.approx(loss.item())


def test_loss_config_errors_and_registry():
    assert ROI_HEADS['RoIHeadTemplate'] is RoIHeadTemplate
    cfg = head_cfg()
    cfg.LOSS_CONFIG.CLS_LOSS = 'Focal'
    head = RoIHeadTemplate(num_class=1, model_cfg=cfg)
    head.forward_ret_dict = dict(rcnn_cls=torch.zeros(2, 1), rcnn_cls_labels=torch.zeros(1, 2))
    with pytest.raises(ValueError, match="CLS_LOSS must be"):
        head.get_box_cls_layer_loss(head.forward_ret_dict)
    with pytest.raises(RuntimeError, match="needs a training-mode forward"):
        RoIHeadTemplate(num_class=1, model_cfg=head_cfg()).get_loss()
