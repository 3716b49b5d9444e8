"""KITTI: info files, GT database, dataloader batches, predictions and evaluation on simulated data."""
import pickle

import numpy as np
import pytest
import torch

from pcdet_trail.datasets import KittiDataset, build_dataloader
from pcdet_trail.datasets.kitti import kitti_utils
from pcdet_trail.ops.roiaware_pool3d.roiaware_pool3d_utils import points_in_boxes_cpu
from pcdet_trail.utils import box_utils
from pcdet_trail.utils.calibration_kitti import Calibration
from pcdet_trail.utils.object3d_kitti import get_objects_from_label

CLASSES = ["Car", "Pedestrian", "Cyclist"]


def load_pkl(path):
    with open(path, "rb") as f:
        return pickle.load(f)


def test_info_files_have_openpcdet_fields(kitti_root):
    train = load_pkl(kitti_root / "kitti_infos_train.pkl")
    val = load_pkl(kitti_root / "kitti_infos_val.pkl")
    test = load_pkl(kitti_root / "kitti_infos_test.pkl")
    trainval = load_pkl(kitti_root / "kitti_infos_trainval.pkl")
    assert [i["point_cloud"]["lidar_idx"] for i in train] == ["000000", "000002", "000004"]
    assert [i["image"]["image_idx"] for i in trainval] == ["000000", "000002", "000004", "000001", "000003", "000005"]
    assert len(val) == 3 and len(test) == 2 and all("annos" not in i for i in test)
    info = train[1]
    assert info["point_cloud"] == {"num_features": 4, "lidar_idx": "000002"}
    assert info["image"]["image_shape"].dtype == np.int32 and info["image"]["image_shape"].tolist() == [375, 1242]
    for key in ("P2", "R0_rect", "Tr_velo_to_cam"):
        assert info["calib"][key].shape == (4, 4) and info["calib"][key][3, 3] == 1
    annos = info["annos"]
    expected = {"name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "score",
                "difficulty", "index", "gt_boxes_lidar", "num_points_in_gt"}
    assert set(annos) == expected
    num_gt = len(annos["name"])
    num_obj = int((annos["name"] != "DontCare").sum())
    assert annos["bbox"].shape == (num_gt, 4) and annos["dimensions"].shape == (num_gt, 3)
    assert annos["gt_boxes_lidar"].shape == (num_obj, 7)
    assert annos["difficulty"].dtype == np.int32 and annos["num_points_in_gt"].dtype == np.int32
    assert annos["index"].tolist() == list(range(num_obj)) + [-1] * (num_gt - num_obj)
    assert (annos["num_points_in_gt"][num_obj:] == -1).all() and (annos["num_points_in_gt"][:num_obj] >= 0).all()
    assert (annos["score"] == -1).all()
    # num_points_in_gt counts FOV points inside each LiDAR box's hull (OpenPCDet's in_hull: no 1 cm margin)
    calib = Calibration(kitti_root / "training/calib/000002.txt")
    points = kitti_utils.read_points_bin(kitti_root / "training/velodyne/000002.bin")
    fov = points[kitti_utils.get_fov_flag(calib.lidar_to_rect(points[:, :3]), info["image"]["image_shape"], calib)]
    corners = box_utils.boxes_to_corners_3d(annos["gt_boxes_lidar"])
    counts = np.array([box_utils.in_hull(fov[:, :3], c).sum() for c in corners])
    np.testing.assert_array_equal(counts, annos["num_points_in_gt"][:num_obj])


