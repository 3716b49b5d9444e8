"""Users' own data: the custom layout (simulator -> create_custom_infos -> dataloader -> SECOND training), the
label-free folder of mixed scans, the point readers and one-line errors for bad files."""
import copy
import pickle
import runpy
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from openpcdet_oracle import (HAVE_OPENPCDET, LOGGER, OPENPCDET_ROOT, SKIP_REASON, compare, load_cfg,
                              openpcdet_oracle)
from pcdet_trail.datasets import CustomDataset, build_dataloader
from pcdet_trail.datasets.custom import custom_dataset, point_readers
from pcdet_trail.datasets.synthetic.__main__ import main as simulate
from pcdet_trail.ops.roiaware_pool3d.roiaware_pool3d_utils import points_in_boxes_cpu
from pcdet_trail.utils.errors import DatasetError, MissingFileError

REPO = Path(__file__).resolve().parents[2]
CFG_FILE = REPO / "cfgs" / "dataset_configs" / "custom_dataset.yaml"
CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]
FEATURES = ["x", "y", "z", "intensity"]
SIM = ["--format", "custom", "--seed", "0", "--azimuth_steps", "512"]


def _load(path: Path):
    with open(path, "rb") as f:
        return pickle.load(f)  # test-made files


@pytest.fixture(scope="module")
def sim_custom(tmp_path_factory) -> Path:
    """6 simulated frames in the custom layout, without infos."""
    root = tmp_path_factory.mktemp("custom") / "raw"
    simulate(["--out", str(root), "--frames", "6", *SIM])
    return root


@pytest.fixture(scope="module")
def custom_root(sim_custom, tmp_path_factory) -> Path:
    """The same frames with infos and the GT database, made by the documented command."""
    root = tmp_path_factory.mktemp("custom_infos") / "custom"
    shutil.copytree(sim_custom, root)
    custom_dataset.main(["create_custom_infos", str(CFG_FILE), "--data_path", str(root), "--workers", "1"])
    return root


def _cfg(**overrides):
    cfg = copy.deepcopy(load_cfg("custom_dataset.yaml"))
    cfg.update(overrides)
    return cfg


def test_simulator_writes_the_custom_layout(sim_custom):
    ids = ["%06d" % i for i in range(6)]
    assert sorted(p.name for p in (sim_custom / "points").iterdir()) == [i + ".npy" for i in ids]
    assert (sim_custom / "ImageSets" / "train.txt").read_text().split() == ids[0::2]
    assert (sim_custom / "ImageSets" / "val.txt").read_text().split() == ids[1::2]
    points = np.load(sim_custom / "points" / "000000.npy")
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4 and len(points) > 5000
    boxes, names = custom_dataset.parse_label_file(sim_custom / "labels" / "000000.txt")
    assert boxes.shape == (len(names), 7) and len(names) > 0 and set(names) <= set(CLASSES)


def test_infos_and_gt_database_in_openpcdet_format(custom_root):
    train, val = _load(custom_root / "custom_infos_train.pkl"), _load(custom_root / "custom_infos_val.pkl")
    assert [i["point_cloud"]["lidar_idx"] for i in train] == ["000000", "000002", "000004"]
    assert [i["point_cloud"]["lidar_idx"] for i in val] == ["000001", "000003", "000005"]
    info = train[1]
    assert info["point_cloud"] == {"num_features": 4, "lidar_idx": "000002"}
    assert set(info["annos"]) == {"name", "gt_boxes_lidar"}
    boxes, names = custom_dataset.parse_label_file(custom_root / "labels" / "000002.txt")
    assert info["annos"]["gt_boxes_lidar"].dtype == np.float32
    np.testing.assert_array_equal(info["annos"]["gt_boxes_lidar"], boxes)
    assert info["annos"]["name"].tolist() == names.tolist()
    db_infos = _load(custom_root / "custom_dbinfos_train.pkl")
    assert set(db_infos) <= set(CLASSES) and sum(map(len, db_infos.values())) == sum(len(i["annos"]["name"])
                                                                                     for i in train)
    entry = db_infos["Vehicle"][0]
    assert set(entry) == {"name", "path", "gt_idx", "box3d_lidar", "num_points_in_gt"}
    gt_points = np.fromfile(custom_root / entry["path"], dtype=np.float32).reshape(-1, 4)
    assert gt_points.shape[0] == entry["num_points_in_gt"]
    frame = Path(entry["path"]).name.split("_")[0]
    points = np.load(custom_root / "points" / ("%s.npy" % frame))
    inside = points_in_boxes_cpu(points[:, :3], entry["box3d_lidar"][None])[0] > 0
    np.testing.assert_allclose(gt_points[:, :3] + entry["box3d_lidar"][:3], points[inside, :3], atol=1e-5)


