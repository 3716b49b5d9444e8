"""Info files equal to OpenPCDet's: `create_kitti_infos` / `create_waymo_infos` against OpenPCDet's own
functions run on copies of the same simulated folder (optional: env OPENPCDET_ROOT), and the KITTI
`num_points_in_gt` rule (camera-FOV points in the box's convex hull, faces inclusive, no margin) always."""
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from easydict import EasyDict

from openpcdet_oracle import (HAVE_OPENPCDET, LOGGER, OPENPCDET_ROOT, SKIP_REASON, compare, load_cfg,
                              openpcdet_oracle)
from pcdet_trail.datasets.kitti import kitti_utils
from pcdet_trail.datasets.kitti.kitti_dataset import create_kitti_infos
from pcdet_trail.datasets.synthetic.__main__ import main as simulate
from pcdet_trail.datasets.waymo.waymo_dataset import create_waymo_infos
from pcdet_trail.utils import box_utils, calibration_kitti

KITTI_CLASSES = ["Car", "Pedestrian", "Cyclist"]
WAYMO_CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]
WAYMO_TAG = "waymo_processed_data_v0_5_0"
KITTI_FILES = ["kitti_infos_train.pkl", "kitti_infos_val.pkl", "kitti_infos_trainval.pkl", "kitti_infos_test.pkl",
               "kitti_dbinfos_train.pkl"]
WAYMO_FILES = ["%s_infos_train.pkl" % WAYMO_TAG, "%s_infos_val.pkl" % WAYMO_TAG,
               "%s_waymo_dbinfos_train_sampled_1.pkl" % WAYMO_TAG]


def _load(path: Path):
    with open(path, "rb") as f:
        return pickle.load(f)  # test-made files


def _openpcdet_cfg(name: str) -> EasyDict:
    with open(Path(OPENPCDET_ROOT) / "tools" / "cfgs" / "dataset_configs" / name) as f:
        return EasyDict(yaml.safe_load(f))


def _same_folder_files(ours: Path, theirs: Path) -> None:
    """Same file names, same bytes."""
    our_names = sorted(p.name for p in ours.iterdir())
    assert our_names == sorted(p.name for p in theirs.iterdir())
    assert our_names, f"{ours} is empty"
    differing = [n for n in our_names if (ours / n).read_bytes() != (theirs / n).read_bytes()]
    assert differing == [], f"{len(differing)} of {len(our_names)} files differ, e.g. {differing[:3]}"


@pytest.fixture(scope="module")
def sim_kitti(tmp_path_factory) -> Path:
    """`python -m pcdet_trail.datasets.synthetic --out DIR --format kitti --frames 4 --seed 0`, no infos."""
    root = tmp_path_factory.mktemp("sim_kitti") / "kitti"
    simulate(["--out", str(root), "--format", "kitti", "--frames", "4", "--seed", "0"])
    return root


def _exact_count(points: np.ndarray, box: np.ndarray) -> int:
    """Points (N, 3) inside a LiDAR box (7,), faces included, in float64 box coordinates (no margin)."""
    shift = points.astype(np.float64) - box[0:3]
    cos_a, sin_a = np.cos(box[6]), np.sin(box[6])
    local = np.stack([shift[:, 0] * cos_a + shift[:, 1] * sin_a, -shift[:, 0] * sin_a + shift[:, 1] * cos_a,
                      shift[:, 2]], axis=1)
    return int((np.abs(local) <= np.asarray(box[3:6]) / 2 + 1e-9).all(axis=1).sum())


def test_in_hull_has_no_margin_and_holds_its_corners():
    """5 mm outside a face is outside (points_in_boxes_cpu's 1 cm margin would count it); 1 mm inside is
    inside; the 8 corners themselves are inside (a Delaunay test, faces within scipy's tolerance)."""
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, 0.3]])
    corners = box_utils.boxes_to_corners_3d(box)[0]  # (8, 3)
    rot = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    half = box[0, 3:6] / 2
    local = np.array([[0.0, 0.0, 0.0], [half[0] - 1e-3, 0.0, 0.0], [0.0, half[1] - 1e-3, 0.3],
                      [half[0] + 5e-3, 0.0, 0.0], [0.0, -half[1] - 5e-3, 0.0], [0.0, 0.0, half[2] + 5e-3]])
    points = np.concatenate([local[:, :2] @ rot.T + box[0, 0:2], local[:, 2:] + box[0, 2]], axis=1)
    assert box_utils.in_hull(points, corners).tolist() == [True, True, True, False, False, False]
    assert box_utils.in_hull(corners, corners).all()
    from pcdet_trail.ops.roiaware_pool3d import roiaware_pool3d_utils
    assert roiaware_pool3d_utils.points_in_boxes_cpu(points, box)[0, 3:5].tolist() == [1, 1]  # the margin
    flat = corners.copy()
    flat[:, 2] = 0.0  # a degenerate (flat) hull holds nothing
    assert not box_utils.in_hull(points, flat).any()


