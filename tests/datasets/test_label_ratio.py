"""LABEL_RATIO (fraction, determinism, no leak through gt sampling) and UNLABELED pre-training mode."""
import builtins
import shutil

import numpy as np
import pytest

from pcdet_trail.datasets import KittiDataset, WaymoDataset, build_dataloader
from pcdet_trail.datasets.augmentor.database_sampler import DataBaseSampler, frame_key
from pcdet_trail.datasets.label_ratio import select_labeled_indices

KITTI_CLASSES = ["Car", "Pedestrian", "Cyclist"]
WAYMO_CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]


def test_selection_fraction_determinism_and_nesting():
    kept_20 = select_labeled_indices(3712, 0.2, seed=0)
    assert len(kept_20) == 742 and len(np.unique(kept_20)) == 742 and (np.diff(kept_20) > 0).all()
    np.testing.assert_array_equal(kept_20, select_labeled_indices(3712, 0.2, seed=0))
    kept_50 = select_labeled_indices(3712, 0.5, seed=0)
    assert len(kept_50) == 1856 and set(kept_20) <= set(kept_50)
    assert len(select_labeled_indices(3712, 1.0, seed=0)) == 3712
    assert not np.array_equal(kept_20, select_labeled_indices(3712, 0.2, seed=1))
    assert len(select_labeled_indices(3, 0.1)) == 1
    for bad in (0.0, 1.5, -0.2):
        with pytest.raises(ValueError, match="LABEL_RATIO"):
            select_labeled_indices(10, bad)


def _record_sampled_frames(monkeypatch):
    seen = []
    original = DataBaseSampler._load_object_points

    def recording(self, info):
        seen.append(frame_key(info))
        return original(self, info)

    monkeypatch.setattr(DataBaseSampler, "_load_object_points", recording)
    return seen


def test_kitti_label_ratio_keeps_a_fraction_without_leaks(kitti_root, kitti_cfg, monkeypatch):
    kitti_cfg.LABEL_RATIO, kitti_cfg.LABEL_RATIO_SEED = 0.67, 0
    dataset = KittiDataset(kitti_cfg, KITTI_CLASSES, training=True, root_path=kitti_root)
    kept = [info["point_cloud"]["lidar_idx"] for info in dataset.kitti_infos]
    assert len(kept) == 2 and set(kept) < {"000000", "000002", "000004"}
    again = KittiDataset(kitti_cfg, KITTI_CLASSES, training=True, root_path=kitti_root)
    assert [info["point_cloud"]["lidar_idx"] for info in again.kitti_infos] == kept
    sampler = dataset.data_augmentor.database_samplers()[0]
    db_frames = {frame_key(info) for infos in sampler.db_infos.values() for info in infos}
    assert db_frames <= set(kept)
    seen = _record_sampled_frames(monkeypatch)
    np.random.seed(0)
    for k in range(6):
        dataset[k % 2]
    assert seen and set(seen) <= set(kept)
    # evaluation is never subsampled
    assert len(KittiDataset(kitti_cfg, KITTI_CLASSES, training=False, root_path=kitti_root)) == 3


def test_without_label_ratio_the_database_is_untouched(kitti_root, kitti_cfg):
    dataset = KittiDataset(kitti_cfg, KITTI_CLASSES, training=True, root_path=kitti_root)
    sampler = dataset.data_augmentor.database_samplers()[0]
    db_frames = {frame_key(info) for infos in sampler.db_infos.values() for info in infos}
    assert len(dataset) == 3 and len(db_frames) >= 2


def test_waymo_label_ratio_filters_by_sequence_and_sample(waymo_root, waymo_cfg, monkeypatch):
    waymo_cfg.LABEL_RATIO, waymo_cfg.LABEL_RATIO_SEED = 0.5, 3
    dataset = WaymoDataset(waymo_cfg, WAYMO_CLASSES, training=True, root_path=waymo_root)
    kept = {(info["point_cloud"]["lidar_sequence"], info["point_cloud"]["sample_idx"]) for info in dataset.infos}
    assert len(kept) == 3  # half of the 6 training frames
    sampler = dataset.data_augmentor.database_samplers()[0]
    db_frames = {frame_key(info) for infos in sampler.db_infos.values() for info in infos}
    assert db_frames and db_frames <= kept
    seen = _record_sampled_frames(monkeypatch)
    np.random.seed(1)
    for k in range(len(dataset)):
        dataset[k]
    assert set(seen) <= kept


def _forbid_label_files(monkeypatch):
    real_open = builtins.open

    def guarded(file, *args, **kwargs):
        assert "label_2" not in str(file), f"a label file was opened: {file}"
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", guarded)


def test_unlabeled_kitti_without_labels_or_infos(kitti_root, kitti_cfg, tmp_path, monkeypatch):
    root = tmp_path / "kitti_raw"
    shutil.copytree(kitti_root / "ImageSets", root / "ImageSets")
    for sub in ("velodyne", "calib", "image_2"):
        shutil.copytree(kitti_root / "training" / sub, root / "training" / sub)
    kitti_cfg.UNLABELED = True
    _forbid_label_files(monkeypatch)
    dataset, loader, _ = build_dataloader(kitti_cfg, KITTI_CLASSES, batch_size=2, dist=False, root_path=root,
                                          workers=0, training=True)
    assert len(dataset) == 3 and not dataset.data_augmentor.database_samplers()
    np.random.seed(0)
    batch = next(iter(loader))
    assert "gt_boxes" not in batch and batch["voxels"].shape[0] > 0 and batch["points"].shape[1] == 5
    assert "flip_x" in batch and "noise_rot" in batch  # world augmentations still run
    assert batch["image_shape"].tolist() == [[375, 1242]] * 2


def test_unlabeled_kitti_with_infos_ignores_annos(kitti_root, kitti_cfg, monkeypatch):
    kitti_cfg.UNLABELED = True
    _forbid_label_files(monkeypatch)
    dataset = KittiDataset(kitti_cfg, KITTI_CLASSES, training=True, root_path=kitti_root)
    assert all("annos" not in info for info in dataset.kitti_infos)
    assert "gt_boxes" not in dataset[0]


def test_unlabeled_waymo(waymo_root, waymo_cfg):
    waymo_cfg.UNLABELED = True
    dataset = WaymoDataset(waymo_cfg, WAYMO_CLASSES, training=True, root_path=waymo_root)
    sample = dataset[0]
    assert "gt_boxes" not in sample and sample["points"].shape[1] == 5 and len(dataset) == 6


def test_missing_split_list_in_unlabeled_mode(kitti_cfg, tmp_path):
    kitti_cfg.UNLABELED = True
    (tmp_path / "training" / "velodyne").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="ImageSets"):
        KittiDataset(kitti_cfg, KITTI_CLASSES, training=True, root_path=tmp_path)
