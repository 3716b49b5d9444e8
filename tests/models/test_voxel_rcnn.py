"""Voxel R-CNN (VoxelRCNN + VoxelRCNNHead, with MeanVFE + AnchorHeadSingle or DynMeanVFE + CenterHead):
state_dict equal to OpenPCDet's for kitti_models/voxel_rcnn_car.yaml and
waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml, the cfg files unchanged, the voxel RoI pooling on
hand-made sparse tensors, forward in train/eval mode on the tiny cfgs, the loss falls, the scripts end to end,
and (with OPENPCDET_ROOT) equality with OpenPCDet's own model code."""
import copy
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import two_stage_helpers as helpers
from pcdet_trail.models import detectors, roi_heads
from pcdet_trail.models.backbones_3d import vfe
from pcdet_trail.models.roi_heads.voxelrcnn_head import grid_voxel_coords
from pcdet_trail.ops import spconv
from pcdet_trail.utils.errors import ConfigError

FULL = ["kitti_models/voxel_rcnn_car.yaml", "waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml"]
KITTI_PCR = [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]
WAYMO_PCR = [-12.8, -12.8, -2.0, 12.8, 12.8, 4.0]
KITTI_BOXES = [[[8.0, 1.0, -0.9, 3.9, 1.6, 1.56, 0.3, 1], [15.0, -3.0, -0.85, 4.1, 1.7, 1.5, 1.2, 1]],
               [[12.0, -1.5, -0.9, 4.2, 1.7, 1.5, -0.4, 1], [0.0] * 8]]
WAYMO_BOXES = [[[5.0, 1.0, -0.9, 4.5, 2.0, 1.6, 0.3, 1], [-4.0, -3.0, -0.8, 0.8, 0.8, 1.8, 0.0, 2]],
               [[-6.0, 4.0, -0.9, 4.4, 1.9, 1.5, -1.0, 1], [3.0, -5.0, -0.9, 1.8, 0.6, 1.7, 0.5, 3]]]


# ------------------------------------------------------------------------------------ structure, cfgs
@pytest.mark.parametrize("cfg_rel", FULL)
def test_state_dict_keys_order_shapes_equal_openpcdet(cfg_rel):
    cfg = helpers.load_cfg(cfg_rel)
    model = helpers.build(cfg)
    header = helpers.reference_header(f"cfgs/{cfg_rel}")
    assert helpers.state_rows(model) == helpers.reference_rows(f"cfgs/{cfg_rel}")
    assert len(model.state_dict()) == header["nkeys"]
    assert sum(p.numel() for p in model.parameters()) == header["nparams"]
    assert str([type(m).__name__ for m in model.module_list]) == header["module_list"]
    assert detectors.__all__["VoxelRCNN"] is type(model) and roi_heads.__all__["VoxelRCNNHead"] is type(model.roi_head)
    assert vfe.__all__[cfg.MODEL.VFE.NAME] is type(model.vfe)


@pytest.mark.parametrize("cfg_rel", FULL)
def test_openpcdet_cfg_files_are_shipped_unchanged(cfg_rel, tmp_path, monkeypatch):
    ours = helpers.REPO / "cfgs" / cfg_rel
    assert helpers.sha256(ours) == helpers.OPENPCDET_CFG_SHA256[cfg_rel]
    root = os.environ.get("OPENPCDET_ROOT")
    if root:
        assert ours.read_bytes() == (Path(root) / "tools" / "cfgs" / cfg_rel).read_bytes()
    monkeypatch.chdir(tmp_path)  # _BASE_CONFIG_ resolves from any working directory
    cfg = helpers.cfg_from_yaml_file(str(ours), helpers.EasyDict())
    assert cfg.MODEL.NAME == "VoxelRCNN" and cfg.MODEL.ROI_HEAD.ROI_GRID_POOL.FEATURES_SOURCE == [
        "x_conv2", "x_conv3", "x_conv4"]
    assert cfg.DATA_CONFIG.POINT_CLOUD_RANGE[0] in (0, -75.2)


@pytest.mark.parametrize("full,tiny", [(FULL[0], "kitti_models/voxel_rcnn_car_tiny.yaml"),
                                       (FULL[1], "waymo_models/voxel_rcnn_with_centerhead_dyn_voxel_tiny.yaml")])
