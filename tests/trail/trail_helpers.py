"""Shared fixtures and helpers of the TrailPretrain tests (imported by test_trail_pretrain.py / test_trail_transfer.py)."""
import copy
import logging
import shutil

import pytest
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.datasets import build_dataloader
from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.datasets.synthetic import kitti_writer, sensor, waymo_writer

TINY = ROOT_DIR / "cfgs" / "trail_models" / "second_tiny_kitti.yaml"
BACKBONE_BLOCKS = ("VFE", "BACKBONE_3D", "MAP_TO_BEV", "BACKBONE_2D")
BACKBONE_MODULES = ("vfe.", "backbone_3d.", "map_to_bev_module.", "backbone_2d.")
LOGGER = logging.getLogger("tests.trail")


def quiet(*_args):
    return None


def load_cfg(path) -> EasyDict:
    return cfg_from_yaml_file(path, EasyDict())


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    """Simulated KITTI without label_2/ and without info files."""
    root = tmp_path_factory.mktemp("trail_pre_kitti")
    kitti_writer.write_dataset(root, 2, 0, seed=0, lidar=sensor.hdl64e(512), log=quiet)
    shutil.rmtree(root / "training" / "label_2")
    return root


@pytest.fixture(scope="module")
def waymo_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("trail_pre_waymo")
    waymo_writer.write_dataset(root, 2, seed=5, frames_per_sequence=2, log=quiet)
    return root


def make_dataset(data_cfg: EasyDict, root, class_names, training: bool):
    data_cfg = copy.deepcopy(data_cfg)
    data_cfg.DATA_PATH = str(root)
    data_cfg.UNLABELED = True
    data_cfg.DATA_SPLIT = EasyDict({"train": "train", "test": "train"})  # the tiny folders' train frames
    if data_cfg.DATASET == "WaymoDataset":
        data_cfg.SAMPLED_INTERVAL = EasyDict({"train": 1, "test": 1})
    dataset, loader, _ = build_dataloader(data_cfg, class_names, batch_size=1, dist=False, workers=0,
                                          training=training, logger=LOGGER)
    return dataset, loader
