"""PV-RCNN: state_dict equal to OpenPCDet's, cfgs, RoI-grid pooling and keypoint features on hand-made cases,
forward in train/eval mode on the tiny cfg, the loss falls, `head.anchors = ...`, scripts end to end, and
(with OPENPCDET_ROOT) eval-mode equality with OpenPCDet's own model code."""
import copy
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models import build_network, detectors, roi_heads
from pcdet_trail.models.backbones_3d import pfe
from pcdet_trail.models.backbones_3d.pfe.voxel_set_abstraction import bilinear_interpolate_torch
from pcdet_trail.models.roi_heads.pvrcnn_head import global_grid_points
from box_scenes import SMALL_PCR, VOXEL, synthetic_batch
from box_scenes import fresh as _fresh

REPO = Path(__file__).resolve().parents[2]
REFERENCE_CFGS = Path("/work/shared/reference/openpcdet_cfgs")


def _reference_rows(cfg_name):
    rows, current = [], None
    with open(REPO / "tests" / "data" / "reference" / "openpcdet_state_dict_keys.txt") as f:
        for line in f:
            if line.startswith("====="):
                current = line.split()[1]
            elif current == cfg_name and not line.startswith(("#", "module_list")) and line.strip():
                key, rest = line.split(" ", 1)
                shape, dtype = rest.rsplit(" ", 1)
                rows.append((key, shape, dtype.strip()))
    return rows


def _dataset(cfg, pcr=None, voxel_size=None):
    pcr = np.array(pcr or cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    if voxel_size is None:
        voxel_size = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == "transform_points_to_voxels"][0].VOXEL_SIZE
    grid = np.round((pcr[3:6] - pcr[0:3]) / np.array(voxel_size)).astype(np.int64)
    return SimpleNamespace(class_names=cfg.CLASS_NAMES, grid_size=grid, point_cloud_range=pcr, voxel_size=voxel_size,
                           depth_downsample_factor=None, point_feature_encoder=SimpleNamespace(num_point_features=4))


# ------------------------------------------------------------------------------------ structure, cfgs
def test_state_dict_keys_order_shapes_equal_openpcdet():
    cfg = cfg_from_yaml_file("cfgs/kitti_models/pv_rcnn.yaml", EasyDict())
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), _dataset(cfg))
    got = [(k, str(tuple(v.shape)), str(v.dtype).replace("torch.", "")) for k, v in model.state_dict().items()]
    assert got == _reference_rows("cfgs/kitti_models/pv_rcnn.yaml")
    assert len(got) == 367 and sum(p.numel() for p in model.parameters()) == 13115697
    assert [type(m).__name__ for m in model.module_list] == [
        "MeanVFE", "VoxelBackBone8x", "HeightCompression", "VoxelSetAbstraction", "BaseBEVBackbone",
        "AnchorHeadSingle", "PointHeadSimple", "PVRCNNHead"]
    assert detectors.__all__["PVRCNN"] is type(model) and roi_heads.__all__["PVRCNNHead"] is type(model.roi_head)
    assert pfe.__all__["VoxelSetAbstraction"] is type(model.pfe)


def test_waymo_and_tiny_cfgs_build_with_the_same_key_names():
    names = {}
    for cfg_file in ("cfgs/waymo_models/pv_rcnn.yaml", "cfgs/kitti_models/pv_rcnn_tiny.yaml"):
        cfg = cfg_from_yaml_file(cfg_file, EasyDict())
        model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), _dataset(cfg))
        names[cfg_file] = [k for k in model.state_dict() if not k.startswith("pfe.SA_layers")]
    waymo = cfg_from_yaml_file("cfgs/waymo_models/pv_rcnn.yaml", EasyDict())
    assert waymo.MODEL.PFE.FEATURES_SOURCE == ["bev", "x_conv3", "x_conv4", "raw_points"]
    assert waymo.MODEL.PFE.NUM_KEYPOINTS == 4096
    full = [k for k, _, _ in _reference_rows("cfgs/kitti_models/pv_rcnn.yaml") if not k.startswith("pfe.SA_layers")]
    assert names["cfgs/waymo_models/pv_rcnn.yaml"] == full
    tiny = names["cfgs/kitti_models/pv_rcnn_tiny.yaml"]  # fewer BEV blocks (LAYER_NUMS [2, 2]), else the same
    assert set(tiny) <= set(full) and [k for k in full if not k.startswith("backbone_2d")] == \
        [k for k in tiny if not k.startswith("backbone_2d")]


