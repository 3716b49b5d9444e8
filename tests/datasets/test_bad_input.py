"""Bad input gives one-line errors naming the file; unusable frames are skipped with a warning; info files
are written atomically."""
import logging
import os
import pickle
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pcdet_trail.datasets import KittiDataset, WaymoDataset
from pcdet_trail.datasets import dataset as dataset_module
from pcdet_trail.datasets.kitti import kitti_dataset, kitti_utils
from pcdet_trail.datasets.waymo import waymo_dataset
from pcdet_trail.utils import common_utils

CLASSES = ["Car", "Pedestrian", "Cyclist"]
LOG = logging.getLogger("tests.datasets.bad_input")  # independent of the project logger's CLI setup


@pytest.fixture
def kitti_copy(kitti_root, tmp_path):
    """A writable copy of the simulated KITTI root (with infos)."""
    root = tmp_path / "kitti"
    shutil.copytree(kitti_root, root)
    return root


def test_bin_size_and_non_finite_points(tmp_path):
    path = tmp_path / "000000.bin"
    np.zeros(10, dtype=np.float32).tofile(path)  # 40 bytes
    with pytest.raises(ValueError, match=r"000000.bin: 40 bytes is not a multiple of 16"):
        kitti_utils.read_points_bin(path)
    points = np.ones((5, 4), dtype=np.float32)
    points[2, 1], points[4, 3] = np.nan, np.inf
    points.tofile(path)
    with pytest.raises(ValueError, match=r"000000.bin: 2 of 5 points have NaN/inf"):
        kitti_utils.read_points_bin(path)
    with pytest.raises(FileNotFoundError, match="missing.bin"):
        kitti_utils.read_points_bin(tmp_path / "missing.bin")
    (tmp_path / "image.png").write_bytes(b"GIF89a" + bytes(30))
    with pytest.raises(ValueError, match="image.png is not a PNG"):
        kitti_utils.read_png_shape(tmp_path / "image.png")


def test_bad_label_line_fails_info_creation_naming_the_file(kitti_copy, kitti_cfg, capsys):
    label = kitti_copy / "training/label_2/000002.txt"
    label.write_text(label.read_text() + "Car 0.00 0 1.0 10 10 50 50 1.5 1.6 3.9 1.0 1.6\n")
    with pytest.raises(ValueError, match=r"label_2/000002.txt:\d+: label line has 13 fields, expected 15"):
        kitti_dataset.create_kitti_infos(kitti_cfg, CLASSES, kitti_copy, kitti_copy, workers=1)
    with pytest.raises(SystemExit) as exit_info:
        kitti_dataset.main(["create_kitti_infos", "cfgs/dataset_configs/kitti_dataset.yaml",
                            "--data_path", str(kitti_copy)])
    assert str(exit_info.value).startswith("error: label file") and "\n" not in str(exit_info.value)
    label.write_text("Bus 0.00 0 1.0 10 10 50 50 1.5 1.6 3.9 1.0 1.6 20 0.1\n")
    with pytest.raises(ValueError, match=r"000002.txt:1: unknown KITTI class 'Bus'"):
        kitti_dataset.create_kitti_infos(kitti_cfg, CLASSES, kitti_copy, kitti_copy, workers=1)


def test_missing_calib_and_unknown_class_names(kitti_copy, kitti_cfg):
    os.remove(kitti_copy / "training/calib/000001.txt")
    dataset = KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_copy)
    with pytest.raises(FileNotFoundError, match=r"calib file not found: .*training/calib/000001.txt"):
        dataset[0]
    with pytest.raises(ValueError, match=r"unknown class name\(s\) \['Vehicle'\]"):
        KittiDataset(kitti_cfg, ["Car", "Vehicle"], training=False, root_path=kitti_copy)
    kitti_cfg.GET_ITEM_LIST = ["points", "depth_maps"]
    with pytest.raises(ValueError, match=r"GET_ITEM_LIST entries \['depth_maps'\]"):
        KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_copy)


def test_corrupt_frame_fails_loading(kitti_copy, kitti_cfg):
    path = kitti_copy / "training/velodyne/000003.bin"
    path.write_bytes(path.read_bytes()[:-4])
    dataset = KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_copy)
    with pytest.raises(ValueError, match="000003.bin: .* not a multiple of 16"):
        dataset[1]


