"""Session fixtures: small simulated KITTI and Waymo datasets (with infos) in temporary directories."""
import copy
import logging
from pathlib import Path

import pytest
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.datasets.kitti.kitti_dataset import create_kitti_infos
from pcdet_trail.datasets.synthetic import kitti_writer, sensor, waymo_writer
from pcdet_trail.datasets.waymo.waymo_dataset import create_waymo_infos

KITTI_FRAMES, KITTI_TEST_FRAMES = 6, 2
KITTI_DENSE_FRAMES = 8
WAYMO_FRAMES, WAYMO_FRAMES_PER_SEQUENCE = 9, 3  # 3 sequences: 2 train, 1 val
LOGGER = logging.getLogger("tests.datasets")  # not under "pcdet_trail", whose CLI logger stops propagation


def _quiet(*_args) -> None:
    return None


def load_cfg(name: str) -> EasyDict:
    return cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / name, EasyDict())


@pytest.fixture(autouse=True)
def restore_project_logger():
    """Commands under test call create_logger(); undo it so later tests log through caplog again."""
    logger = logging.getLogger("pcdet_trail")
    saved = (list(logger.handlers), logger.propagate, logger.level)
    yield
    for handler in list(logger.handlers):
        if handler not in saved[0]:
            logger.removeHandler(handler)
    logger.handlers[:] = saved[0]
    logger.propagate, logger.level = saved[1], saved[2]


@pytest.fixture(scope="session")
def kitti_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    kitti_writer.write_dataset(root, KITTI_FRAMES, KITTI_TEST_FRAMES, seed=3, log=_quiet)
    create_kitti_infos(load_cfg("kitti_dataset.yaml"), ["Car", "Pedestrian", "Cyclist"], root, root, workers=1,
                       logger=LOGGER)
    return root


@pytest.fixture(scope="session")
def kitti_dense_root(tmp_path_factory) -> Path:
    """8 frames of dense traffic (`car_density` 3): enough moderate cars for the KITTI metric's 40 recall points."""
    root = tmp_path_factory.mktemp("kitti_dense")
    kitti_writer.write_dataset(root, KITTI_DENSE_FRAMES, 0, seed=1, lidar=sensor.hdl64e(1024), log=_quiet,
                               car_density=3.0)
    create_kitti_infos(load_cfg("kitti_dataset.yaml"), ["Car", "Pedestrian", "Cyclist"], root, root, workers=1,
                       logger=LOGGER)
    return root


@pytest.fixture(scope="session")
def waymo_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("waymo")
    waymo_writer.write_dataset(root, WAYMO_FRAMES, seed=5, frames_per_sequence=WAYMO_FRAMES_PER_SEQUENCE, log=_quiet)
    create_waymo_infos(load_cfg("waymo_dataset.yaml"), ["Vehicle", "Pedestrian", "Cyclist"], root, root,
                       logger=LOGGER)
    return root


@pytest.fixture
def kitti_cfg() -> EasyDict:
    """The shipped KITTI dataset cfg (a fresh copy per test)."""
    return copy.deepcopy(load_cfg("kitti_dataset.yaml"))


@pytest.fixture
def waymo_cfg() -> EasyDict:
    cfg = copy.deepcopy(load_cfg("waymo_dataset.yaml"))
    cfg.SAMPLED_INTERVAL = EasyDict({"train": 1, "test": 1})
    return cfg
