"""Transfer of a TrailPretrain checkpoint into the fine-tuning detectors (SECOND, CenterPoint, PV-RCNN, PointRCNN):
every backbone key is taken, heads keep their initialisation, Waymo -> KITTI takes the first input channels."""
import copy
import logging

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.models import build_network
from pcdet_trail.models.detectors import __all__ as detectors
from pcdet_trail.trail.transfer import adapt_pretrained_state
from pcdet_trail.utils.checkpoint import checkpoint_state, save_checkpoint
from trail_helpers import (BACKBONE_BLOCKS, BACKBONE_MODULES, LOGGER, TINY, kitti_root, load_cfg,  # noqa: F401
                           make_dataset, waymo_root)


# ----------------------------------------------------------------------------------------------- transfer
def _pretrain_model(finetune_cfg: EasyDict, dataset, seed: int = 1):
    """TrailPretrain with the backbone blocks of a fine-tuning cfg; every tensor offset so loads are visible."""
    model_cfg = EasyDict({"NAME": "TrailPretrain", "TRAIL": copy.deepcopy(load_cfg(TINY).MODEL.TRAIL)})
    for block in BACKBONE_BLOCKS:
        if block in finetune_cfg.MODEL:
            model_cfg[block] = copy.deepcopy(finetune_cfg.MODEL[block])
    model = build_network(model_cfg, len(finetune_cfg.CLASS_NAMES), dataset)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for value in model.state_dict().values():
            if value.is_floating_point():
                value.add_(torch.rand(value.shape, generator=gen) + 0.5)
    return model


def _transfer(tmp_path, caplog, finetune_cfg: EasyDict, pre_dataset, ft_dataset, finetune_model_cfg=None):
    """Pre-train with `finetune_cfg`'s backbone blocks, load into `finetune_model_cfg` (default the same cfg)."""
    pretrained = _pretrain_model(finetune_cfg, pre_dataset)
    path = save_checkpoint(checkpoint_state(pretrained, epoch=1, it=1), tmp_path / "trail")
    target = finetune_model_cfg or finetune_cfg
    finetune = build_network(target.MODEL, len(target.CLASS_NAMES), ft_dataset)
    before = {k: v.clone() for k, v in finetune.state_dict().items()}
    project = logging.getLogger("pcdet_trail")  # the transfer rule logs there
    saved_level = project.level
    project.addHandler(caplog.handler)
    project.setLevel(logging.INFO)
    try:
        with caplog.at_level(logging.INFO, logger="tests.trail"):
            finetune.load_params_from_file(path, logger=LOGGER, to_cpu=True)
    finally:
        project.removeHandler(caplog.handler)
        project.setLevel(saved_level)
    after, disk = finetune.state_dict(), pretrained.state_dict()
    backbone = [k for k in after if k.startswith(BACKBONE_MODULES)]
    assert backbone
    return before, after, disk, backbone


@pytest.mark.parametrize("cfg_name,data", [
    ("kitti_models/second_tiny.yaml", "kitti"),
    ("waymo_models/centerpoint_tiny.yaml", "waymo"),
    ("kitti_models/pv_rcnn.yaml", "kitti"),
    ("kitti_models/pointrcnn.yaml", "kitti"),
])
def test_pretrained_backbone_loads_into_fine_tuning_detectors(tmp_path, caplog, kitti_root, waymo_root, cfg_name, data):
    finetune_cfg = load_cfg(ROOT_DIR / "cfgs" / cfg_name)
    assert finetune_cfg.MODEL.NAME in detectors, f"{finetune_cfg.MODEL.NAME} is not registered"
    root = kitti_root if data == "kitti" else waymo_root
    dataset, _ = make_dataset(finetune_cfg.DATA_CONFIG, root, finetune_cfg.CLASS_NAMES, training=False)
    before, after, disk, backbone = _transfer(tmp_path, caplog, finetune_cfg, dataset, dataset)
    for key in backbone:  # every backbone tensor comes from the pre-training checkpoint
        torch.testing.assert_close(after[key], disk[key].to(after[key].dtype), msg=key)
    for key in after:  # heads (and PV-RCNN's PFE) keep their initialisation
        if not key.startswith(BACKBONE_MODULES) and key != "global_step":
            torch.testing.assert_close(after[key], before[key], msg=key)
    assert f"loaded {len(backbone) + 1}/{len(after)}" in caplog.text  # + global_step
    assert "skipped (not in the model: trail_embed, trail_head, trail_input, trail_mae)" in caplog.text