def test_empty_cloud_is_skipped_with_a_warning(kitti_copy, kitti_cfg, caplog):
    (kitti_copy / "training/velodyne/000001.bin").write_bytes(b"")
    dataset = KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_copy, logger=LOG)
    with caplog.at_level(logging.WARNING, logger=LOG.name):
        assert dataset[0] is None
    assert "frame 000001: empty point cloud; frame skipped" in caplog.text
    batch = dataset.collate_batch([dataset[0], dataset[1]])
    assert batch["batch_size"] == 1 and batch["frame_id"].tolist() == ["000003"]
    (kitti_copy / "training/velodyne/000002.bin").write_bytes(b"")
    train = KittiDataset(kitti_cfg, CLASSES, training=True, root_path=kitti_copy, logger=LOG)
    np.random.seed(0)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=LOG.name):
        sample = train[1]  # 000002 -> another training frame instead
    assert sample["frame_id"] in ("000000", "000004") and "000002: empty point cloud" in caplog.text


def test_frame_without_points_in_range_is_skipped(kitti_root, kitti_cfg, caplog, monkeypatch):
    monkeypatch.setattr(dataset_module, "MAX_CONSECUTIVE_SKIPS", 3)
    kitti_cfg.POINT_CLOUD_RANGE = [200, -40, -3, 270.4, 40, 1]
    dataset = KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_root, logger=LOG)
    with caplog.at_level(logging.WARNING, logger=LOG.name):
        assert dataset[0] is None
    assert "no point inside POINT_CLOUD_RANGE" in caplog.text
    train = KittiDataset(kitti_cfg, CLASSES, training=True, root_path=kitti_root)
    with pytest.raises(RuntimeError, match="frames in a row were skipped"):
        train[0]


