"""The two-stage CenterPoint of OpenPCDet (PVRCNN with a CenterHead RPN, waymo_models/pv_rcnn_with_centerhead_rpn.yaml):
state_dict equal to OpenPCDet's, the cfg file unchanged, CenterHead's boxes feeding the RoI head as `rois`
(`predict_boxes_when_training`; the RoI head's proposal NMS is then skipped), forward in train/eval mode on
the tiny cfg, the loss falls, the scripts end to end on simulated Waymo frames, and (with OPENPCDET_ROOT)
equality with OpenPCDet's own model code."""
import copy
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import two_stage_helpers as helpers
from pcdet_trail.models import dense_heads, detectors

CFG = "waymo_models/pv_rcnn_with_centerhead_rpn.yaml"
TINY = "waymo_models/pv_rcnn_with_centerhead_rpn_tiny.yaml"
PCR = [-12.8, -12.8, -2.0, 12.8, 12.8, 4.0]
BOXES = [[[5.0, 1.0, -0.9, 4.5, 2.0, 1.6, 0.3, 1], [-4.0, -3.0, -0.8, 0.8, 0.8, 1.8, 0.0, 2]],
         [[-6.0, 4.0, -0.9, 4.4, 1.9, 1.5, -1.0, 1], [3.0, -5.0, -0.9, 1.8, 0.6, 1.7, 0.5, 3]]]


# ------------------------------------------------------------------------------------ structure, cfgs
def test_state_dict_keys_order_shapes_equal_openpcdet():
    cfg = helpers.load_cfg(CFG)
    model = helpers.build(cfg)
    header = helpers.reference_header(f"cfgs/{CFG}")
    assert helpers.state_rows(model) == helpers.reference_rows(f"cfgs/{CFG}")
    assert len(model.state_dict()) == header["nkeys"]
    assert sum(p.numel() for p in model.parameters()) == header["nparams"]
    assert str([type(m).__name__ for m in model.module_list]) == header["module_list"]
    assert detectors.__all__["PVRCNN"] is type(model) and dense_heads.__all__["CenterHead"] is type(model.dense_head)
    assert model.dense_head.predict_boxes_when_training  # a ROI_HEAD is configured


def test_openpcdet_cfg_file_is_shipped_unchanged_and_the_tiny_cfg_has_the_same_key_names(tmp_path, monkeypatch):
    ours = helpers.REPO / "cfgs" / CFG
    assert helpers.sha256(ours) == helpers.OPENPCDET_CFG_SHA256[CFG]
    if os.environ.get("OPENPCDET_ROOT"):
        assert ours.read_bytes() == (Path(os.environ["OPENPCDET_ROOT"]) / "tools" / "cfgs" / CFG).read_bytes()
    monkeypatch.chdir(tmp_path)
    cfg = helpers.cfg_from_yaml_file(str(ours), helpers.EasyDict())
    assert cfg.MODEL.DENSE_HEAD.NAME == "CenterHead" and cfg.MODEL.ROI_HEAD.NAME == "PVRCNNHead"
    monkeypatch.chdir(helpers.REPO)
    full = [k for k, _, _ in helpers.reference_rows(f"cfgs/{CFG}") if not k.startswith("pfe.SA_layers")]
    tiny = [k for k in helpers.build(helpers.load_cfg(TINY)).state_dict() if not k.startswith("pfe.SA_layers")]
    assert set(tiny) <= set(full)  # fewer BEV blocks (LAYER_NUMS [2, 2]), else the same names
    assert [k for k in full if not k.startswith("backbone_2d")] == [k for k in tiny if not k.startswith("backbone_2d")]


# ---------------------------------------------------------------------------- CenterHead -> rois
def _center_head(predict_boxes_when_training=True):
    cfg = helpers.load_cfg(TINY)
    head_cfg = cfg.MODEL.DENSE_HEAD
    head_cfg.POST_PROCESSING.MAX_OBJ_PER_SAMPLE = 50
    head_cfg.POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE = 20
    torch.manual_seed(0)
    return dense_heads.__all__["CenterHead"](
        model_cfg=head_cfg, input_channels=16, num_class=3, class_names=cfg.CLASS_NAMES,
        grid_size=np.array([64, 64, 40]), point_cloud_range=np.array(PCR, dtype=np.float32),
        voxel_size=[0.4, 0.4, 0.15],
        predict_boxes_when_training=predict_boxes_when_training)