@pytest.mark.skipif(not REFERENCE_CFGS.is_dir(), reason="OpenPCDet's cfg files are not in /work/shared/reference")
@pytest.mark.parametrize("group", ["kitti_models", "waymo_models"])
def test_openpcdet_cfg_files_load_unchanged_from_any_cwd(group, tmp_path, monkeypatch):
    theirs_path = REFERENCE_CFGS / group / "pv_rcnn.yaml"
    assert (REPO / "cfgs" / group / "pv_rcnn.yaml").read_text() == theirs_path.read_text()
    monkeypatch.chdir(tmp_path)
    theirs = cfg_from_yaml_file(str(theirs_path), EasyDict())
    ours = cfg_from_yaml_file(str(REPO / "cfgs" / group / "pv_rcnn.yaml"), EasyDict())
    assert theirs.MODEL == ours.MODEL and theirs.MODEL.NAME == "PVRCNN"
    assert theirs.DATA_CONFIG.POINT_CLOUD_RANGE == ours.DATA_CONFIG.POINT_CLOUD_RANGE


# ------------------------------------------------------------------------------- hand-made geometry
def test_roi_grid_points_land_at_the_cell_centres():
    roi = torch.tensor([[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, np.pi / 2]])
    points, local = global_grid_points(roi, grid_size=2)
    expected_local = [[sx * 0.5, sy * 1.0, sz * 1.5] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    assert torch.allclose(local[0], torch.tensor(expected_local))  # x slowest, z fastest
    rotated = [[1.0 - y, 2.0 + x, 3.0 + z] for x, y, z in expected_local]  # heading pi/2: (x, y) -> (-y, x)
    assert torch.allclose(points[0], torch.tensor(rotated), atol=1e-6)
    empty, _ = global_grid_points(torch.zeros(1, 7), grid_size=3)
    assert empty.shape == (1, 27, 3) and (empty == 0).all()  # a padded (all-zero) RoI collapses to the origin


def _pvrcnn_head(grid_size=2):
    cfg = cfg_from_yaml_file("cfgs/kitti_models/pv_rcnn_tiny.yaml", EasyDict()).MODEL.ROI_HEAD
    cfg.ROI_GRID_POOL.GRID_SIZE = grid_size
    torch.manual_seed(0)
    return roi_heads.__all__["PVRCNNHead"](input_channels=8, model_cfg=cfg, num_class=1).eval()


def test_roi_grid_pool_gathers_score_weighted_keypoints_and_empty_rois_get_the_empty_ball_feature():
    head = _pvrcnn_head()
    gen = torch.Generator().manual_seed(0)
    keypoints = torch.cat([torch.zeros(50, 1), torch.rand(50, 3, generator=gen) * 2 + torch.tensor([10.0, 0, 0])], 1)
    features = torch.rand(50, 8, generator=gen) + 0.5
    rois = torch.tensor([[[11.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.3],   # around the keypoints
                          [40.0, 20.0, 0.0, 4.0, 2.0, 1.5, 0.0],  # far from every keypoint
                          [0.0] * 7]])                             # padding
    batch = dict(batch_size=1, rois=rois, point_coords=keypoints, point_features=features,
                 point_cls_scores=torch.ones(50))
    with torch.no_grad():
        pooled = head.roi_grid_pool(batch)  # (3, 8, C)
        no_score = head.roi_grid_pool(dict(batch, point_cls_scores=torch.zeros(50)))
    assert pooled.shape == (3, 8, 128)
    empty = pooled[1]
    assert torch.allclose(empty, empty[0].expand_as(empty))  # every grid point of an empty RoI pools the same
    assert torch.allclose(pooled[2], empty)  # the padded RoI at the origin sees no keypoint either
    assert not torch.allclose(pooled[0], empty.expand_as(pooled[0]))
    # zero foreground scores zero the keypoint features: only the relative xyz remains
    assert not torch.allclose(no_score[0], pooled[0]) and torch.allclose(no_score[1], empty)


def test_bilinear_interpolation_and_the_clamped_border():
    im = torch.arange(12, dtype=torch.float32).view(3, 4, 1)  # value = 4 y + x
    x, y = torch.tensor([0.0, 1.5, 2.25, 3.0]), torch.tensor([0.0, 0.5, 1.75, 2.0])
    out = bilinear_interpolate_torch(im, x, y)[:, 0]
    # inside: exact plane; on the last column/row the clamped corners shrink the weights to 0 (OpenPCDet's rule)
    assert out[:3].tolist() == pytest.approx([0.0, 3.5, 9.25])
    assert out[3].item() == 0.0


# ------------------------------------------------------------------------------------- tiny model
def small_cfg():
    cfg = cfg_from_yaml_file("cfgs/kitti_models/pv_rcnn_tiny.yaml", EasyDict())
    cfg.MODEL.PFE.NUM_KEYPOINTS = 256
    head = cfg.MODEL.ROI_HEAD
    head.NMS_CONFIG.TRAIN.NMS_POST_MAXSIZE = 64
    head.NMS_CONFIG.TEST.NMS_POST_MAXSIZE = 32
    head.TARGET_CONFIG.ROI_PER_IMAGE = 32
    head.ROI_GRID_POOL.GRID_SIZE = 3
    return cfg


def small_model(seed=0):
    cfg = small_cfg()
    torch.manual_seed(seed)
    return build_network(cfg.MODEL, len(cfg.CLASS_NAMES), _dataset(cfg, SMALL_PCR, VOXEL))


def test_forward_train_and_eval_keys_and_shapes():
    model = small_model()
    batch = synthetic_batch()
    model.train()
    data = _fresh(batch)
    ret, tb, disp = model(data)
    assert set(ret) == {"loss"} and torch.isfinite(ret["loss"]) and disp == {}
    assert {"rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir", "rpn_loss", "point_loss_cls", "rcnn_loss_cls",
            "rcnn_loss_reg", "rcnn_loss"} <= set(tb)
    assert data["rois"].shape == (2, 32, 7) and data["roi_labels"].shape == (2, 32)  # the sampled RoIs
    assert model.roi_head.forward_ret_dict["rcnn_cls"].shape == (64, 1)
    assert model.roi_head.forward_ret_dict["rcnn_reg"].shape == (64, 7)
    ret["loss"].backward()
    for name in ("pfe.vsa_point_feature_fusion.0.weight", "point_head.cls_layers.0.weight",
                 "roi_head.shared_fc_layer.0.weight", "roi_head.roi_grid_pool_layer.mlps.0.0.weight",
                 "backbone_3d.conv1.0.0.weight", "dense_head.conv_cls.weight"):
        assert dict(model.named_parameters())[name].grad is not None, name

    model.eval()
    data = _fresh(batch)
    with torch.no_grad():
        pred_dicts, recall = model(data)
    assert data["point_coords"].shape == (512, 4) and data["point_features"].shape == (512, 128)
    assert data["point_features_before_fusion"].shape == (512, 640) and data["point_cls_scores"].shape == (512,)
    assert torch.equal(data["point_coords"][:, 0], torch.arange(2).repeat_interleave(256).float())
    assert data["rois"].shape == (2, 32, 7) and data["roi_scores"].shape == (2, 32)
    assert data["has_class_labels"] is True and data["cls_preds_normalized"] is False
    assert data["batch_cls_preds"].shape == (2, 32, 1) and data["batch_box_preds"].shape == (2, 32, 7)
    assert recall["gt"] == 3 and {"roi_0.3", "rcnn_0.7"} <= set(recall)
    for d in pred_dicts:
        assert set(d) == {"pred_boxes", "pred_scores", "pred_labels"} and d["pred_boxes"].shape[1] == 7
        assert (d["pred_scores"] >= 0.1).all() and set(d["pred_labels"].tolist()) <= {1, 2, 3}


def test_loss_falls_in_a_few_steps():
    model = small_model(seed=1)
    batch = synthetic_batch(seed=1)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(6):
        optimizer.zero_grad()
        ret, _, _ = model(_fresh(batch))
        ret["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
        optimizer.step()
        losses.append(ret["loss"].item())
    assert np.isfinite(losses).all()
    assert np.mean(losses[-2:]) < 0.6 * np.mean(losses[:2]), losses


def test_anchors_are_assignable_and_stay_buffers():
    model = small_model()
    head = model.dense_head
    old = head.anchors
    head.anchors = [a * 2 for a in old]
    assert all(torch.equal(a, 2 * b) for a, b in zip(head.anchors, old))
    assert "_anchors_0" in dict(head.named_buffers()) and not any("anchors" in k for k in head.state_dict())
    head.anchors = [old[0]]
    assert len(head.anchors) == 1 and "_anchors_1" not in dict(head.named_buffers())
    head.to(torch.float64)
    assert head.anchors[0].dtype == torch.float64  # moved with the module like any buffer
    with pytest.raises(TypeError, match="list of tensors"):
        head.anchors = old[0]


# ---------------------------------------------------------------------------------------- oracle
@pytest.mark.skipif(not os.environ.get("OPENPCDET_ROOT"), reason="needs an OpenPCDet checkout in OPENPCDET_ROOT")
def test_eval_equals_openpcdet_model_code():
    pytest.importorskip("spconv.pytorch", reason="OpenPCDet's backbone needs spconv")
    sys.path.insert(0, str(REPO / "benchmarks"))
    import compare_openpcdet_pvrcnn as compare

    cfg = small_cfg()
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = SMALL_PCR
    saved = compare.snapshot()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = compare.compare_all(Path(os.environ["OPENPCDET_ROOT"]), frames=2, num_points=4000, seed=0,
                                   cfg=copy.deepcopy(cfg), modes=("eval",))
    finally:
        compare.uninstall_openpcdet(saved)
        torch.set_num_threads(threads)
    failed = [r for r in rows if not r[2]]
    assert rows and not failed, failed[:5]
    assert any("pred_dicts[0].pred_boxes" in r[0] for r in rows)


# ------------------------------------------------------------------------------------ scripts, e2e
E2E_CFG = """_BASE_CONFIG_: {repo}/cfgs/kitti_models/pv_rcnn_tiny.yaml
DATA_CONFIG:
    DATA_PATH: {data}
    INFO_PATH: {{'train': [kitti_infos_train.pkl, kitti_infos_val.pkl], 'test': [kitti_infos_train.pkl, kitti_infos_val.pkl]}}
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['gt_sampling', 'random_world_flip', 'random_world_rotation', 'random_world_scaling']
MODEL:
    PFE:
        NUM_KEYPOINTS: 256
    ROI_HEAD:
        NMS_CONFIG:
            TRAIN: {{NMS_TYPE: nms_gpu, MULTI_CLASSES_NMS: False, NMS_PRE_MAXSIZE: 1024, NMS_POST_MAXSIZE: 64, NMS_THRESH: 0.8}}
            TEST: {{NMS_TYPE: nms_gpu, MULTI_CLASSES_NMS: False, NMS_PRE_MAXSIZE: 512, NMS_POST_MAXSIZE: 32, NMS_THRESH: 0.7}}
        TARGET_CONFIG:
            ROI_PER_IMAGE: 32
"""


@pytest.mark.slow
def test_train_and_test_scripts_end_to_end(tmp_path):
    """scripts/train.py then scripts/test.py on 2 simulated KITTI frames: checkpoint, eval results, AP table."""
    import subprocess

    from pcdet_trail.utils.checkpoint import load_checkpoint

    data = tmp_path / "kitti"
    env = dict(os.environ, OMP_NUM_THREADS="2")
    sim = subprocess.run([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", str(data), "--format",
                          "kitti", "--frames", "2", "--seed", "0", "--create_infos"], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=600)
    assert sim.returncode == 0, sim.stderr[-2000:]
    cfg_file = tmp_path / "cfgs" / "kitti_models" / "pv_rcnn_e2e.yaml"
    cfg_file.parent.mkdir(parents=True)
    cfg_file.write_text(E2E_CFG.format(repo=REPO, data=data))
    out = tmp_path / "out"
    common = ["--cfg_file", str(cfg_file), "--batch_size", "2", "--workers", "0", "--output_dir", str(out)]
    train = subprocess.run([sys.executable, str(REPO / "scripts" / "train.py"), *common, "--epochs", "1"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert train.returncode == 0, train.stderr[-3000:]
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    state = load_checkpoint(ckpt)["model_state"]
    assert "roi_head.shared_fc_layer.0.weight" in state and "pfe.vsa_point_feature_fusion.0.weight" in state
    test = subprocess.run([sys.executable, str(REPO / "scripts" / "test.py"), *common, "--ckpt", str(ckpt)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert test.returncode == 0, test.stderr[-3000:]
    result_dir = out / "eval" / "epoch_1" / "val" / "default"
    assert (result_dir / "result.pkl").is_file()
    log = next(result_dir.glob("log_eval_*.txt")).read_text()
    assert "Car AP" in log and "recall_roi_0.3" in log
