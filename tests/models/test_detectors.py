"""SECONDNet and CenterPoint: state_dict equal to OpenPCDet's, forward in train/eval mode, the loss falls."""
import copy
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models import build_network, detectors
from pcdet_trail.ops.voxel import PointToVoxel
from box_scenes import surface_points

REFERENCE_CFGS = ["cfgs/kitti_models/second.yaml", "cfgs/waymo_models/centerpoint.yaml",
                  "cfgs/waymo_models/centerpoint_without_resnet.yaml"]
TINY_PCR = np.array([0, -6.4, -3, 12.8, 6.4, 1], dtype=np.float32)
TINY_VOXEL = [0.1, 0.1, 0.1]


def _reference(reference_dir, cfg_name):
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


def _dataset_for(cfg, pcr=None, voxel_size=None):
    data_cfg = cfg.DATA_CONFIG
    pcr = np.array(data_cfg.POINT_CLOUD_RANGE if pcr is None else pcr, dtype=np.float32)
    if voxel_size is None:
        voxel_size = [p for p in data_cfg.DATA_PROCESSOR if p.NAME == "transform_points_to_voxels"][0].VOXEL_SIZE
    grid = np.round((pcr[3:6] - pcr[0:3]) / np.array(voxel_size)).astype(np.int64)
    return SimpleNamespace(class_names=cfg.CLASS_NAMES, grid_size=grid, point_cloud_range=pcr, voxel_size=voxel_size,
                           depth_downsample_factor=None, point_feature_encoder=SimpleNamespace(
                               num_point_features=len(data_cfg.POINT_FEATURE_ENCODING.used_feature_list)))


@pytest.mark.parametrize("cfg_file", REFERENCE_CFGS)
def test_state_dict_keys_order_shapes_equal_openpcdet(cfg_file, reference_dir):
    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), _dataset_for(cfg))
    got = [(k, str(tuple(v.shape)), str(v.dtype).replace("torch.", "")) for k, v in model.state_dict().items()]
    assert got == _reference(reference_dir, cfg_file)
    model.load_state_dict(copy.deepcopy(model.state_dict()), strict=True)


def test_registered_and_waymo_second_builds():
    assert detectors.__all__["SECONDNet"].__name__ == "SECONDNet"
    assert detectors.__all__["CenterPoint"].__name__ == "CenterPoint"
    cfg = cfg_from_yaml_file("cfgs/waymo_models/second.yaml", EasyDict())
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), _dataset_for(cfg))
    assert model.dense_head._flat_anchors().shape == (188 * 188 * 6, 7)
    assert tuple(model.dense_head.conv_box.weight.shape) == (42, 512, 1, 1)


# ----------------------------------------------------------------------------------- tiny models
def _tiny_second_cfg():
    cfg = cfg_from_yaml_file("cfgs/kitti_models/second.yaml", EasyDict())
    cfg.MODEL.BACKBONE_2D.update(LAYER_NUMS=[1, 1], NUM_FILTERS=[32, 64], NUM_UPSAMPLE_FILTERS=[64, 64])
    return cfg


def _tiny_centerpoint_cfg(backbone="VoxelResBackBone8x"):
    cfg = cfg_from_yaml_file("cfgs/waymo_models/centerpoint.yaml", EasyDict())
    cfg.CLASS_NAMES = ["Vehicle", "Pedestrian", "Cyclist"]
    cfg.MODEL.BACKBONE_3D.NAME = backbone
    cfg.MODEL.BACKBONE_2D.update(LAYER_NUMS=[1, 1], NUM_FILTERS=[32, 64], NUM_UPSAMPLE_FILTERS=[64, 64])
    cfg.MODEL.DENSE_HEAD.SHARED_CONV_CHANNEL = 16
    cfg.MODEL.DENSE_HEAD.POST_PROCESSING.POST_CENTER_LIMIT_RANGE = TINY_PCR.tolist()
    cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list = ["x", "y", "z", "intensity"]
    return cfg


def _tiny_model(cfg, seed=0):
    torch.manual_seed(seed)
    return build_network(cfg.MODEL, len(cfg.CLASS_NAMES), _dataset_for(cfg, TINY_PCR, TINY_VOXEL))


def _synthetic_batch(boxes_per_sample, seed=0, ground_z=-1.7):
    """A collated batch (as the dataloader + load_data_to_gpu give it) of box-surface and ground points."""
    gen = np.random.default_rng(seed)
    voxel_gen = PointToVoxel(vsize_xyz=TINY_VOXEL, coors_range_xyz=TINY_PCR.tolist(), num_point_features=4,
                             max_num_voxels=16000, max_num_points_per_voxel=5)
    voxels, coords, num_points, gt_rows = [], [], [], []
    max_boxes = max(len(b) for b in boxes_per_sample)
    for b, boxes in enumerate(boxes_per_sample):
        ground = np.stack([gen.uniform(0, 12.8, 1500), gen.uniform(-6.4, 6.4, 1500),
                           np.full(1500, ground_z), gen.uniform(0, 1, 1500)], axis=1)
        pts = np.concatenate([ground] + [surface_points(np.asarray(box[:7]), 400, gen) for box in boxes])
        v, c, n = voxel_gen(torch.from_numpy(pts.astype(np.float32)))
        voxels.append(v)
        coords.append(torch.cat([torch.full((len(c), 1), b, dtype=torch.int32), c], dim=1))
        num_points.append(n)
        gt = np.zeros((max_boxes, 8), dtype=np.float32)
        gt[:len(boxes)] = np.asarray(boxes, dtype=np.float32)
        gt_rows.append(gt)
    return {
        "batch_size": len(boxes_per_sample), "voxels": torch.cat(voxels), "voxel_coords": torch.cat(coords).float(),
        "voxel_num_points": torch.cat(num_points).float(), "gt_boxes": torch.from_numpy(np.stack(gt_rows)),
        "frame_id": np.array([str(i) for i in range(len(boxes_per_sample))]),
    }