def _bev_batch():
    features = torch.randn(2, 16, 16, 16, generator=torch.Generator().manual_seed(0))
    return {"batch_size": 2, "spatial_features_2d": features, "gt_boxes": torch.tensor(BOXES)}


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_center_head_writes_rois_for_the_second_stage(mode):
    head = getattr(_center_head(), mode)()
    with torch.no_grad():
        out = head(helpers.fresh(_bev_batch()))
    assert "final_box_dicts" not in out and out["has_class_labels"] is True
    rois, scores, labels = out["rois"], out["roi_scores"], out["roi_labels"]
    assert rois.shape[0] == 2 and rois.shape[2] == 7 and 1 <= rois.shape[1] <= 20
    assert scores.shape == labels.shape == rois.shape[:2] and labels.dtype == torch.long
    for b in range(2):  # each frame: its boxes first (1-based labels, scores >= SCORE_THRESH), then zero padding
        n = int((labels[b] > 0).sum())
        assert set(labels[b, :n].tolist()) <= {1, 2, 3} and (labels[b, n:] == 0).all()
        assert (scores[b, :n] >= 0.1).all() and (rois[b, n:] == 0).all() and (scores[b, n:] == 0).all()
    if mode == "train":
        assert {"pred_dicts", "target_dicts"} <= set(head.forward_ret_dict)
        loss, tb = head.get_loss()
        assert torch.isfinite(loss) and {"hm_loss_head_0", "loc_loss_head_0", "rpn_loss"} <= set(tb)


def test_without_a_second_stage_the_head_writes_final_box_dicts_and_no_rois():
    head = _center_head(predict_boxes_when_training=False).eval()
    with torch.no_grad():
        out = head(helpers.fresh(_bev_batch()))
    assert "rois" not in out and len(out["final_box_dicts"]) == 2


def test_reorder_rois_keeps_one_zero_roi_when_nothing_is_predicted():
    empty = {"pred_boxes": torch.zeros(0, 7), "pred_scores": torch.zeros(0), "pred_labels": torch.zeros(0).long()}
    one = {"pred_boxes": torch.ones(1, 7), "pred_scores": torch.full((1,), 0.5), "pred_labels": torch.full((1,), 2)}
    rois, scores, labels = dense_heads.__all__["CenterHead"].reorder_rois_for_refining(2, [empty, empty])
    assert rois.shape == (2, 1, 7) and (rois == 0).all() and (labels == 0).all()
    rois, scores, labels = dense_heads.__all__["CenterHead"].reorder_rois_for_refining(2, [empty, one])
    assert rois[1, 0].tolist() == [1.0] * 7 and labels.tolist() == [[0], [2]] and scores.tolist() == [[0.0], [0.5]]


# ------------------------------------------------------------------------------------- tiny model
def small_setup(seed=0):
    cfg = helpers.load_cfg(TINY)
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = PCR
    cfg.MODEL.PFE.NUM_KEYPOINTS = 256
    dense = cfg.MODEL.DENSE_HEAD.POST_PROCESSING
    dense.MAX_OBJ_PER_SAMPLE = 100  # a 16 x 16 map: OpenPCDet's top-k needs K <= 256
    dense.NMS_CONFIG.NMS_POST_MAXSIZE = 32
    head = cfg.MODEL.ROI_HEAD
    head.TARGET_CONFIG.ROI_PER_IMAGE = 32
    head.ROI_GRID_POOL.GRID_SIZE = 3
    return cfg, helpers.build(cfg, PCR, seed), helpers.synthetic_batch(cfg, PCR, BOXES, seed=seed)


def test_forward_train_and_eval_keys_and_shapes(monkeypatch):
    _, model, batch = small_setup()
    nms_calls = []
    from pcdet_trail.models.roi_heads import roi_head_template
    original = roi_head_template.class_agnostic_nms
    monkeypatch.setattr(roi_head_template, "class_agnostic_nms", lambda **kw: nms_calls.append(1) or original(**kw))
    model.train()
    data = helpers.fresh(batch)
    ret, tb, disp = model(data)
    assert set(ret) == {"loss"} and torch.isfinite(ret["loss"]) and disp == {}
    assert {"hm_loss_head_0", "loc_loss_head_0", "rpn_loss", "point_loss_cls", "rcnn_loss_cls", "rcnn_loss_reg",
            "rcnn_loss"} <= set(tb)
    assert data["rois"].shape == (2, 32, 7)  # sampled from CenterHead's boxes
    assert model.roi_head.forward_ret_dict["rcnn_cls"].shape == (64, 1)
    ret["loss"].backward()
    params = dict(model.named_parameters())
    for key in ("dense_head.heads_list.0.hm.1.weight", "pfe.vsa_point_feature_fusion.0.weight",
                "point_head.cls_layers.0.weight", "roi_head.shared_fc_layer.0.weight", "backbone_3d.conv1.0.0.weight"):
        assert params[key].grad is not None and params[key].grad.abs().sum() > 0, key

    model.eval()
    data = helpers.fresh(batch)
    with torch.no_grad():
        pred_dicts, recall = model(data)
    assert not nms_calls  # CenterHead's rois replaced the RoI head's proposal NMS in both modes
    assert data["rois"].shape[0] == 2 and data["rois"].shape[1] <= 32 and data["has_class_labels"] is True
    assert data["point_coords"].shape == (512, 4) and data["batch_cls_preds"].shape[2] == 1
    assert recall["gt"] == 4 and {"roi_0.3", "rcnn_0.7"} <= set(recall)
    for d in pred_dicts:
        assert set(d) == {"pred_boxes", "pred_scores", "pred_labels"} and d["pred_boxes"].shape[1] == 7
        assert set(d["pred_labels"].tolist()) <= {1, 2, 3} and (d["pred_scores"] >= 0.1).all()