@pytest.mark.parametrize("cfg_name,input_keys", [
    ("kitti_models/second_tiny.yaml", ["backbone_3d.conv_input.0.weight"]),
    # PointNet++: both MSG branches of the first SA layer ([dx, dy, dz, features]) and the last FP layer
    # ([interpolated, raw features]) read the raw point features
    ("kitti_models/pointrcnn.yaml", ["backbone_3d.SA_modules.0.mlps.0.0.weight", "backbone_3d.SA_modules.0.mlps.1.0.weight",
                                     "backbone_3d.FP_modules.0.mlp.0.weight"]),
])
def test_waymo_to_kitti_takes_the_first_input_channels(tmp_path, caplog, kitti_root, waymo_root, cfg_name, input_keys):
    finetune_cfg = load_cfg(ROOT_DIR / "cfgs" / cfg_name)
    assert finetune_cfg.MODEL.NAME in detectors, f"{finetune_cfg.MODEL.NAME} is not registered"
    waymo_cfg = copy.deepcopy(load_cfg(ROOT_DIR / "cfgs" / "trail_models" / "second_waymo.yaml").DATA_CONFIG)
    waymo_cfg.DATA_PROCESSOR = copy.deepcopy(finetune_cfg.DATA_CONFIG.DATA_PROCESSOR)
    waymo_cfg.POINT_CLOUD_RANGE = finetune_cfg.DATA_CONFIG.POINT_CLOUD_RANGE
    pre_dataset, _ = make_dataset(waymo_cfg, waymo_root, ["Vehicle", "Pedestrian", "Cyclist"], training=False)
    ft_dataset, _ = make_dataset(finetune_cfg.DATA_CONFIG, kitti_root, finetune_cfg.CLASS_NAMES, training=False)
    assert pre_dataset.point_feature_encoder.num_point_features == 5
    _, after, disk, backbone = _transfer(tmp_path, caplog, finetune_cfg, pre_dataset, ft_dataset)
    for key in input_keys:  # 5 -> 4 point features: the first input channels (x, y, z, intensity) are taken
        in_axis = 4 if disk[key].dim() == 5 else 1
        assert disk[key].shape[in_axis] == after[key].shape[in_axis] + 1
        torch.testing.assert_close(after[key], disk[key].narrow(in_axis, 0, after[key].shape[in_axis]))
        assert f"Pre-trained {key}: first" in caplog.text
    for key in backbone:
        if key not in input_keys:
            torch.testing.assert_close(after[key], disk[key].to(after[key].dtype), msg=key)
    assert f"{len(input_keys)} adapted (input channels), 0 skipped (shape mismatch)" in caplog.text


def test_transfer_report_names_shape_mismatches():
    disk = {"a.weight": torch.zeros(4, 5), "b.weight": torch.zeros(3, 3), "c.bias": torch.zeros(2), "trail_x": torch.ones(1)}
    model = {"a.weight": torch.zeros(4, 4), "b.weight": torch.zeros(2, 3), "c.bias": torch.zeros(2)}
    out, report = adapt_pretrained_state(disk, model)
    assert report == {"taken": ["c.bias"], "adapted": ["a.weight"], "not_in_model": ["trail_x"],
                      "shape_mismatch": ["b.weight"]}
    assert out["a.weight"].shape == (4, 4) and out["b.weight"].shape == (3, 3)


@pytest.mark.parametrize("trail_cfg,finetune_cfg_name", [
    ("trail_models/second_tiny_kitti.yaml", "kitti_models/second_tiny.yaml"),
    ("trail_models/pointrcnn_tiny_kitti.yaml", "kitti_models/pointrcnn_tiny.yaml"),
    ("trail_models/pointrcnn_kitti.yaml", "kitti_models/pointrcnn.yaml"),
])
def test_pretraining_cfg_backbone_has_the_fine_tuning_shapes(kitti_root, trail_cfg, finetune_cfg_name):
    """The shipped pre-training cfgs (the label-efficiency benchmark's pairs) build every backbone tensor of their
    fine-tuning detector with its shape, so `--pretrained_model` takes them all."""
    pre_cfg, ft_cfg = load_cfg(ROOT_DIR / "cfgs" / trail_cfg), load_cfg(ROOT_DIR / "cfgs" / finetune_cfg_name)
    pre_data, _ = make_dataset(pre_cfg.DATA_CONFIG, kitti_root, pre_cfg.CLASS_NAMES, training=False)
    ft_data, _ = make_dataset(ft_cfg.DATA_CONFIG, kitti_root, ft_cfg.CLASS_NAMES, training=False)
    pre = build_network(pre_cfg.MODEL, len(pre_cfg.CLASS_NAMES), pre_data).state_dict()
    ft = build_network(ft_cfg.MODEL, len(ft_cfg.CLASS_NAMES), ft_data).state_dict()
    backbone = [k for k in ft if k.startswith(BACKBONE_MODULES)]
    assert backbone
    assert {k: tuple(ft[k].shape) for k in backbone} == {k: tuple(pre[k].shape) for k in backbone if k in pre}


