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