def test_info_files_are_written_atomically(kitti_copy, kitti_cfg, monkeypatch):
    target = kitti_copy / "kitti_infos_train.pkl"
    before = target.read_bytes()

    def crash(*_args):
        raise OSError("disk full")

    monkeypatch.setattr(common_utils.os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        kitti_dataset.create_kitti_infos(kitti_cfg, CLASSES, kitti_copy, kitti_copy, workers=1)
    assert target.read_bytes() == before
    pickle.loads(target.read_bytes())


def test_waymo_bad_inputs(waymo_root, waymo_cfg, tmp_path, caplog):
    root = tmp_path / "waymo"
    shutil.copytree(waymo_root, root)
    tag_dir = root / waymo_cfg.PROCESSED_DATA_TAG
    seq = sorted(p.name for p in tag_dir.iterdir())[0]
    np.save(tag_dir / seq / "0001.npy", np.ones((10, 4), dtype=np.float32))
    dataset = WaymoDataset(waymo_cfg, ["Vehicle"], training=False, root_path=root)
    train = WaymoDataset(waymo_cfg, ["Vehicle"], training=True, root_path=root)
    with pytest.raises(ValueError, match=r"0001.npy: shape \(10, 4\), expected \(N, 6\)"):
        train[1]
    with pytest.raises(ValueError, match=r"unknown class name\(s\) \['Car'\]"):
        WaymoDataset(waymo_cfg, ["Car"], training=False, root_path=root)
    os.remove(root / "ImageSets/val.txt")
    with pytest.raises(FileNotFoundError, match="ImageSets/val.txt"):
        WaymoDataset(waymo_cfg, ["Vehicle"], training=False, root_path=root)
    shutil.rmtree(tag_dir / seq)
    with caplog.at_level(logging.WARNING, logger=LOG.name):
        train = WaymoDataset(waymo_cfg, ["Vehicle"], training=True, root_path=root, logger=LOG)
    assert len(train) == 3 and "1 sequences of ImageSets/train.txt have no" in caplog.text
    assert len(dataset) == 3


def _write_nan_point(path):
    points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    points[7, 2] = np.nan
    points.tofile(path)


def _drop_line(path, prefix):
    path.write_text("".join(line for line in path.read_text().splitlines(True) if not line.startswith(prefix)))


KITTI_DEFECTS = {
    "corrupt_bin": ("training/velodyne/000002.bin", lambda p: p.write_bytes(p.read_bytes()[:-6]),
                    r"000002.bin: \d+ bytes is not a multiple of 16"),
    "nan_points": ("training/velodyne/000004.bin", _write_nan_point, r"000004.bin: 1 of \d+ points have NaN/inf"),
    "label_fields": ("training/label_2/000003.txt", lambda p: p.write_text(p.read_text() + "Car 0 0 0 1 2 3\n"),
                     r"000003.txt:\d+: label line has 7 fields, expected 15"),
    "missing_calib": ("training/calib/000001.txt", os.remove, r"calib file not found: .*training/calib/000001.txt"),
    "calib_without_p2": ("training/calib/000000.txt", lambda p: _drop_line(p, "P2:"),
                         r"calib/000000.txt: missing 'P2' line"),
    "unknown_class": ("training/label_2/000000.txt", lambda p: p.write_text("Bus" + p.read_text()[3:]),
                      r"000000.txt:1: unknown KITTI class 'Bus'"),
    "missing_image": ("training/image_2/000005.png", os.remove, r"image not found: .*image_2/000005.png"),
}


@pytest.mark.parametrize("defect", sorted(KITTI_DEFECTS))
def test_create_kitti_infos_cli_names_the_bad_file(kitti_copy, defect):
    rel_path, corrupt, message = KITTI_DEFECTS[defect]
    if defect == "unknown_class":
        assert (kitti_copy / rel_path).read_text().startswith("Car")
    corrupt(kitti_copy / rel_path)
    with pytest.raises(SystemExit) as exit_info:
        kitti_dataset.main(["create_kitti_infos", "cfgs/dataset_configs/kitti_dataset.yaml",
                            "--data_path", str(kitti_copy), "--workers", "1"])
    text = str(exit_info.value)
    assert text.startswith("error: ") and "\n" not in text
    assert re.search(message, text), text


def test_cli_error_is_one_line_with_a_nonzero_exit_status(kitti_copy):
    _write_nan_point(kitti_copy / "training/velodyne/000002.bin")
    proc = subprocess.run([sys.executable, "-m", "pcdet_trail.datasets.kitti.kitti_dataset", "create_kitti_infos",
                           "cfgs/dataset_configs/kitti_dataset.yaml", "--data_path", str(kitti_copy)],
                          cwd=dataset_module.ROOT_DIR, capture_output=True, text=True, timeout=120)
    errors = [line for line in proc.stderr.splitlines() if " INFO " not in line]
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert len(errors) == 1 and errors[0].startswith("error: point file") and "000002.bin" in errors[0], proc.stderr


def test_truncated_info_files_are_named(kitti_copy, kitti_cfg):
    (kitti_copy / "kitti_infos_val.pkl").write_bytes((kitti_copy / "kitti_infos_val.pkl").read_bytes()[:50])
    with pytest.raises(ValueError, match=r"kitti_infos_val.pkl is not a readable pickle"):
        KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_copy)
    common_utils.atomic_pickle_dump({"Car": []}, kitti_copy / "kitti_infos_train.pkl")
    with pytest.raises(ValueError, match=r"kitti_infos_train.pkl holds a dict, expected a list"):
        KittiDataset(kitti_cfg, CLASSES, training=True, root_path=kitti_copy)
    (kitti_copy / "kitti_dbinfos_train.pkl").write_text("garbage")
    with pytest.raises(ValueError, match=r"kitti_dbinfos_train.pkl is not a readable pickle"):
        KittiDataset(kitti_cfg, CLASSES, training=True, root_path=kitti_copy)


def test_create_waymo_infos_cli_errors(waymo_root, tmp_path):
    root = tmp_path / "waymo"
    shutil.copytree(waymo_root, root, ignore=shutil.ignore_patterns("*gt_database*", "*dbinfos*", "*_infos_*"))
    argv = ["create_waymo_infos", "cfgs/dataset_configs/waymo_dataset.yaml", "--data_path", str(root)]
    waymo_dataset.main(argv)  # the clean copy works (OpenPCDet's --func/--cfg_file spelling is tested below)
    assert (root / "waymo_processed_data_v0_5_0_infos_val.pkl").is_file()
    seq_dir = sorted((root / "waymo_processed_data_v0_5_0").iterdir())[0]
    points = np.load(seq_dir / "0002.npy")
    points[3, 0] = np.inf
    np.save(seq_dir / "0002.npy", points)
    with pytest.raises(SystemExit, match=r"^error: point file .*0002.npy: 1 of \d+ points have NaN/inf"):
        waymo_dataset.main(["--func", "create_waymo_infos", "--cfg_file", argv[1], "--data_path", str(root)])
    (seq_dir / f"{seq_dir.name}.pkl").write_bytes(b"\x80\x04garbage")
    with pytest.raises(SystemExit, match=rf"^error: info file .*{seq_dir.name}.pkl is not a readable pickle"):
        waymo_dataset.main(argv)