def test_gt_database(kitti_root):
    db_infos = load_pkl(kitti_root / "kitti_dbinfos_train.pkl")
    assert set(db_infos) <= {"Car", "Pedestrian", "Cyclist"} and len(db_infos["Car"]) > 0
    train_ids = {"000000", "000002", "000004"}
    for name, infos in db_infos.items():
        for db in infos[:10]:
            assert set(db) == {"name", "path", "image_idx", "gt_idx", "box3d_lidar", "num_points_in_gt", "difficulty",
                               "bbox", "score"}
            assert db["name"] == name and db["image_idx"] in train_ids
            assert db["path"] == f"gt_database/{db['image_idx']}_{name}_{db['gt_idx']}.bin"
            pts = np.fromfile(kitti_root / db["path"], dtype=np.float32).reshape(-1, 4)
            assert pts.shape[0] == db["num_points_in_gt"]
            box = db["box3d_lidar"].astype(np.float32).copy()
            box[:3] = 0
            if len(pts):
                assert points_in_boxes_cpu(pts[:, :3], box[None])[0].all()  # relative to the box centre


def test_train_batch_shapes_and_dtypes(kitti_root, kitti_cfg):
    dataset, loader, sampler = build_dataloader(kitti_cfg, CLASSES, batch_size=2, dist=False, root_path=kitti_root,
                                                workers=0, training=True)
    assert sampler is None and isinstance(dataset, KittiDataset) and len(dataset) == 3
    assert dataset.point_feature_encoder.num_point_features == 4
    assert dataset.grid_size.tolist() == [1408, 1600, 40] and dataset.voxel_size == [0.05, 0.05, 0.1]
    assert dataset.depth_downsample_factor is None and dataset.mode == "train" and dataset.training
    assert dataset.class_names == CLASSES and dataset.root_path == kitti_root and dataset.logger is not None
    np.testing.assert_allclose(dataset.point_cloud_range, [0, -40, -3, 70.4, 40, 1])
    np.random.seed(0)
    batch = next(iter(loader))
    assert batch["batch_size"] == 2 and batch["frame_id"].shape == (2,)
    points, coords = batch["points"], batch["voxel_coords"]
    assert points.dtype == np.float32 and points.shape[1] == 5 and set(np.unique(points[:, 0])) == {0.0, 1.0}
    assert (points[:, 1] >= 0).all() and (points[:, 1] <= 70.4).all() and (np.abs(points[:, 2]) <= 40).all()
    assert batch["voxels"].dtype == np.float32 and batch["voxels"].shape[1:] == (5, 4)
    assert coords.dtype == np.int32 and coords.shape == (batch["voxels"].shape[0], 4)
    assert set(np.unique(coords[:, 0])) == {0, 1}
    assert (coords[:, 1] < 40).all() and (coords[:, 2] < 1600).all() and (coords[:, 3] < 1408).all()
    assert batch["voxel_num_points"].dtype == np.int32
    assert batch["voxel_num_points"].min() >= 1 and batch["voxel_num_points"].max() <= 5
    gt = batch["gt_boxes"]
    assert gt.dtype == np.float32 and gt.ndim == 3 and gt.shape[0] == 2 and gt.shape[2] == 8
    real = gt[np.abs(gt).sum(axis=2) > 0]
    assert set(np.unique(real[:, 7])) <= {1.0, 2.0, 3.0} and (real[:, 3:6] > 0).all()
    assert len(batch["calib"]) == 2 and isinstance(batch["calib"][0], Calibration)
    assert batch["image_shape"].tolist() == [[375, 1242], [375, 1242]]
    assert batch["lidar_aug_matrix"].shape == (2, 4, 4) and "gt_names" not in batch and "road_plane" not in batch


def test_test_batches_follow_the_split_order(kitti_root, kitti_cfg):
    dataset, loader, _ = build_dataloader(kitti_cfg, CLASSES, batch_size=2, dist=False, root_path=kitti_root,
                                          workers=0, training=False)
    frames = [fid for batch in loader for fid in batch["frame_id"]]
    assert frames == ["000001", "000003", "000005"] and dataset.mode == "test"
    sample = dataset[0]
    assert sample["points"].shape[1] == 4 and "voxels" in sample and "gt_boxes" in sample


