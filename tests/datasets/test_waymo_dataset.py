"""Waymo (OpenPCDet processed layout): infos, GT database, loading, sampling interval, batches, evaluation."""
import pickle

import numpy as np
import pytest
import torch

from pcdet_trail.datasets import WaymoDataset, build_dataloader
from pcdet_trail.datasets.augmentor.database_sampler import DataBaseSampler
from pcdet_trail.datasets.waymo import waymo_utils

CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]
TAG = "waymo_processed_data_v0_5_0"


def load_pkl(path):
    with open(path, "rb") as f:
        return pickle.load(f)


def test_combined_infos_and_gt_database(waymo_root):
    train = load_pkl(waymo_root / f"{TAG}_infos_train.pkl")
    val = load_pkl(waymo_root / f"{TAG}_infos_val.pkl")
    assert len(train) == 6 and len(val) == 3
    assert train[0]["frame_id"].endswith("_000") and train[3]["point_cloud"]["sample_idx"] == 0
    db_infos = load_pkl(waymo_root / f"{TAG}_waymo_dbinfos_train_sampled_1.pkl")
    stacked = np.load(waymo_root / f"{TAG}_gt_database_train_sampled_1_global.npy")
    assert set(db_infos) <= set(CLASSES) and "Vehicle" in db_infos
    for name, infos in db_infos.items():
        for db in infos:
            assert set(db) == {"name", "path", "sequence_name", "sample_idx", "gt_idx", "box3d_lidar",
                               "num_points_in_gt", "difficulty", "global_data_offset"}
            assert db["path"].startswith(f"{TAG}_gt_database_train_sampled_1/{db['sequence_name']}_")
            pts = np.fromfile(waymo_root / db["path"], dtype=np.float32).reshape(-1, 5)
            start, end = db["global_data_offset"]
            np.testing.assert_array_equal(stacked[start:end], pts)
            assert len(pts) == db["num_points_in_gt"] and db["box3d_lidar"].shape == (9,)
            if name == "Vehicle":  # OpenPCDet keeps Vehicles of every 4th info only
                frame = [i for i, info in enumerate(train)
                         if info["point_cloud"]["lidar_sequence"] == db["sequence_name"]
                         and info["point_cloud"]["sample_idx"] == db["sample_idx"]][0]
                assert frame % 4 == 0


def test_lidar_loading_and_sampled_interval(waymo_root, waymo_cfg):
    dataset = WaymoDataset(waymo_cfg, CLASSES, training=True, root_path=waymo_root)
    info = dataset.infos[1]
    seq, idx = info["point_cloud"]["lidar_sequence"], info["point_cloud"]["sample_idx"]
    raw = np.load(waymo_root / TAG / seq / ("%04d.npy" % idx))
    points = dataset.get_lidar(seq, idx)
    assert points.shape == (len(raw), 5)
    np.testing.assert_allclose(points[:, 3], np.tanh(raw[:, 3]), rtol=1e-6)
    np.testing.assert_array_equal(points[:, 4], raw[:, 4])
    waymo_cfg.SAMPLED_INTERVAL.train = 2
    sampled = WaymoDataset(waymo_cfg, CLASSES, training=True, root_path=waymo_root)
    assert [i["frame_id"] for i in sampled.infos] == [i["frame_id"] for i in dataset.infos[::2]]
    assert dataset.sample_sequence_list[0].endswith("_with_camera_labels")  # .tfrecord stripped


def test_training_batch(waymo_root, waymo_cfg):
    dataset, loader, _ = build_dataloader(waymo_cfg, CLASSES, batch_size=2, dist=False, root_path=waymo_root,
                                          workers=0, training=True)
    assert dataset.grid_size.tolist() == [1504, 1504, 40] and dataset.point_feature_encoder.num_point_features == 5
    np.random.seed(0)
    batch = next(iter(loader))
    assert batch["points"].shape[1] == 6 and batch["voxels"].shape[1:] == (5, 5)
    assert batch["voxel_coords"].shape[1] == 4 and batch["gt_boxes"].shape[2] == 8
    real = batch["gt_boxes"][np.abs(batch["gt_boxes"]).sum(axis=2) > 0]
    assert set(np.unique(real[:, 7])) <= {1.0, 2.0, 3.0}
    assert len(batch["metadata"]) == 2 and "context_name" in batch["metadata"][0]
    assert "num_points_in_gt" not in batch and "flip_y" in batch


def test_gt_sampling_from_the_stacked_database(waymo_root, waymo_cfg):
    cfg = waymo_cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST[0]
    from_files = DataBaseSampler(waymo_root, cfg, CLASSES)
    cfg.USE_SHARED_MEMORY = True
    mapped = DataBaseSampler(waymo_root, cfg, CLASSES)
    for info in from_files.db_infos["Vehicle"][:5]:
        np.testing.assert_array_equal(from_files._load_object_points(info), mapped._load_object_points(info))


def _perfect_predictions(dataset):
    det_annos = []
    for k in range(len(dataset)):
        sample = dataset[k]
        boxes = sample["gt_boxes"][dataset.infos[k]["annos"]["num_points_in_gt"] > 0]  # the metric drops empty GT
        pred = {"pred_boxes": torch.from_numpy(boxes[:, :7]), "pred_scores": torch.linspace(0.99, 0.5, len(boxes)),
                "pred_labels": torch.from_numpy(boxes[:, 7].astype(np.int64))}
        batch = {"frame_id": np.array([sample["frame_id"]]), "metadata": [sample["metadata"]]}
        det_annos += dataset.generate_prediction_dicts(batch, [pred], CLASSES)
    return det_annos


def test_evaluation_metrics(waymo_root, waymo_cfg):
    pytest.importorskip("pcdet_trail.datasets.waymo.waymo_eval")
    dataset = WaymoDataset(waymo_cfg, CLASSES, training=False, root_path=waymo_root)
    det_annos = _perfect_predictions(dataset)
    assert det_annos[0]["boxes_lidar"].shape[1] == 7 and "metadata" in det_annos[0]
    result_str, ap = dataset.evaluation(det_annos, CLASSES, eval_metric="waymo")
    assert result_str.startswith("\n")
    assert ap["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/AP"] > 0.99
    _, kitti_ap = dataset.evaluation(_perfect_predictions(dataset), CLASSES, eval_metric="kitti")
    assert kitti_ap["Car_3d/easy_R40"] > 0
    with pytest.raises(ValueError, match="eval_metric"):
        dataset.evaluation(det_annos, CLASSES, eval_metric="nuscenes")
    _, fewer = dataset.evaluation(det_annos[1:], CLASSES, eval_metric="waymo")
    assert fewer["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/AP"] < ap["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/AP"]


def test_layout_helpers(tmp_path):
    assert waymo_utils.sequence_name_from_entry("segment-1_with_camera_labels.tfrecord\n") == \
        "segment-1_with_camera_labels"
    assert waymo_utils.frame_id("seg", 7) == "seg_007"
    (tmp_path / "training_segment-9").mkdir()
    (tmp_path / "training_segment-9" / "training_segment-9.pkl").write_bytes(b"")
    assert waymo_utils.sequence_info_path(tmp_path, "segment-9").parent.name == "training_segment-9"
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        waymo_utils.save_points_npy(np.zeros((3, 5), np.float32), tmp_path / "x.npy")