def test_tiny_cfgs_build_the_same_modules_and_key_names(full, tiny):
    keys_full = [k for k, _, _ in helpers.reference_rows(f"cfgs/{full}")]
    model = helpers.build(helpers.load_cfg(tiny))
    keys_tiny = list(model.state_dict())
    assert set(keys_tiny) <= set(keys_full)  # fewer BEV blocks (LAYER_NUMS [2, 2]), else the same names
    assert [k for k in keys_full if not k.startswith("backbone_2d")] == \
        [k for k in keys_tiny if not k.startswith("backbone_2d")]
    assert sum(p.numel() for p in model.parameters()) < 3e6


def test_head_refuses_a_cls_stack_that_openpcdets_reg_stack_cannot_read():
    cfg = helpers.load_cfg("kitti_models/voxel_rcnn_car_tiny.yaml")
    head_cfg = copy.deepcopy(cfg.MODEL.ROI_HEAD)
    head_cfg.CLS_FC = [128, 64]
    channels = {"x_conv2": 32, "x_conv3": 64, "x_conv4": 64}
    with pytest.raises(ConfigError, match="CLS_FC must end at SHARED_FC"):
        roi_heads.__all__["VoxelRCNNHead"](backbone_channels=channels, model_cfg=head_cfg, point_cloud_range=KITTI_PCR,
                                           voxel_size=[0.1, 0.1, 0.1])
    with pytest.raises(ConfigError, match="backbone_channels"):
        roi_heads.__all__["VoxelRCNNHead"](backbone_channels=None, model_cfg=cfg.MODEL.ROI_HEAD,
                                           point_cloud_range=KITTI_PCR, voxel_size=[0.1, 0.1, 0.1])
    head_cfg = copy.deepcopy(cfg.MODEL.ROI_HEAD)
    head_cfg.ROI_GRID_POOL.FEATURES_SOURCE = ["x_conv2", "x_conv5"]
    with pytest.raises(ConfigError, match="x_conv5"):
        roi_heads.__all__["VoxelRCNNHead"](backbone_channels=channels, model_cfg=head_cfg, point_cloud_range=KITTI_PCR,
                                           voxel_size=[0.1, 0.1, 0.1])


# ------------------------------------------------------------------------------- hand-made pooling
def test_grid_cells_floor_toward_minus_infinity_like_openpcdet():
    xyz = torch.tensor([[[0.05, -12.75, -2.95], [-0.05, -12.85, -3.05], [25.55, 12.75, 0.95]]])
    cells = grid_voxel_coords(xyz, KITTI_PCR, [0.1, 0.1, 0.1])
    assert cells.tolist() == [[[0.0, 0.0, 0.0], [-1.0, -1.0, -1.0], [255.0, 255.0, 39.0]]]


def test_voxel_to_row_table_of_a_sparse_tensor():
    from pcdet_trail.utils import common_utils
    indices = torch.tensor([[1, 0, 2, 3], [0, 1, 0, 0], [1, 1, 1, 1]], dtype=torch.int32)
    table = common_utils.generate_voxel2pinds(spconv.SparseConvTensor(torch.zeros(3, 2), indices, [2, 3, 4], 2))
    assert table.shape == (2, 2, 3, 4) and table.dtype == torch.int32
    assert (table[1, 0, 2, 3], table[0, 1, 0, 0], table[1, 1, 1, 1]) == (0, 1, 2) and int((table >= 0).sum()) == 3
    assert int(table.sum()) == 3 - (2 * 2 * 3 * 4 - 3)  # -1 everywhere else


def _head(grid_size=2):
    cfg = helpers.load_cfg("kitti_models/voxel_rcnn_car_tiny.yaml").MODEL.ROI_HEAD
    cfg.ROI_GRID_POOL.GRID_SIZE = grid_size
    cfg.ROI_GRID_POOL.FEATURES_SOURCE = ["x_conv2"]
    torch.manual_seed(0)
    head = roi_heads.__all__["VoxelRCNNHead"](backbone_channels={"x_conv2": 8}, model_cfg=cfg,
                                              point_cloud_range=KITTI_PCR, voxel_size=[0.1, 0.1, 0.1], num_class=1)
    return head.eval()


