"""PointRCNN: state_dict equal to OpenPCDet's, RoI point pooling on a hand-made case, train/eval forward on a
tiny cfg, the loss falls, OpenPCDet's own model code agrees (optional), scripts/train.py + test.py run."""
import copy
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models import backbones_3d, build_network, detectors, roi_heads
from pcdet_trail.models.roi_heads.pointrcnn_head import PointRCNNHead, canonical_transform

REPO = Path(__file__).resolve().parents[2]
OPENPCDET_CFG = Path("/work/shared/reference/openpcdet_cfgs/kitti_models/pointrcnn.yaml")
OPENPCDET_ROOT = os.environ.get("OPENPCDET_ROOT", "")
NUM_POINTS = 512


def reference_rows(reference_dir, cfg_name="cfgs/kitti_models/pointrcnn.yaml"):
    rows, current = [], None
    with open(f"{reference_dir}/openpcdet_state_dict_keys.txt") as f:
        for line in f:
            if line.startswith("====="):
                current = line.split()[1]
            elif current == cfg_name and not line.startswith(("#", "module_list")) and line.strip():
                key, rest = line.split(" ", 1)
                shape, dtype = rest.rsplit(" ", 1)
                rows.append((key, shape, dtype.strip()))
    return rows


def dataset_stub(cfg):
    return SimpleNamespace(class_names=cfg.CLASS_NAMES, grid_size=None, voxel_size=None, depth_downsample_factor=None,
                           point_cloud_range=np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32),
                           point_feature_encoder=SimpleNamespace(num_point_features=4))


TINY_OVERRIDES = """
MODEL:
    BACKBONE_3D:
        SA_CONFIG:
            NPOINTS: [128, 32, 16, 8]
    ROI_HEAD:
        ROI_POINT_POOL:
            NUM_SAMPLED_POINTS: 32
        SA_CONFIG:
            NPOINTS: [16, 4, -1]
        NMS_CONFIG:
            TRAIN: {NMS_TYPE: nms_gpu, MULTI_CLASSES_NMS: False, NMS_PRE_MAXSIZE: 1024, NMS_POST_MAXSIZE: 32,
                    NMS_THRESH: 0.8}
            TEST: {NMS_TYPE: nms_gpu, MULTI_CLASSES_NMS: False, NMS_PRE_MAXSIZE: 1024, NMS_POST_MAXSIZE: 16,
                   NMS_THRESH: 0.85}
        TARGET_CONFIG:
            ROI_PER_IMAGE: 16
"""


def write_tiny_cfg(folder: Path, num_points: int = NUM_POINTS, extra: str = "") -> Path:
    """pointrcnn_tiny.yaml made smaller still (num_points per frame), as a cfg file with _BASE_CONFIG_."""
    path = folder / "pointrcnn_test.yaml"
    processors = f"""
DATA_CONFIG:
    DATA_PROCESSOR:
        - {{NAME: mask_points_and_boxes_outside_range, REMOVE_OUTSIDE_BOXES: True}}
        - {{NAME: sample_points, NUM_POINTS: {{'train': {num_points}, 'test': {num_points}}}}}
        - {{NAME: shuffle_points, SHUFFLE_ENABLED: {{'train': True, 'test': False}}}}
"""
    path.write_text(f"_BASE_CONFIG_: {REPO / 'cfgs/kitti_models/pointrcnn_tiny.yaml'}\n{processors}{TINY_OVERRIDES}{extra}")
    return path


@pytest.fixture(scope="module")
def tiny_cfg(tmp_path_factory):
    return cfg_from_yaml_file(str(write_tiny_cfg(tmp_path_factory.mktemp("cfg"))), EasyDict())