@pytest.mark.parametrize("detector", ["second", "pv_rcnn", "pointrcnn"])
def test_waymo_to_kitti_pretraining_cfgs_align_the_points_and_build_the_kitti_backbone(kitti_root, waymo_root,
                                                                                        detector):
    """cfgs/trail_models/<det>_waymo_to_kitti.yaml read Waymo frames with the road moved to KITTI's height
    (SHIFT_COOR [0, 0, -1.73]) and KITTI's 4 point features, and build every backbone tensor of
    cfgs/kitti_models/<det>.yaml with its shape (nothing to adapt at the transfer)."""
    pre_cfg = load_cfg(ROOT_DIR / "cfgs" / "trail_models" / f"{detector}_waymo_to_kitti.yaml")
    ft_cfg = load_cfg(ROOT_DIR / "cfgs" / "kitti_models" / f"{detector}.yaml")
    plain_cfg = copy.deepcopy(pre_cfg.DATA_CONFIG)
    plain_cfg.SHIFT_COOR = [0.0, 0.0, 0.0]
    pre_data, _ = make_dataset(pre_cfg.DATA_CONFIG, waymo_root, pre_cfg.CLASS_NAMES, training=False)
    plain_data, _ = make_dataset(plain_cfg, waymo_root, pre_cfg.CLASS_NAMES, training=False)
    assert type(pre_data).__name__ == "WaymoDataset" and pre_data.point_feature_encoder.num_point_features == 4
    shifted, plain = pre_data[0]["points"], plain_data[0]["points"]
    assert shifted.shape[1] == 4
    on_road = lambda points, height: (np.abs(points[:, 2] - height) < 0.15).mean()  # noqa: E731
    assert on_road(plain, 0.0) > 0.3 and on_road(plain, -1.73) < 0.01  # Waymo's road at z = 0 ...
    assert on_road(shifted, -1.73) > 0.3  # ... moved to KITTI's -1.73
    ft_data, _ = make_dataset(ft_cfg.DATA_CONFIG, kitti_root, ft_cfg.CLASS_NAMES, training=False)
    pre = build_network(pre_cfg.MODEL, len(pre_cfg.CLASS_NAMES), pre_data).state_dict()
    ft = build_network(ft_cfg.MODEL, len(ft_cfg.CLASS_NAMES), ft_data).state_dict()
    backbone = [k for k in ft if k.startswith(BACKBONE_MODULES)]
    assert backbone and all(k in pre for k in backbone)
    assert {k: tuple(ft[k].shape) for k in backbone} == {k: tuple(pre[k].shape) for k in backbone}