def test_kitti_num_points_in_gt_counts_fov_points_in_the_box(sim_kitti, tmp_path):
    root = tmp_path / "kitti"
    shutil.copytree(sim_kitti, root)
    create_kitti_infos(load_cfg("kitti_dataset.yaml"), KITTI_CLASSES, root, root, workers=1, logger=LOGGER)
    checked = 0
    for info in _load(root / "kitti_infos_train.pkl") + _load(root / "kitti_infos_val.pkl"):
        idx, annos = info["point_cloud"]["lidar_idx"], info["annos"]
        points = np.fromfile(root / "training" / "velodyne" / ("%s.bin" % idx), dtype=np.float32).reshape(-1, 4)
        calib = calibration_kitti.Calibration(root / "training" / "calib" / ("%s.txt" % idx))
        fov = points[kitti_utils.get_fov_flag(calib.lidar_to_rect(points[:, 0:3]), info["image"]["image_shape"],
                                              calib)]
        num_objects = int((annos["name"] != "DontCare").sum())
        expected = [_exact_count(fov[:, 0:3], box) for box in annos["gt_boxes_lidar"]]
        assert annos["num_points_in_gt"].dtype == np.int32
        assert annos["num_points_in_gt"][:num_objects].tolist() == expected
        assert (annos["num_points_in_gt"][num_objects:] == -1).all()
        checked += num_objects
    assert checked >= 10


@pytest.mark.skipif(not HAVE_OPENPCDET, reason=SKIP_REASON)
def test_kitti_infos_and_gt_database_equal_openpcdet(sim_kitti, tmp_path, monkeypatch, capsys):
    ours, theirs = tmp_path / "ours", tmp_path / "openpcdet"
    shutil.copytree(sim_kitti, ours)
    shutil.copytree(sim_kitti, theirs)
    create_kitti_infos(load_cfg("kitti_dataset.yaml"), KITTI_CLASSES, ours, ours, workers=1, logger=LOGGER)
    with openpcdet_oracle(monkeypatch) as load:
        kitti_module = load("pcdet.datasets.kitti.kitti_dataset")
        kitti_module.Path = Path  # its `__main__` block imports Path, which create_groundtruth_database uses
        kitti_module.create_kitti_infos(_openpcdet_cfg("kitti_dataset.yaml"), KITTI_CLASSES, theirs, theirs,
                                        workers=1)
    for name in KITTI_FILES:
        assert compare(_load(ours / name), _load(theirs / name)) == [], name
    assert sum(len(v) for v in _load(ours / "kitti_dbinfos_train.pkl").values()) >= 5
    _same_folder_files(ours / "gt_database", theirs / "gt_database")


def _placeholder_tfrecords(root: Path) -> None:
    """OpenPCDet's `process_single_sequence` returns [] unless `raw_data/<sequence>.tfrecord` exists, even
    when it then only loads the processed pkl."""
    (root / "raw_data").mkdir()
    for split in ("train", "val"):
        for entry in (root / "ImageSets" / ("%s.txt" % split)).read_text().split():
            (root / "raw_data" / entry).write_bytes(b"")


@pytest.mark.skipif(not HAVE_OPENPCDET, reason=SKIP_REASON)
def test_waymo_infos_and_gt_database_equal_openpcdet(tmp_path, monkeypatch, capsys):
    ours, theirs = tmp_path / "ours", tmp_path / "openpcdet"
    simulate(["--out", str(ours), "--format", "waymo", "--frames", "6", "--frames_per_sequence", "2", "--seed", "0",
              "--azimuth_steps", "1024"])
    shutil.copytree(ours, theirs)
    _placeholder_tfrecords(theirs)
    create_waymo_infos(load_cfg("waymo_dataset.yaml"), WAYMO_CLASSES, ours, ours, processed_data_tag=WAYMO_TAG,
                       logger=LOGGER)
    with openpcdet_oracle(monkeypatch) as load:
        waymo_module = load("pcdet.datasets.waymo.waymo_dataset")
        cfg = _openpcdet_cfg("waymo_dataset.yaml")
        cfg.PROCESSED_DATA_TAG = WAYMO_TAG
        waymo_module.create_waymo_infos(cfg, WAYMO_CLASSES, theirs, theirs, raw_data_tag="raw_data",
                                        processed_data_tag=WAYMO_TAG, workers=1)
    for name in WAYMO_FILES:
        assert compare(_load(ours / name), _load(theirs / name)) == [], name
    assert len(_load(ours / WAYMO_FILES[0])) == 4
    stem = "%s_gt_database_train_sampled_1" % WAYMO_TAG
    _same_folder_files(ours / stem, theirs / stem)
    global_ours, global_theirs = np.load(ours / ("%s_global.npy" % stem)), np.load(theirs / ("%s_global.npy" % stem))
    assert global_ours.dtype == global_theirs.dtype and np.array_equal(global_ours, global_theirs)