def test_training_samples_are_deterministic_for_a_seed(kitti_root, kitti_cfg):
    outputs = []
    for _ in range(2):  # the GT sampler keeps a cursor between calls, so use a fresh dataset each time
        dataset = KittiDataset(kitti_cfg, CLASSES, training=True, root_path=kitti_root)
        np.random.seed(123)
        outputs.append(dataset[1])
    np.testing.assert_array_equal(outputs[0]["points"], outputs[1]["points"])
    np.testing.assert_array_equal(outputs[0]["gt_boxes"], outputs[1]["gt_boxes"])
    np.testing.assert_array_equal(outputs[0]["voxels"], outputs[1]["voxels"])


def test_boxes_come_back_from_camera_labels(kitti_root, kitti_cfg):
    dataset = KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_root)
    sample = dataset[0]
    calib = Calibration(kitti_root / "training/calib/000001.txt")
    labels = [o for o in get_objects_from_label(kitti_root / "training/label_2/000001.txt")
              if o.cls_type in CLASSES]
    cam = np.array([[*o.loc, o.l, o.h, o.w, o.ry] for o in labels], dtype=np.float32)
    expected = box_utils.boxes3d_kitti_camera_to_lidar(cam, calib)
    np.testing.assert_allclose(sample["gt_boxes"][:, :7], expected, atol=1e-5)


def _perfect_predictions(dataset, loader):
    det_annos = []
    for batch in loader:
        pred_dicts = []
        for k in range(batch["batch_size"]):
            boxes = batch["gt_boxes"][k]
            boxes = boxes[np.abs(boxes).sum(axis=1) > 0]
            scores = torch.linspace(0.99, 0.5, len(boxes))  # distinct scores, as a real detector gives
            pred_dicts.append({"pred_boxes": torch.from_numpy(boxes[:, :7]), "pred_scores": scores,
                               "pred_labels": torch.from_numpy(boxes[:, 7].astype(np.int64))})
        det_annos += dataset.generate_prediction_dicts(batch, pred_dicts, CLASSES)
    return det_annos


def test_prediction_files_and_evaluation(kitti_root, kitti_cfg, tmp_path):
    dataset, loader, _ = build_dataloader(kitti_cfg, CLASSES, batch_size=2, dist=False, root_path=kitti_root,
                                          workers=0, training=False)
    batch = next(iter(loader))
    boxes = torch.tensor([[10.0, 1.0, -0.9, 4.0, 1.6, 1.5, 0.2]])
    preds = [{"pred_boxes": boxes, "pred_scores": torch.tensor([0.9]), "pred_labels": torch.tensor([1])},
             {"pred_boxes": torch.zeros(0, 7), "pred_scores": torch.zeros(0), "pred_labels": torch.zeros(0).long()}]
    annos = dataset.generate_prediction_dicts(batch, preds, CLASSES, output_path=tmp_path)
    assert annos[0]["name"].tolist() == ["Car"] and annos[0]["frame_id"] == "000001"
    assert annos[0]["bbox"].shape == (1, 4) and annos[1]["boxes_lidar"].shape == (0, 7)
    line = (tmp_path / "000001.txt").read_text().strip().split()
    assert len(line) == 16 and line[0] == "Car" and line[1:3] == ["-1", "-1"] and line[-1] == "0.9000"
    assert (tmp_path / "000003.txt").read_text() == ""
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temp file
    cam = box_utils.boxes3d_lidar_to_kitti_camera(boxes.numpy(), batch["calib"][0])
    np.testing.assert_allclose([float(v) for v in line[8:11]], cam[0, [4, 5, 3]], atol=1e-4)  # h w l
    kitti_eval = pytest.importorskip("pcdet_trail.datasets.kitti.kitti_object_eval_python.eval")
    result_str, result_dict = dataset.evaluation(_perfect_predictions(dataset, loader), CLASSES)
    assert "Car AP@0.70, 0.70, 0.70" in result_str
    # the ceiling: the labels themselves as detections (with few GT, KITTI's 40 recall points cap the AP)
    gt_annos = [info["annos"] for info in dataset.kitti_infos]
    label_dets = []
    for anno in gt_annos:
        keep = anno["name"] != "DontCare"
        label_dets.append({**{k: v[keep] for k, v in anno.items() if k != "gt_boxes_lidar"},
                           "score": np.linspace(0.99, 0.5, keep.sum())})
    _, ceiling = kitti_eval.get_official_eval_result(gt_annos, label_dets, CLASSES)
    for key in ("Car_3d/moderate_R40", "Car_bev/easy_R40", "Pedestrian_3d/moderate_R40"):
        assert result_dict[key] == pytest.approx(ceiling[key], abs=1e-6) and result_dict[key] > 0
    # a frame without predictions is scored as empty
    _, fewer = dataset.evaluation(_perfect_predictions(dataset, loader)[1:], CLASSES)
    assert fewer["Car_3d/hard_R40"] < result_dict["Car_3d/hard_R40"]