# ------------------------------------------------------------- the Table-2 detectors (issue 37 item 3)
@pytest.mark.parametrize("cfg_name,data,new_in_backbone", [
    # Part-A2's UNetV2 = VoxelBackBone8x's encoder (same key names) + a decoder the pre-training has not
    ("kitti_models/PartA2_tiny.yaml", "kitti", {"conv_up_t4", "conv_up_m4", "inv_conv4", "conv_up_t3", "conv_up_m3",
                                                "inv_conv3", "conv_up_t2", "conv_up_m2", "inv_conv2", "conv_up_t1",
                                                "conv_up_m1", "conv5"}),
    ("kitti_models/voxel_rcnn_car_tiny.yaml", "kitti", set()),
    ("waymo_models/pv_rcnn_with_centerhead_rpn_tiny.yaml", "waymo", set()),  # two-stage CenterPoint (PV-RCNN head)
    ("waymo_models/voxel_rcnn_with_centerhead_dyn_voxel_tiny.yaml", "waymo", set()),
])
def test_second_pretraining_loads_into_the_table2_detectors(tmp_path, caplog, kitti_root, waymo_root, cfg_name, data,
                                                            new_in_backbone):
    """A TraIL-Det checkpoint of SECOND's backbone (VoxelBackBone8x + BaseBEVBackbone) fine-tunes Part-A2 (its
    UNetV2 encoder) and the two-stage CenterPoints: every pre-trained backbone tensor is taken, what the
    pre-training does not have keeps its initialisation, and the load report names the new sub-modules."""
    finetune_cfg = load_cfg(ROOT_DIR / "cfgs" / cfg_name)
    root = kitti_root if data == "kitti" else waymo_root
    dataset, _ = make_dataset(finetune_cfg.DATA_CONFIG, root, finetune_cfg.CLASS_NAMES, training=False)
    donor_cfg = copy.deepcopy(finetune_cfg)
    donor_cfg.MODEL.BACKBONE_3D = EasyDict({"NAME": "VoxelBackBone8x"})  # SECOND's backbone
    donor_cfg.MODEL.VFE = EasyDict({"NAME": "MeanVFE"})  # DynMeanVFE / MeanVFE: neither has weights
    before, after, disk, backbone = _transfer(tmp_path, caplog, donor_cfg, dataset, dataset,
                                              finetune_model_cfg=finetune_cfg)
    taken = [k for k in backbone if k in disk]
    assert len(taken) > 20
    for key in taken:
        torch.testing.assert_close(after[key], disk[key].to(after[key].dtype), msg=key)
    for key in after:
        if key not in disk and key != "global_step":
            torch.testing.assert_close(after[key], before[key], msg=key)
    new = {k.split(".")[1] for k in backbone if k not in disk}
    assert new == new_in_backbone
    assert "skipped (not in the model: trail_embed, trail_head, trail_input, trail_mae)" in caplog.text
    assert "==> Loaded per module: " in caplog.text and "dense_head 0/" in caplog.text
    if new_in_backbone:
        line = next(x for x in caplog.text.splitlines() if "==> New in backbone_3d" in x)
        assert set(line.split(": ", 1)[1].split(", ")) == new_in_backbone
    else:
        assert "==> New in backbone_3d" not in caplog.text


@pytest.mark.parametrize("trail_cfg,finetune_cfg_name,data,mismatched", [
    ("trail_models/second_kitti.yaml", "kitti_models/PartA2.yaml", "kitti", ()),
    ("trail_models/second_kitti.yaml", "kitti_models/voxel_rcnn_car.yaml", "kitti", ("backbone_2d.",)),
    ("trail_models/second_waymo.yaml", "waymo_models/pv_rcnn_with_centerhead_rpn.yaml", "waymo", ()),
    ("trail_models/pv_rcnn_waymo.yaml", "waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml", "waymo", ()),
])
def test_full_size_pretraining_cfgs_fit_the_table2_detectors(kitti_root, waymo_root, trail_cfg, finetune_cfg_name,
                                                             data, mismatched):
    """The shipped full-size pre-training cfgs against the Table-2 detectors (docs/cfg_reference.md): every backbone
    tensor both build has one shape, except Voxel R-CNN's narrower BEV backbone."""
    root = kitti_root if data == "kitti" else waymo_root
    pre_cfg, ft_cfg = load_cfg(ROOT_DIR / "cfgs" / trail_cfg), load_cfg(ROOT_DIR / "cfgs" / finetune_cfg_name)
    pre_data, _ = make_dataset(pre_cfg.DATA_CONFIG, root, pre_cfg.CLASS_NAMES, training=False)
    ft_data, _ = make_dataset(ft_cfg.DATA_CONFIG, root, ft_cfg.CLASS_NAMES, training=False)
    pre = build_network(pre_cfg.MODEL, len(pre_cfg.CLASS_NAMES), pre_data).state_dict()
    ft = build_network(ft_cfg.MODEL, len(ft_cfg.CLASS_NAMES), ft_data).state_dict()
    shared = [k for k in ft if k.startswith(BACKBONE_MODULES) and k in pre]
    assert len([k for k in shared if k.startswith("backbone_3d.")]) >= 60
    differing = {k.split(".")[0] for k in shared if pre[k].shape != ft[k].shape}
    assert differing == {m.rstrip(".") for m in mismatched}
