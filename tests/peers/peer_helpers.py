"""Shared fixtures of the peer pre-training tests: a tiny unlabelled simulated KITTI and its dataloader."""
import copy
import logging
import shutil

import pytest
from easydict import EasyDict

from pcdet_trail.datasets import build_dataloader
from pcdet_trail.datasets.synthetic import kitti_writer, sensor


@pytest.fixture(scope="module")
def unlabelled_kitti(tmp_path_factory):
    root = tmp_path_factory.mktemp("peer_kitti")
    kitti_writer.write_dataset(root, 2, 0, seed=0, lidar=sensor.hdl64e(512), log=lambda *a: None)
    shutil.rmtree(root / "training" / "label_2")
    return root


def make_dataset(cfg, root, batch_size: int = 2):
    data_cfg = copy.deepcopy(cfg.DATA_CONFIG)
    data_cfg.DATA_PATH = str(root)
    data_cfg.DATA_SPLIT = EasyDict({"train": "train", "test": "train"})
    dataset, loader, _ = build_dataloader(data_cfg, cfg.CLASS_NAMES, batch_size=batch_size, dist=False, workers=0,
                                          training=True, logger=logging.getLogger("tests.peers"))
    return dataset, loader


def train_steps(model, batch, steps: int, lr: float):
    """`steps` Adam steps on one fixed batch -> (losses, the last tb_dict)."""
    import torch

    from pcdet_trail.models import load_data_to_device

    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    losses, tb_dict = [], {}
    model.train()
    for _ in range(steps):
        ret, tb_dict, _ = model(load_data_to_device(copy.deepcopy(batch), "cpu"))
        optimizer.zero_grad()
        ret["loss"].backward()
        optimizer.step()
        losses.append(ret["loss"].item())
    return losses, tb_dict


def transfer_report_into_second(model, dataset, modules):
    """The transfer report of `model`'s state into SECOND-tiny, after checking that every tensor of `modules` is
    taken and none mismatches."""
    from pcdet_trail.config import cfg_from_yaml_file
    from pcdet_trail.datasets.dataset import ROOT_DIR
    from pcdet_trail.models import build_network
    from pcdet_trail.trail.transfer import adapt_pretrained_state

    detector_cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml", EasyDict())
    detector = build_network(detector_cfg.MODEL, 3, dataset)
    _, report = adapt_pretrained_state(model.state_dict(), detector.state_dict())
    backbone = [k for k in detector.state_dict() if k.startswith(tuple(f"{m}." for m in modules))]
    assert backbone and set(backbone) <= set(report["taken"]) and not report["shape_mismatch"]
    return report