def test_evaluation_without_labels(kitti_root, kitti_cfg):
    kitti_cfg.DATA_SPLIT.test = "test"
    kitti_cfg.INFO_PATH.test = ["kitti_infos_test.pkl"]
    dataset = KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_root)
    assert len(dataset) == 2 and dataset.root_split_path.name == "testing"
    assert "gt_boxes" not in dataset[0]
    assert dataset.evaluation([], CLASSES) == (None, {})


def _moderate_cars(gt_annos):
    """Valid (non-ignored) Car GT of the devkit's moderate filter (height > 25 px, occlusion <= 1, truncation <= 0.3)."""
    return sum(int(((a["name"] == "Car") & (a["bbox"][:, 3] - a["bbox"][:, 1] > 25) & (a["occluded"] <= 1)
                    & (a["truncated"] <= 0.3)).sum()) for a in gt_annos)


def test_ground_truth_as_detections_scores_100_with_enough_cars(kitti_dense_root, kitti_cfg):
    """Dense simulated traffic, detections = the loaded LiDAR GT boxes through generate_prediction_dicts
    (LiDAR -> camera boxes, projected 2D boxes, alpha): with >= 41 valid GT the 40 recall points are all
    reached, so moderate AP is 100; a heading flipped by pi keeps 3D AP (boxes are symmetric) but drives AOS to 0."""
    kitti_cfg.INFO_PATH.test = ["kitti_infos_train.pkl", "kitti_infos_val.pkl"]
    dataset, loader, _ = build_dataloader(kitti_cfg, CLASSES, batch_size=4, dist=False, root_path=kitti_dense_root,
                                          workers=0, training=False)
    assert len(dataset) == 8
    assert _moderate_cars([info["annos"] for info in dataset.kitti_infos]) >= 41  # else the metric is capped
    det_annos = _perfect_predictions(dataset, loader)
    result_str, ap = dataset.evaluation(det_annos, CLASSES)
    for metric in ("3d", "bev", "image", "aos"):
        assert ap[f"Car_{metric}/moderate_R40"] > 99.9, (metric, ap[f"Car_{metric}/moderate_R40"])
    r11 = result_str.split("Car AP@0.70, 0.70, 0.70:\n")[1].splitlines()
    assert float(r11[2].split(":")[1].split(",")[1]) > 99.9  # "3d   AP:easy, moderate, hard" (R11)
    flipped = []
    for anno in det_annos:
        anno = dict(anno, rotation_y=anno["rotation_y"] + np.pi, alpha=anno["alpha"] + np.pi)
        flipped.append(anno)
    _, ap_flipped = dataset.evaluation(flipped, CLASSES)
    assert ap_flipped["Car_3d/moderate_R40"] > 99.9 and ap_flipped["Car_aos/moderate_R40"] < 0.1