def test_dataloader_batch_with_gt_sampling(custom_root):
    cfg = _cfg(POINT_CLOUD_RANGE=[-40.0, -40.0, -2.0, 40.0, 40.0, 4.0])
    dataset, loader, _ = build_dataloader(cfg, CLASSES, batch_size=2, dist=False, root_path=custom_root, workers=0,
                                          training=True, logger=LOGGER)
    assert isinstance(dataset, CustomDataset) and len(dataset) == 3
    batch = next(iter(loader))
    assert batch["batch_size"] == 2 and batch["gt_boxes"].shape[0] == 2 and batch["gt_boxes"].shape[2] == 8
    assert batch["voxels"].shape[1:] == (5, 4) and batch["points"].shape[1] == 5
    assert set(np.unique(batch["gt_boxes"][..., 7])) - {0.0} <= {1.0, 2.0, 3.0}


def test_label_ratio_keeps_database_objects_of_kept_frames(custom_root):
    dataset = CustomDataset(_cfg(LABEL_RATIO=0.34), CLASSES, training=True, root_path=custom_root, logger=LOGGER)
    kept = {info["point_cloud"]["lidar_idx"] for info in dataset.custom_infos}
    assert len(kept) == 1
    sampler = dataset.data_augmentor.database_samplers()[0]
    frames = {Path(info["path"]).name.split("_")[0] for infos in sampler.db_infos.values() for info in infos}
    assert frames and frames <= kept


def _write_pcd(path: Path, points: np.ndarray, encoding: str) -> None:
    from pypcd4 import Encoding, PointCloud

    cloud = PointCloud.from_points(points, ["x", "y", "z", "intensity"], [np.float32] * 4)
    cloud.save(path, encoding={"ascii": Encoding.ASCII, "binary": Encoding.BINARY,
                               "binary_compressed": Encoding.BINARY_COMPRESSED}[encoding])


def _write_las(path: Path, points: np.ndarray) -> None:
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales = np.array([0.001, 0.001, 0.001])
    las.header.offsets = np.zeros(3)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = np.round(points[:, 3] * point_readers.LAS_INTENSITY_SCALE).astype(np.uint16)
    las.write(str(path))


def _points(num: int = 500, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-30, -30, -2], [30, 30, 3], size=(num, 3))
    return np.concatenate([xyz, rng.uniform(0, 1, size=(num, 1))], axis=1).astype(np.float32)


def test_npy_and_bin_round_trip(tmp_path):
    points = _points()
    np.save(tmp_path / "a.npy", points)
    points.tofile(tmp_path / "a.bin")
    for name in ("a.npy", "a.bin"):
        read = point_readers.read_points(tmp_path / name, FEATURES)
        assert read.dtype == np.float32
        np.testing.assert_array_equal(read, points)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(tmp_path, encoding):
    pytest.importorskip("pypcd4", reason="reading .pcd needs the optional pypcd4 (pip install pcdet-trail[pcd])")
    points = _points()
    _write_pcd(tmp_path / "a.pcd", points, encoding)
    read = point_readers.read_points(tmp_path / "a.pcd", FEATURES)
    np.testing.assert_allclose(read, points, rtol=1e-6, atol=1e-6)  # ascii keeps 8 significant digits
    np.testing.assert_array_equal(point_readers.read_points(tmp_path / "a.pcd", ["x", "y", "z"]), read[:, :3])
    with pytest.raises(DatasetError, match=r"a\.pcd: no field\(s\) \['ring'\]"):
        point_readers.read_points(tmp_path / "a.pcd", ["x", "y", "z", "ring"])


def test_las_round_trip(tmp_path):
    pytest.importorskip("laspy", reason="reading .las needs the optional laspy (pip install pcdet-trail[las])")
    points = _points()
    _write_las(tmp_path / "a.las", points)
    read = point_readers.read_points(tmp_path / "a.las", FEATURES)
    np.testing.assert_allclose(read[:, :3], points[:, :3], atol=5e-4 + 1e-5)  # 1 mm LAS scale
    np.testing.assert_allclose(read[:, 3], points[:, 3], atol=1.0 / point_readers.LAS_INTENSITY_SCALE)