def test_loss_falls_in_a_few_steps():
    _, model, batch = small_setup(seed=1)
    losses = helpers.train_steps(model, batch, steps=6)
    assert np.isfinite(losses).all()
    assert np.mean(losses[-2:]) < 0.7 * np.mean(losses[:2]), losses


# ---------------------------------------------------------------------------------------- oracle
@pytest.mark.skipif(not os.environ.get("OPENPCDET_ROOT"), reason="needs an OpenPCDet checkout in OPENPCDET_ROOT")
def test_equals_openpcdet_model_code():
    pytest.importorskip("spconv.pytorch", reason="OpenPCDet's backbone needs spconv")
    sys.path.insert(0, str(helpers.REPO / "benchmarks"))
    import compare_openpcdet_voxel_rcnn as compare

    cfg, _, _ = small_setup()
    saved = compare.snapshot()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = compare.compare_all(Path(os.environ["OPENPCDET_ROOT"]), copy.deepcopy(cfg), frames=2, num_points=4000,
                                   seed=0, modes=("eval", "train"))
    finally:
        compare.uninstall_openpcdet(saved)
        torch.set_num_threads(threads)
    failed = [r for r in rows if not r[2]]
    assert rows and not failed, failed[:5]
    assert any("pred_dicts.[0].pred_boxes" in r[0] for r in rows) and any("param grads" in r[0] for r in rows)


# ------------------------------------------------------------------------------------ scripts, e2e
@pytest.mark.slow
def test_waymo_train_and_test_scripts_end_to_end(tmp_path):
    """scripts/train.py then scripts/test.py with pv_rcnn_with_centerhead_rpn_tiny.yaml on 2 simulated Waymo frames."""
    keypoints = "MODEL:\n    PFE:\n        NUM_KEYPOINTS: 512\n"
    state, log = helpers.scripts_end_to_end(tmp_path, TINY, "waymo", extra_cfg=keypoints)
    assert "dense_head.heads_list.0.hm.1.weight" in state and "roi_head.shared_fc_layer.0.weight" in state
    assert "VEHICLE" in log and "recall_roi_0.3" in log


# ------------------------------------------------------------------- the KITTI two-stage CenterPoint (ours)
KITTI_TINY = "kitti_models/pv_rcnn_centerhead_tiny.yaml"
KITTI_PCR = [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]
KITTI_BOXES = [[[8.0, 1.0, -0.9, 3.9, 1.6, 1.56, 0.3, 1], [15.0, -3.0, -0.85, 0.8, 0.6, 1.73, 1.2, 2]],
               [[12.0, -1.5, -0.9, 4.2, 1.7, 1.5, -0.4, 1], [0.0] * 8]]


def test_kitti_two_stage_centerpoint_is_pv_rcnn_tiny_with_a_center_head():
    """Its keys are PV-RCNN-tiny's outside the first stage (so SECOND-tiny's pre-training fits it the same way) and
    the Waymo two-stage CenterPoint's CenterHead keys for three classes; it trains (the loss falls) and predicts
    KITTI's labels."""
    cfg = helpers.load_cfg(KITTI_TINY)
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = KITTI_PCR
    cfg.MODEL.PFE.NUM_KEYPOINTS = 256
    cfg.MODEL.ROI_HEAD.TARGET_CONFIG.ROI_PER_IMAGE = 32
    cfg.MODEL.DENSE_HEAD.POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE = 32
    model = helpers.build(cfg, KITTI_PCR, seed=1)
    assert [type(m).__name__ for m in model.module_list] == [
        "MeanVFE", "VoxelBackBone8x", "HeightCompression", "VoxelSetAbstraction", "BaseBEVBackbone", "CenterHead",
        "PointHeadSimple", "PVRCNNHead"]
    pv = helpers.build(helpers.load_cfg("kitti_models/pv_rcnn_tiny.yaml"), KITTI_PCR).state_dict()
    ours = model.state_dict()
    assert {k: v.shape for k, v in ours.items() if not k.startswith("dense_head.")} == \
        {k: v.shape for k, v in pv.items() if not k.startswith("dense_head.")}
    waymo = helpers.build(helpers.load_cfg(TINY)).state_dict()
    assert [k for k in ours if k.startswith("dense_head.")] == [k for k in waymo if k.startswith("dense_head.")]
    batch = helpers.synthetic_batch(cfg, KITTI_PCR, KITTI_BOXES, seed=1)
    losses = helpers.train_steps(model, batch, steps=6)
    assert np.isfinite(losses).all() and np.mean(losses[-2:]) < 0.7 * np.mean(losses[:2]), losses
    model.eval()
    with torch.no_grad():
        pred_dicts, _ = model(helpers.fresh(batch))
    # label 0: a zero RoI that pads a frame with fewer CenterHead boxes than the batch's most, refined and kept as
    # OpenPCDet's CenterHead.reorder_rois_for_refining + post_processing do (kept equal to OpenPCDet)
    labels = [set(d["pred_labels"].tolist()) for d in pred_dicts]
    assert len(pred_dicts) == 2 and all(x <= {0, 1, 2, 3} for x in labels) and any(x & {1, 2, 3} for x in labels)
