"""DepthContrast (pcdet_trail/peers/depth_contrast.py, DepthContrastPretrain) and its views (TRAIL_VIEWS cuboid crop /
drop): InfoNCE is lowest when each query's key is its own view, the queue is a FIFO, the key encoder moves only by
momentum, and a few steps train a backbone that loads into SECOND."""
import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.models import build_network, load_data_to_device
from pcdet_trail.peers import depth_contrast as dc
from pcdet_trail.trail import views
from pcdet_trail.utils.errors import ConfigError
from peer_helpers import make_dataset, unlabelled_kitti  # noqa: F401 (fixture)

CFG = ROOT_DIR / "cfgs" / "peer_models" / "second_tiny_depthcontrast_kitti.yaml"


def test_info_nce_is_lowest_for_the_true_keys():
    gen = torch.Generator().manual_seed(0)
    query = F.normalize(torch.randn(8, 16, generator=gen), dim=1)
    queue = F.normalize(torch.randn(32, 16, generator=gen), dim=1)
    loss_true, stats = dc.info_nce(query, query.clone(), queue, 0.1)
    loss_shuffled, stats_shuffled = dc.info_nce(query, query[torch.roll(torch.arange(8), 1)], queue, 0.1)
    assert float(loss_true) < 0.05 < float(loss_shuffled) and stats["dc_instance_acc"] == 100.0
    assert stats_shuffled["dc_instance_acc"] < 100.0


def test_queue_is_a_fifo_and_momentum_update_is_an_average():
    queue = dc.KeyQueue(4, 2)
    queue.push(torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    queue.push(torch.tensor([[2.0, 0.0], [0.0, 2.0]]))
    assert int(queue.ptr) == 1 and queue.keys[0].tolist() == [0.0, 2.0] and queue.keys[3].tolist() == [2.0, 0.0]
    key, query = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    before = key.weight.clone()
    dc.momentum_update(key, query, 0.9)
    assert torch.allclose(key.weight, 0.9 * before + 0.1 * query.weight)


def test_cuboid_crop_keeps_a_box_and_drop_removes_one():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-20, 20, size=(20000, 3))
    aug = views.AugConfig(crop_ratio=(0.5, 1.0), crop_aspect=0.75, crop_min_points=3000, cuboid_drop=0.2)
    inside = views.cuboid_crop(xyz, aug, np.random.default_rng(1))
    box = xyz[inside, :2].max(axis=0) - xyz[inside, :2].min(axis=0)
    assert inside.sum() > 3000 and inside.sum() < len(xyz) and box.min() / box.max() > 0.7
    kept = views.cuboid_drop(xyz, aug, np.random.default_rng(2))
    assert 0 < (~kept).sum() < 0.05 * len(xyz)  # a 0.2-extent box (0.8 % of the volume, around a point)
    with pytest.raises(ConfigError, match="CUBOID_CROP.RATIO: expected 0 < low <= high <= 1"):
        views.AugConfig.from_cfg({"CUBOID_CROP": {"RATIO": [0.5, 1.5]}}, "VIEW_AUG", views.AugConfig())
    with pytest.raises(ConfigError, match="unknown key"):
        views.AugConfig.from_cfg({"CUBOID_CROP": {"SIZE": 0.5}}, "VIEW_AUG", views.AugConfig())


def test_pretraining_steps_move_the_key_encoder_by_momentum_and_the_backbone_loads(unlabelled_kitti):
    from pcdet_trail.trail.transfer import adapt_pretrained_state

    cfg = cfg_from_yaml_file(CFG, EasyDict())
    dataset, loader = make_dataset(cfg, unlabelled_kitti, batch_size=1)
    torch.manual_seed(0)
    np.random.seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    assert not any(p.requires_grad for p in model.depth_contrast_key.parameters())
    batch = next(iter(loader))
    assert batch["batch_size"] == 2  # one scene, two cropped views
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    model.train()
    key_before = [p.clone() for p in model.depth_contrast_key["head"].parameters()]
    query_before = [p.clone() for p in model.depth_contrast_head.parameters()]
    ret, tb_dict, _ = model(load_data_to_device(copy.deepcopy(batch), "cpu"))
    optimizer.zero_grad()
    ret["loss"].backward()
    optimizer.step()
    expected = [0.99 * k + 0.01 * q for k, q in zip(key_before, query_before)]  # updated before the key forward
    assert all(torch.allclose(p, e) for p, e in zip(model.depth_contrast_key["head"].parameters(), expected))
    assert int(model.depth_contrast_queue.ptr) == 1 and {"dc_instance_acc", "health_emb_std"} <= set(tb_dict)
    assert torch.isfinite(ret["loss"])
    detector_cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml", EasyDict())
    detector = build_network(detector_cfg.MODEL, 3, dataset)
    _, report = adapt_pretrained_state(model.state_dict(), detector.state_dict())
    backbone = [k for k in detector.state_dict() if k.startswith(("backbone_3d.", "backbone_2d."))]
    assert set(backbone) <= set(report["taken"]) and not report["shape_mismatch"]
    assert {k.split(".")[0] for k in report["not_in_model"]} == {"depth_contrast_head", "depth_contrast_key",
                                                                 "depth_contrast_queue"}


def test_bad_depth_contrast_cfg_is_a_one_line_error(unlabelled_kitti):
    cfg = cfg_from_yaml_file(CFG, EasyDict())
    dataset, _ = make_dataset(cfg, unlabelled_kitti, batch_size=1)
    for block, message in (({"QUEUE": 5}, "unknown key"), ({"MOMENTUM": 1.0}, "MOMENTUM in \\[0, 1\\)")):
        model_cfg = copy.deepcopy(cfg.MODEL)
        model_cfg.DEPTH_CONTRAST.update(block)
        with pytest.raises(ConfigError, match=message):
            build_network(model_cfg, 3, dataset)