def test_unlabeled_folder_of_mixed_scans(tmp_path, sim_custom):
    """A folder of scans (no points/, labels, ImageSets or infos) -> UNLABELED frames -> a batch without boxes."""
    scans = tmp_path / "scans"
    scans.mkdir()
    sim_points = np.load(sim_custom / "points" / "000000.npy")
    np.save(scans / "a_scan.npy", sim_points)
    sim_points.tofile(scans / "b_scan.bin")
    expected = ["a_scan", "b_scan"]
    try:
        _write_pcd(scans / "c_scan.pcd", sim_points, "binary")
        expected.append("c_scan")
    except ImportError:
        pass
    try:
        _write_las(scans / "d_scan.las", sim_points)
        expected.append("d_scan")
    except ImportError:
        pass
    (scans / "notes.txt").write_text("not a scan")
    cfg = _cfg(UNLABELED=True, POINT_CLOUD_RANGE=[-40.0, -40.0, -2.0, 40.0, 40.0, 4.0])
    dataset, loader, _ = build_dataloader(cfg, CLASSES, batch_size=len(expected), dist=False, root_path=scans,
                                          workers=0, training=True, logger=LOGGER)
    assert [info["point_cloud"]["lidar_idx"] for info in dataset.custom_infos] == expected
    batch = next(iter(loader))
    assert batch["batch_size"] == len(expected) and "gt_boxes" not in batch
    assert sorted(batch["frame_id"].tolist()) == expected


def test_unlabeled_simulator_output_needs_no_infos(tmp_path):
    root = tmp_path / "unlabeled"
    simulate(["--out", str(root), "--frames", "2", "--no_labels", *SIM])
    assert sorted(p.name for p in root.iterdir()) == ["points"]
    dataset = CustomDataset(_cfg(UNLABELED=True), CLASSES, training=True, root_path=root, logger=LOGGER)
    assert len(dataset) == 2 and "gt_boxes" not in dataset[0]


@pytest.mark.parametrize("name, content, message", [
    ("cols.npy", np.zeros((10, 5), np.float32), r"cols\.npy: shape \(10, 5\), expected \(N, 4\)"),
    ("nan.npy", np.full((10, 4), np.nan, np.float32), r"nan\.npy: 10 of 10 points have NaN"),
    ("short.bin", b"\x00" * 20, r"short\.bin: 20 bytes is not a multiple of 16"),
    ("junk.npy", b"not numpy at all", r"junk\.npy: not a readable \.npy"),
    ("junk.pcd", b"# .PCD v0.7\nFIELDS x y\nbroken", r"junk\.pcd: (not a readable PCD|reading \.pcd needs)"),
    ("junk.las", b"LASF" + b"\x00" * 10, r"junk\.las: (not a readable LAS|reading \.las needs)"),
    ("scan.xyz", b"1 2 3", r"scan\.xyz: unknown suffix"),
])
def test_bad_point_files_are_one_line_errors(tmp_path, name, content, message):
    path = tmp_path / name
    if isinstance(content, np.ndarray):
        np.save(path, content)
    else:
        path.write_bytes(content)
    with pytest.raises(DatasetError, match=message) as err:
        point_readers.read_points(path, FEATURES)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_bad_labels_and_missing_files(tmp_path, sim_custom, capsys):
    root = tmp_path / "custom"
    shutil.copytree(sim_custom, root)
    label = root / "labels" / "000002.txt"
    label.write_text("1 2 3 4 5 6 Vehicle\n")
    with pytest.raises(DatasetError, match=r"000002\.txt line 1: 7 values, expected 8"):
        custom_dataset.parse_label_file(label)
    label.write_text("1 2 3 4 5 six 0 Vehicle\n")
    with pytest.raises(DatasetError, match=r"000002\.txt line 1: .* is not 7 numbers"):
        custom_dataset.parse_label_file(label)
    label.unlink()
    with pytest.raises(SystemExit, match=r"custom_dataset: error: label file not found: .*000002\.txt") as err:
        custom_dataset.main(["create_custom_infos", str(CFG_FILE), "--data_path", str(root), "--workers", "1"])
    assert "\n" not in str(err.value)
    (root / "points" / "000000.npy").unlink()
    dataset = CustomDataset(_cfg(UNLABELED=True), CLASSES, training=True, root_path=root, logger=LOGGER)
    with pytest.raises(MissingFileError, match=r"point file not found: .*points/000000"):
        dataset[0]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MissingFileError, match=r"no \.npy/\.bin/\.pcd/\.las/\.laz files in"):
        CustomDataset(_cfg(UNLABELED=True), CLASSES, training=True, root_path=empty, logger=LOGGER)


TRAIL_CUSTOM_CFG = """
_BASE_CONFIG_: cfgs/trail_models/second_tiny_kitti.yaml
CLASS_NAMES: ['Vehicle', 'Pedestrian', 'Cyclist']
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/custom_dataset.yaml
    UNLABELED: True
    POINT_CLOUD_RANGE: [-25.6, -25.6, -2, 25.6, 25.6, 4]
    DATA_AUGMENTOR: {DISABLE_AUG_LIST: ['placeholder'], AUG_CONFIG_LIST: []}
"""