def test_roi_grid_pool_reads_the_voxels_around_each_roi_and_empty_rois_get_one_constant():
    head = _head()
    # x_conv2 (stride 2: 0.2 m voxels) sites of frame 0 around (10, 0, -1); frame 1 has one far site
    cells = [(0, z, y, x) for z in (9, 10) for y in (62, 63, 64, 65) for x in (48, 49, 50, 51)] + [(1, 2, 2, 2)]
    indices = torch.tensor(cells, dtype=torch.int32)
    features = torch.rand(len(cells), 8, generator=torch.Generator().manual_seed(0)) + 0.5
    sparse = spconv.SparseConvTensor(features, indices, [20, 128, 128], 2)
    rois = torch.tensor([[[10.0, 0.0, -1.0, 0.6, 0.6, 0.3, 0.0], [20.0, 8.0, 0.0, 1.0, 1.0, 1.0, 0.0]],
                         [[10.0, 0.0, -1.0, 0.6, 0.6, 0.3, 0.0], [0.0] * 7]])
    batch = {"batch_size": 2, "rois": rois, "multi_scale_3d_features": {"x_conv2": sparse},
             "multi_scale_3d_strides": {"x_conv2": 2}}
    with torch.no_grad():
        pooled = head.roi_grid_pool(batch)  # (B * N, G^3, C)
        scaled = head.roi_grid_pool(dict(batch, multi_scale_3d_features={"x_conv2": spconv.SparseConvTensor(
            features * 2, indices, [20, 128, 128], 2)}))
    assert pooled.shape == (4, 8, 32)
    empty = pooled[1, 0]
    for r in (1, 2, 3):  # frame 0's far RoI, frame 1's RoI (frame 1 has no site near it), the padded RoI
        assert torch.allclose(pooled[r], empty.expand(8, -1))
    assert not torch.allclose(pooled[0], empty.expand(8, -1))
    assert not torch.allclose(scaled[0], pooled[0]) and torch.allclose(scaled[1:], pooled[1:])
    rcnn_cls, rcnn_reg = head.fc_heads(pooled)
    assert rcnn_cls.shape == (4, 1) and rcnn_reg.shape == (4, 7)


# ------------------------------------------------------------------------------------- tiny models
SMALL = {
    "kitti": ("kitti_models/voxel_rcnn_car_tiny.yaml", KITTI_PCR, KITTI_BOXES),
    "waymo_dyn": ("waymo_models/voxel_rcnn_with_centerhead_dyn_voxel_tiny.yaml", WAYMO_PCR, WAYMO_BOXES),
}


def small_setup(name, seed=0):
    cfg_rel, pcr, boxes = SMALL[name]
    cfg = helpers.load_cfg(cfg_rel)
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = pcr
    head = cfg.MODEL.ROI_HEAD
    head.NMS_CONFIG.TRAIN.NMS_POST_MAXSIZE = 64
    head.NMS_CONFIG.TEST.NMS_POST_MAXSIZE = 32
    head.TARGET_CONFIG.ROI_PER_IMAGE = 32
    head.ROI_GRID_POOL.GRID_SIZE = 3
    if cfg.MODEL.DENSE_HEAD.NAME == "CenterHead":  # a 16 x 16 map: OpenPCDet's top-k needs K <= 256
        cfg.MODEL.DENSE_HEAD.POST_PROCESSING.MAX_OBJ_PER_SAMPLE = 100
        cfg.MODEL.DENSE_HEAD.POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE = 32
    return cfg, helpers.build(cfg, pcr, seed), helpers.synthetic_batch(cfg, pcr, boxes, seed=seed)