def synthetic_batch(batch_size: int = 2, seed: int = 0) -> dict:
    """NUM_POINTS points per frame: half on two car boxes, half uniform in front of the sensor."""
    gen = torch.Generator().manual_seed(seed)
    points, boxes = [], []
    for b in range(batch_size):
        cars = torch.tensor([[10.0 + 3 * b, 2.0, -0.9, 3.9, 1.6, 1.56, 0.4, 1], [20.0, -4.0, -0.9, 4.2, 1.7, 1.5, -1.2, 1]])
        local = torch.rand(NUM_POINTS // 2, 3, generator=gen) - 0.5
        which = torch.arange(NUM_POINTS // 2) % 2
        c, s = torch.cos(cars[which, 6]), torch.sin(cars[which, 6])
        lx, ly = local[:, 0] * cars[which, 3], local[:, 1] * cars[which, 4]
        on_cars = torch.stack([lx * c - ly * s, lx * s + ly * c, local[:, 2] * cars[which, 5]], 1) + cars[which, 0:3]
        clutter = torch.rand(NUM_POINTS // 2, 3, generator=gen) * torch.tensor([40.0, 30.0, 3.0]) + torch.tensor(
            [0.0, -15.0, -2.0])
        xyz = torch.cat([on_cars, clutter])
        points.append(torch.cat([torch.full((NUM_POINTS, 1), float(b)), xyz, torch.rand(NUM_POINTS, 1, generator=gen)], 1))
        boxes.append(torch.cat([cars, torch.zeros(1, 8)]))  # one padding row
    return {"batch_size": batch_size, "points": torch.cat(points), "gt_boxes": torch.stack(boxes)}


# --------------------------------------------------------------------------------------------- building
def test_registered_under_openpcdet_names():
    assert detectors.__all__["PointRCNN"].__name__ == "PointRCNN"
    assert backbones_3d.__all__["PointNet2MSG"].__name__ == "PointNet2MSG"
    assert roi_heads.__all__["PointRCNNHead"] is PointRCNNHead


def test_state_dict_keys_order_shapes_equal_openpcdet(reference_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # cfgs/... and OpenPCDet's own file load from any directory
    cfg_files = ["cfgs/kitti_models/pointrcnn.yaml"] + ([str(OPENPCDET_CFG)] if OPENPCDET_CFG.is_file() else [])
    expected = reference_rows(reference_dir)
    assert len(expected) == 309
    for cfg_file in cfg_files:
        cfg = cfg_from_yaml_file(cfg_file, EasyDict())
        model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset_stub(cfg))  # no forward
        got = [(k, str(tuple(v.shape)), str(v.dtype).replace("torch.", "")) for k, v in model.state_dict().items()]
        assert got == expected, cfg_file
        assert sum(p.numel() for p in model.parameters()) == 4038819
        assert [type(m).__name__ for m in model.module_list] == ["PointNet2MSG", "PointHeadBox", "PointRCNNHead"]


def test_bad_cfg_raises_a_clear_error(tiny_cfg):
    cfg = copy.deepcopy(tiny_cfg)
    cfg.MODEL.ROI_HEAD.XYZ_UP_LAYER = [64, 32]
    with pytest.raises(ValueError, match=r"XYZ_UP_LAYER\[-1\] \(32\) must equal the point feature width \(64"):
        build_network(cfg.MODEL, 3, dataset_stub(cfg))
    cfg = copy.deepcopy(tiny_cfg)
    cfg.MODEL.BACKBONE_3D.SA_CONFIG.pop("NSAMPLE")
    with pytest.raises(KeyError, match="SA_CONFIG needs NSAMPLE"):
        build_network(cfg.MODEL, 3, dataset_stub(cfg))


# ------------------------------------------------------------------------------------------ RoI pooling
def test_roi_point_pooling_and_canonical_frame_on_a_hand_made_case(tiny_cfg):
    head = PointRCNNHead(input_channels=64, model_cfg=tiny_cfg.MODEL.ROI_HEAD, num_class=1)
    sampled = tiny_cfg.MODEL.ROI_HEAD.ROI_POINT_POOL.NUM_SAMPLED_POINTS
    xyz = torch.tensor([[10.5, 6.0, 0.2], [12.0, 5.0, 0.0], [9.8, 4.0, -0.5], [10.0, 8.0, 0.0], [10.0, 5.0, 0.0]])
    inside = [0, 2, 4]  # the RoI (10, 5, 0), 4 x 2 x 2, heading pi/2: its length runs along y
    features = torch.arange(5 * 64, dtype=torch.float32).view(5, 64)
    scores = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5])
    rois = torch.tensor([[[10.0, 5.0, 0.0, 4.0, 2.0, 2.0, np.pi / 2], [50.0, -20.0, 0.0, 4.0, 2.0, 2.0, 0.0]]])
    batch = {"batch_size": 1, "point_coords": torch.cat([torch.zeros(5, 1), xyz], 1), "point_features": features,
             "point_cls_scores": scores, "rois": rois}
    pooled = head.roipool3d_gpu(batch)  # (2, sampled, 5 + 64)
    assert pooled.shape == (2, sampled, 5 + 64)
    order = [inside[k % 3] for k in range(sampled)]  # the inside points in index order, repeated cyclically
    shift = xyz[order] - rois[0, 0, 0:3]
    canonical = torch.stack([shift[:, 1], -shift[:, 0], shift[:, 2]], 1)  # rotated by -pi/2
    assert torch.allclose(pooled[0, :, 0:3], canonical, atol=1e-6)
    assert torch.allclose(pooled[0, :, 3], scores[order])
    assert torch.allclose(pooled[0, :, 4], xyz[order].norm(dim=1) / 70.0 - 0.5)
    assert torch.equal(pooled[0, :, 5:], features[order])
    assert torch.all(pooled[1] == 0)  # the empty RoI is zeroed
    _, empty_flag = head.roipoint_pool3d_layer(xyz[None], features[None], rois)
    assert empty_flag.tolist() == [[0, 1]]  # and flagged by the pooling layer


def test_canonical_transform_zeroes_flagged_rois():
    pooled = torch.ones(1, 2, 3, 4)
    rois = torch.tensor([[[1.0, 1.0, 1.0, 2, 2, 2, 0.0], [0.0, 0.0, 0.0, 2, 2, 2, np.pi]]])
    out = canonical_transform(pooled, torch.tensor([[0, 1]]), rois)
    assert out.shape == (2, 3, 4)
    assert torch.allclose(out[0], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(3, 4))
    assert torch.all(out[1] == 0)