BOXES = [
    [[4.0, 1.0, -0.9, 3.9, 1.6, 1.56, 0.3, 1], [8.0, -3.0, -0.85, 0.8, 0.6, 1.73, 1.2, 2]],
    [[6.0, -1.5, -0.9, 4.2, 1.7, 1.5, -0.4, 1]],
]


def _fresh(batch):
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def test_second_forward_train_and_eval():
    model = _tiny_model(_tiny_second_cfg())
    batch = _synthetic_batch(BOXES)
    model.train()
    ret, tb, disp = model(_fresh(batch))
    assert set(ret) == {"loss"} and torch.isfinite(ret["loss"]) and disp == {}
    assert {"loss_rpn", "rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir", "rpn_loss"} <= set(tb)
    ret["loss"].backward()
    assert model.dense_head.conv_box.weight.grad is not None

    model.eval()
    data = _fresh(batch)
    with torch.no_grad():
        pred_dicts, recall = model(data)
    for key in ("voxel_features", "encoded_spconv_tensor", "multi_scale_3d_features", "spatial_features",
                "spatial_features_2d", "batch_cls_preds", "batch_box_preds"):
        assert key in data
    assert data["spatial_features_2d"].shape == (2, 128, 16, 16)
    assert data["batch_cls_preds"].shape == (2, 16 * 16 * 6, 3) and data["batch_box_preds"].shape == (2, 1536, 7)
    assert len(pred_dicts) == 2 and recall["gt"] == 3 and set(recall) == {
        "gt", "roi_0.3", "rcnn_0.3", "roi_0.5", "rcnn_0.5", "roi_0.7", "rcnn_0.7"}
    for d in pred_dicts:
        assert set(d) == {"pred_boxes", "pred_scores", "pred_labels"}
        assert d["pred_boxes"].shape[1] == 7 and d["pred_labels"].dtype == torch.long
        assert (d["pred_scores"] >= 0.1).all() and len(d["pred_boxes"]) <= 500


@pytest.mark.parametrize("backbone", ["VoxelResBackBone8x", "VoxelBackBone8x"])
def test_centerpoint_forward_train_and_eval(backbone):
    model = _tiny_model(_tiny_centerpoint_cfg(backbone))
    batch = _synthetic_batch(BOXES)
    model.train()
    ret, tb, _ = model(_fresh(batch))
    assert {"loss_rpn", "hm_loss_head_0", "loc_loss_head_0", "rpn_loss"} <= set(tb)
    ret["loss"].backward()
    model.eval()
    data = _fresh(batch)
    with torch.no_grad():
        pred_dicts, recall = model(data)
    assert data["final_box_dicts"] is pred_dicts and len(pred_dicts) == 2 and recall["gt"] == 3
    for d in pred_dicts:
        assert d["pred_boxes"].shape[1] == 7
        if len(d["pred_labels"]):
            assert 1 <= int(d["pred_labels"].min()) and int(d["pred_labels"].max()) <= 3


def _train_steps(model, batch, steps, lr):
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        optimizer.zero_grad()
        ret, _, _ = model(_fresh(batch))
        ret["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
        optimizer.step()
        losses.append(ret["loss"].item())
    return losses


@pytest.mark.parametrize("make_cfg", [_tiny_second_cfg, _tiny_centerpoint_cfg], ids=["second", "centerpoint"])
def test_loss_falls(make_cfg):
    model = _tiny_model(make_cfg(), seed=1)
    losses = _train_steps(model, _synthetic_batch(BOXES, seed=1), steps=12, lr=3e-3)
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) < 0.6 * np.mean(losses[:2]), losses


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU; the CPU path is tested above")
@pytest.mark.cuda
@pytest.mark.parametrize("make_cfg", [_tiny_second_cfg, _tiny_centerpoint_cfg], ids=["second", "centerpoint"])
def test_cuda_eval_matches_cpu(make_cfg):
    model = _tiny_model(make_cfg()).eval()
    batch = _synthetic_batch(BOXES)
    with torch.no_grad():
        cpu_data = _fresh(batch)
        cpu_preds, _ = model(cpu_data)
        model.cuda()
        gpu_data = {k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in _fresh(batch).items()}
        gpu_preds, _ = model(gpu_data)
    torch.testing.assert_close(gpu_data["spatial_features_2d"].cpu(), cpu_data["spatial_features_2d"],
                               atol=1e-3, rtol=1e-3)
    for cpu_d, gpu_d in zip(cpu_preds, gpu_preds):
        assert len(cpu_d["pred_boxes"]) == len(gpu_d["pred_boxes"])
        torch.testing.assert_close(gpu_d["pred_boxes"].cpu(), cpu_d["pred_boxes"], atol=1e-3, rtol=1e-3)