@pytest.mark.parametrize("name", sorted(SMALL))
def test_forward_train_and_eval_keys_and_shapes(name):
    cfg, model, batch = small_setup(name)
    model.train()
    data = helpers.fresh(batch)
    ret, tb, disp = model(data)
    assert set(ret) == {"loss"} and torch.isfinite(ret["loss"]) and disp == {}
    assert {"rcnn_loss_cls", "rcnn_loss_reg", "rcnn_loss"} <= set(tb)
    assert ({"rpn_loss_cls", "rpn_loss_loc"} if name == "kitti" else {"hm_loss_head_0", "loc_loss_head_0"}) <= set(tb)
    assert data["rois"].shape == (2, 32, 7) and data["roi_labels"].shape == (2, 32)  # the sampled RoIs
    assert model.roi_head.forward_ret_dict["rcnn_cls"].shape == (64, 1)
    assert model.roi_head.forward_ret_dict["rcnn_reg"].shape == (64, 7)
    if name == "waymo_dyn":  # DynMeanVFE voxelized the raw points itself
        assert "voxels" not in batch and data["voxel_coords"].dtype == torch.int32
        assert data["voxel_features"].shape == (len(data["voxel_coords"]), 5)
    ret["loss"].backward()
    params = dict(model.named_parameters())
    for key in ("roi_head.shared_fc_layer.0.weight", "roi_head.cls_pred_layer.weight",
                "roi_head.roi_grid_pool_layers.0.mlps_in.0.0.weight",
                "roi_head.roi_grid_pool_layers.2.mlps_pos.0.0.weight",
                "backbone_3d.conv2.0.0.weight", "backbone_3d.conv4.0.0.weight"):
        assert params[key].grad is not None and params[key].grad.abs().sum() > 0, key

    model.eval()
    data = helpers.fresh(batch)
    with torch.no_grad():
        pred_dicts, recall = model(data)
    assert data["rois"].shape[0] == 2 and data["rois"].shape[1] <= 32 and data["has_class_labels"] is (name != "kitti")
    assert data["batch_cls_preds"].shape == (2, data["rois"].shape[1], 1) and data["cls_preds_normalized"] is False
    assert recall["gt"] == (3 if name == "kitti" else 4) and {"roi_0.3", "rcnn_0.7"} <= set(recall)
    for d in pred_dicts:
        assert set(d) == {"pred_boxes", "pred_scores", "pred_labels"} and d["pred_boxes"].shape[1] == 7
        assert set(d["pred_labels"].tolist()) <= set(range(1, len(cfg.CLASS_NAMES) + 1))


@pytest.mark.parametrize("name", sorted(SMALL))
def test_loss_falls_in_a_few_steps(name):
    _, model, batch = small_setup(name, seed=1)
    losses = helpers.train_steps(model, batch, steps=6)
    assert np.isfinite(losses).all()
    assert np.mean(losses[-2:]) < 0.7 * np.mean(losses[:2]), losses


# ---------------------------------------------------------------------------------------- oracle
@pytest.mark.skipif(not os.environ.get("OPENPCDET_ROOT"), reason="needs an OpenPCDet checkout in OPENPCDET_ROOT")
@pytest.mark.parametrize("name,modes", [("kitti", ("eval", "train_rois")), ("waymo_dyn", ("eval", "train"))])
def test_equals_openpcdet_model_code(name, modes):
    pytest.importorskip("spconv.pytorch", reason="OpenPCDet's backbone needs spconv")
    sys.path.insert(0, str(helpers.REPO / "benchmarks"))
    import compare_openpcdet_voxel_rcnn as compare

    cfg, _, _ = small_setup(name)
    saved = compare.snapshot()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = compare.compare_all(Path(os.environ["OPENPCDET_ROOT"]), copy.deepcopy(cfg), frames=2, num_points=4000,
                                   seed=0, modes=modes)
    finally:
        compare.uninstall_openpcdet(saved)
        torch.set_num_threads(threads)
    failed = [r for r in rows if not r[2]]
    assert rows and not failed, failed[:5]
    assert any("pred_dicts.[0].pred_boxes" in r[0] for r in rows) and any("param grads" in r[0] for r in rows)


# ------------------------------------------------------------------------------------ scripts, e2e
@pytest.mark.slow
def test_kitti_train_and_test_scripts_end_to_end(tmp_path):
    """scripts/train.py then scripts/test.py with voxel_rcnn_car_tiny.yaml on 2 simulated KITTI frames."""
    state, log = helpers.scripts_end_to_end(tmp_path, "kitti_models/voxel_rcnn_car_tiny.yaml", "kitti")
    assert "roi_head.roi_grid_pool_layers.0.mlps_in.0.0.weight" in state and "roi_head.reg_pred_layer.weight" in state
    assert "Car AP" in log and "recall_roi_0.3" in log


@pytest.mark.slow
def test_waymo_dyn_voxel_train_and_test_scripts_end_to_end(tmp_path):
    """The same with voxel_rcnn_with_centerhead_dyn_voxel_tiny.yaml on 2 simulated Waymo frames (no voxels in
    the batches: DynMeanVFE voxelizes)."""
    state, log = helpers.scripts_end_to_end(tmp_path, "waymo_models/voxel_rcnn_with_centerhead_dyn_voxel_tiny.yaml",
                                            "waymo")
    assert "dense_head.heads_list.0.hm.1.weight" in state and "roi_head.cls_pred_layer.weight" in state
    assert "VEHICLE" in log and "recall_roi_0.3" in log