# ------------------------------------------------------------------------------------ forward / training
def test_forward_eval_keys_and_shapes(tiny_cfg):
    torch.manual_seed(0)
    model = build_network(tiny_cfg.MODEL, 3, dataset_stub(tiny_cfg)).eval()
    batch = synthetic_batch()
    with torch.no_grad():
        for module in model.module_list:
            batch = module(batch)
        assert batch["point_features"].shape == (2 * NUM_POINTS, 64) and batch["point_coords"].shape == (2 * NUM_POINTS, 4)
        assert batch["point_cls_scores"].shape == (2 * NUM_POINTS,)
        assert batch["rois"].shape == (2, 16, 7) and batch["roi_scores"].shape == (2, 16)
        assert batch["roi_labels"].dtype == torch.long and int(batch["roi_labels"].min()) >= 0
        assert batch["has_class_labels"] is True and batch["cls_preds_normalized"] is False
        assert batch["batch_cls_preds"].shape == (2, 16, 1) and batch["batch_box_preds"].shape == (2, 16, 7)
        assert "batch_index" not in batch
        pred_dicts, recall = model.post_processing(batch)
    assert len(pred_dicts) == 2 and set(pred_dicts[0]) == {"pred_boxes", "pred_scores", "pred_labels"}
    assert recall["gt"] == 4


def test_forward_train_and_the_loss_falls(tiny_cfg):
    torch.manual_seed(0)
    np.random.seed(0)
    model = build_network(tiny_cfg.MODEL, 3, dataset_stub(tiny_cfg)).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for step in range(5):
        optimizer.zero_grad()
        ret, tb_dict, disp = model(synthetic_batch())
        ret["loss"].backward()
        optimizer.step()
        losses.append(ret["loss"].item())
        if step == 0:
            assert {"point_loss_cls", "point_loss_box", "point_pos_num", "rcnn_loss_cls", "rcnn_loss_reg",
                    "rcnn_loss"} <= set(tb_dict)
            ret_dict = model.roi_head.forward_ret_dict
            assert ret_dict["rcnn_cls"].shape == (2 * 16, 1) and ret_dict["rcnn_reg"].shape == (2 * 16, 7)
            assert ret_dict["rois"].shape == (2, 16, 7) and ret_dict["gt_of_rois"].shape == (2, 16, 8)
    assert all(np.isfinite(losses)) and np.mean(losses[-2:]) < losses[0]


# ------------------------------------------------------------------------------- OpenPCDet (optional)
@pytest.mark.skipif(not (OPENPCDET_ROOT and os.path.isdir(os.path.join(OPENPCDET_ROOT, "pcdet"))),
                    reason="set OPENPCDET_ROOT to an OpenPCDet checkout to compare with its own PointRCNN code")
def test_equals_openpcdet_model_code(tiny_cfg):
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        import compare_openpcdet_pointrcnn as compare
    finally:
        sys.path.pop(0)
    saved = compare.snapshot()
    try:
        rows = compare.compare_all(Path(OPENPCDET_ROOT), frames=2, num_points=NUM_POINTS, seed=0, cfg=tiny_cfg)
    finally:
        compare.uninstall_openpcdet(saved)
    failed = [row for row in rows if not row[2]]
    assert len(rows) > 100 and not failed, failed[:5]
    assert any("grad" in row[0] for row in rows) and any("rcnn_loss_corner" in row[0] for row in rows)


# -------------------------------------------------------------------------------------- scripts end to end
@pytest.mark.slow
def test_train_and_test_scripts_end_to_end(tmp_path):
    data = tmp_path / "kitti"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    sim = subprocess.run([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", str(data), "--format",
                          "kitti", "--frames", "2", "--seed", "0", "--create_infos"], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=300)
    assert sim.returncode == 0, sim.stderr[-2000:]
    cfg_file = write_tiny_cfg(tmp_path, extra="\nOPTIMIZATION:\n    NUM_EPOCHS: 1\n    BATCH_SIZE_PER_GPU: 1\n")
    common = ["--set", "DATA_CONFIG.DATA_PATH", str(data),
              "DATA_CONFIG.DATA_AUGMENTOR.DISABLE_AUG_LIST", "['gt_sampling','random_world_flip',"
              "'random_world_rotation','random_world_scaling']"]
    out = tmp_path / "out"
    train = subprocess.run([sys.executable, str(REPO / "scripts" / "train.py"), "--cfg_file", str(cfg_file),
                            "--output_dir", str(out), "--workers", "0", "--batch_size", "1", *common],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert train.returncode == 0, train.stderr[-3000:]
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    assert ckpt.is_file()
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["model_state"]
    assert "roi_head.SA_modules.0.mlps.0.0.weight" in state and "point_head.box_layers.0.weight" in state
    test = subprocess.run([sys.executable, str(REPO / "scripts" / "test.py"), "--cfg_file", str(cfg_file),
                           "--ckpt", str(ckpt), "--output_dir", str(out), "--workers", "0", "--batch_size", "1", *common],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert test.returncode == 0, test.stderr[-3000:]
    log = test.stdout + test.stderr
    assert "Car AP" in log and "recall_roi_0.3" in log