def test_trail_pretraining_views_from_unlabelled_scans(tmp_path):
    """TraIL-Det's paired views come out of a plain folder of the user's scans (no labels, infos or ImageSets)."""
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_yaml_file

    scans = tmp_path / "scans"
    simulate(["--out", str(scans), "--frames", "2", "--no_labels", *SIM])
    cfg_file = tmp_path / "trail_custom.yaml"
    cfg_file.write_text(TRAIL_CUSTOM_CFG)
    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    np.random.seed(0)
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                          root_path=scans, workers=0, training=True, logger=LOGGER)
    assert isinstance(dataset, CustomDataset) and len(dataset) == 2
    batch = next(iter(loader))
    assert batch["batch_size"] == 2 and "gt_boxes" not in batch  # the two views of one scan
    assert batch["voxels"].shape[0] > 0 and set(batch["voxel_coords"][:, 0].tolist()) == {0, 1}


SECOND_CUSTOM_CFG = """
_BASE_CONFIG_: cfgs/kitti_models/second_tiny.yaml
CLASS_NAMES: ['Vehicle', 'Pedestrian', 'Cyclist']
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/custom_dataset.yaml
    POINT_CLOUD_RANGE: [-25.6, -25.6, -2, 25.6, 25.6, 4]
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True
        - NAME: shuffle_points
          SHUFFLE_ENABLED: {'train': True, 'test': False}
        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.2, 0.2, 0.15]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {'train': 16000, 'test': 16000}
MODEL:
    DENSE_HEAD:
        ANCHOR_GENERATOR_CONFIG: [
            {'class_name': 'Vehicle', 'anchor_sizes': [[4.7, 2.1, 1.7]], 'anchor_rotations': [0, 1.57],
             'anchor_bottom_heights': [0], 'align_center': False, 'feature_map_stride': 8,
             'matched_threshold': 0.55, 'unmatched_threshold': 0.4},
            {'class_name': 'Pedestrian', 'anchor_sizes': [[0.91, 0.86, 1.73]], 'anchor_rotations': [0, 1.57],
             'anchor_bottom_heights': [0], 'align_center': False, 'feature_map_stride': 8,
             'matched_threshold': 0.5, 'unmatched_threshold': 0.35},
            {'class_name': 'Cyclist', 'anchor_sizes': [[1.78, 0.84, 1.78]], 'anchor_rotations': [0, 1.57],
             'anchor_bottom_heights': [0], 'align_center': False, 'feature_map_stride': 8,
             'matched_threshold': 0.5, 'unmatched_threshold': 0.35}
        ]
"""


def test_train_second_tiny_on_custom_data(custom_root, tmp_path):
    """scripts/train.py on the custom layout: 2 iterations of SECOND, a checkpoint, the KITTI-metric evaluation."""
    from pcdet_trail.engine import cli

    cfg_file = tmp_path / "second_custom.yaml"
    cfg_file.write_text(SECOND_CUSTOM_CFG)
    out = tmp_path / "out"
    namespace = runpy.run_path(str(REPO / "scripts" / "train.py"), run_name="custom_test")
    status = cli.run_guarded(lambda: namespace["main"]([
        "--cfg_file", str(cfg_file), "--batch_size", "2", "--epochs", "1", "--workers", "0", "--output_dir", str(out),
        "--device", "cpu", "--set", "DATA_CONFIG.DATA_PATH", str(custom_root)]), "train.py")
    assert status in (0, None)
    checkpoint = torch.load(out / "ckpt" / "checkpoint_epoch_1.pth", weights_only=True)
    assert checkpoint["epoch"] == 1 and checkpoint["it"] == 2  # 3 train frames, batch 2
    assert list((out / "eval").rglob("result.pkl"))


@pytest.mark.skipif(not HAVE_OPENPCDET, reason=SKIP_REASON)
def test_custom_infos_equal_openpcdet(sim_custom, custom_root, tmp_path, monkeypatch, capsys):
    import yaml
    from easydict import EasyDict

    theirs = tmp_path / "openpcdet"
    shutil.copytree(sim_custom, theirs)
    with open(Path(OPENPCDET_ROOT) / "tools" / "cfgs" / "dataset_configs" / "custom_dataset.yaml") as f:
        cfg = EasyDict(yaml.safe_load(f))
    with openpcdet_oracle(monkeypatch) as load:
        module = load("pcdet.datasets.custom.custom_dataset")
        module.Path = Path  # its `__main__` block imports Path, which create_groundtruth_database uses
        module.create_custom_infos(cfg, CLASSES, theirs, theirs, workers=1)
    for name in ("custom_infos_train.pkl", "custom_infos_val.pkl", "custom_dbinfos_train.pkl"):
        assert compare(_load(custom_root / name), _load(theirs / name)) == [], name
    ours_db, theirs_db = custom_root / "gt_database", theirs / "gt_database"
    names = sorted(p.name for p in ours_db.iterdir())
    assert names == sorted(p.name for p in theirs_db.iterdir())
    assert all((ours_db / n).read_bytes() == (theirs_db / n).read_bytes() for n in names)
