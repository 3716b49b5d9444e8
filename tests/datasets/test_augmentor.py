"""Augmentations move points and boxes together; GT sampling; DISABLE_AUG_LIST."""
import copy
from functools import partial

import numpy as np
import pytest
from easydict import EasyDict

from pcdet_trail.datasets import KittiDataset
from pcdet_trail.datasets.augmentor import augmentor_utils
from pcdet_trail.datasets.augmentor.data_augmentor import DataAugmentor
from pcdet_trail.datasets.augmentor.database_sampler import DataBaseSampler
from pcdet_trail.ops.iou3d_nms.iou3d_nms_utils import boxes_bev_iou_cpu
from pcdet_trail.ops.roiaware_pool3d.roiaware_pool3d_utils import points_in_boxes_cpu

CLASSES = ["Car", "Pedestrian", "Cyclist"]


def scene_with_points_in_boxes(seed: int = 0, speed: bool = False):
    rng = np.random.default_rng(seed)
    boxes = np.array([[10.0, 3.0, -0.8, 4.0, 1.8, 1.5, 0.4], [20.0, -5.0, -0.9, 0.8, 0.6, 1.7, -1.2],
                      [30.0, 8.0, -0.7, 1.8, 0.6, 1.7, 2.5]], dtype=np.float32)
    if speed:
        boxes = np.concatenate([boxes, rng.normal(size=(3, 2)).astype(np.float32)], axis=1)
    local = rng.uniform(-0.45, 0.45, size=(300, 3))
    owner = np.repeat(np.arange(3), 100)
    sizes, yaw = boxes[owner, 3:6], boxes[owner, 6]
    xy = local[:, :2] * sizes[:, :2]
    pts = np.stack([xy[:, 0] * np.cos(yaw) - xy[:, 1] * np.sin(yaw), xy[:, 0] * np.sin(yaw) + xy[:, 1] * np.cos(yaw),
                    local[:, 2] * sizes[:, 2]], axis=1) + boxes[owner, 0:3]
    background = rng.uniform([0, -40, -2], [70, 40, 1], size=(500, 3))
    points = np.concatenate([pts, background], axis=0)
    points = np.concatenate([points, rng.uniform(0, 1, (len(points), 1))], axis=1).astype(np.float32)
    return boxes, points


def inside_mask(points, boxes):
    return points_in_boxes_cpu(np.ascontiguousarray(points[:, :3]), np.ascontiguousarray(boxes[:, :7]))


@pytest.mark.parametrize("name", ["flip_x", "flip_y", "rotation", "scaling", "translation"])
def test_global_augmentations_move_points_and_boxes_together(name):
    boxes, points = scene_with_points_in_boxes(speed=True)
    before = inside_mask(points, boxes)
    np.random.seed(4)
    b, p = boxes.copy(), points.copy()
    if name == "flip_x":
        b, p = augmentor_utils.random_flip_along_x(b, p, enable=True)
        np.testing.assert_allclose(b[:, [1, 6, 8]], -boxes[:, [1, 6, 8]])
    elif name == "flip_y":
        b, p = augmentor_utils.random_flip_along_y(b, p, enable=True)
        np.testing.assert_allclose(b[:, [0, 7]], -boxes[:, [0, 7]])
        np.testing.assert_allclose(b[:, 6], -(boxes[:, 6] + np.pi), rtol=1e-6)
    elif name == "rotation":
        b, p, angle = augmentor_utils.global_rotation(b, p, rot_range=[-0.78, 0.78], return_rot=True)
        np.testing.assert_allclose(b[:, 6], boxes[:, 6] + angle, rtol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(b[:, 7:9], axis=1), np.linalg.norm(boxes[:, 7:9], axis=1),
                                   rtol=1e-5)
    elif name == "scaling":
        b, p, scale = augmentor_utils.global_scaling(b, p, [0.95, 1.05], return_scale=True)
        np.testing.assert_allclose(b[:, 3:6], boxes[:, 3:6] * scale, rtol=1e-6)
    else:
        b, p, shift = augmentor_utils.global_translation(b, p, [0.5, 0.5, 0.2], return_translate=True)
        np.testing.assert_allclose(b[:, :3], boxes[:, :3] + shift, rtol=1e-6)
    np.testing.assert_array_equal(inside_mask(p, b), before)
    np.testing.assert_array_equal(p[:, 3], points[:, 3])  # features untouched


def test_points_dropout():
    _, points = scene_with_points_in_boxes()
    points = np.repeat(points, 20, axis=0)
    np.random.seed(0)
    kept = augmentor_utils.random_points_dropout(points, 0.3)
    assert abs(len(kept) / len(points) - 0.7) < 0.02
    assert augmentor_utils.random_points_dropout(points, 0.0) is points
    with pytest.raises(ValueError, match="DROP_RATIO"):
        augmentor_utils.random_points_dropout(points, 1.0)


def test_augmentor_queue_and_disable_list(kitti_root, kitti_cfg):
    aug_cfg = kitti_cfg.DATA_AUGMENTOR
    aug_cfg.AUG_CONFIG_LIST.append(EasyDict({"NAME": "random_points_dropout", "DROP_RATIO": 0.1}))
    augmentor = DataAugmentor(kitti_root, aug_cfg, CLASSES)
    names = [a.func.__name__ if isinstance(a, partial) else type(a).__name__ for a in augmentor.data_augmentor_queue]
    assert names == ["DataBaseSampler", "random_world_flip", "random_world_rotation", "random_world_scaling",
                     "random_points_dropout"]
    aug_cfg.DISABLE_AUG_LIST = ["gt_sampling", "random_world_rotation"]
    augmentor.disable_augmentation(aug_cfg)
    assert len(augmentor.data_augmentor_queue) == 3 and not augmentor.database_samplers()
    bad = copy.deepcopy(aug_cfg)
    bad.AUG_CONFIG_LIST.append(EasyDict({"NAME": "random_world_shear"}))
    with pytest.raises(ValueError, match="random_world_shear"):
        DataAugmentor(kitti_root, bad, CLASSES)
    flip = copy.deepcopy(aug_cfg)
    flip.AUG_CONFIG_LIST[1].ALONG_AXIS_LIST = ["z"]
    flip.DISABLE_AUG_LIST = []
    with pytest.raises(ValueError, match="ALONG_AXIS_LIST"):
        DataAugmentor(kitti_root, flip, CLASSES)


def test_augmentor_forward_keeps_points_in_boxes_and_records_the_transform(kitti_root, kitti_cfg):
    kitti_cfg.DATA_AUGMENTOR.DISABLE_AUG_LIST = ["gt_sampling"]
    dataset = KittiDataset(kitti_cfg, CLASSES, training=True, root_path=kitti_root)
    boxes, points = scene_with_points_in_boxes()
    names = np.array(["Car", "Pedestrian", "Van"])
    np.random.seed(7)
    out = dataset.data_augmentor.forward({"points": points.copy(), "gt_boxes": boxes.copy(), "gt_names": names,
                                          "gt_boxes_mask": np.array([True, True, False])})
    assert out["gt_names"].tolist() == ["Car", "Pedestrian"]
    assert (np.abs(out["gt_boxes"][:, 6]) <= np.pi + 1e-6).all()
    np.testing.assert_array_equal(inside_mask(out["points"], out["gt_boxes"]), inside_mask(points, boxes)[:2])
    matrix = dataset.set_lidar_aug_matrix(out)["lidar_aug_matrix"]
    recovered = points[:, :3] @ matrix[:3, :3].T + matrix[:3, 3]
    np.testing.assert_allclose(recovered, out["points"][:, :3], atol=1e-4)


def sampler_cfg(kitti_cfg, **overrides):
    cfg = copy.deepcopy(kitti_cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST[0])
    cfg.update(overrides)
    return cfg


def frame_input(dataset, index):
    info = copy.deepcopy(dataset.kitti_infos[index])
    sample_idx = info["point_cloud"]["lidar_idx"]
    calib = dataset.get_calib(sample_idx)
    annos = dataset._load_annos(info["annos"], calib, sample_idx, ["points"])
    return {"points": dataset.get_lidar(sample_idx), "calib": calib, "frame_id": sample_idx, **annos,
            "gt_boxes_mask": np.array([n in CLASSES for n in annos["gt_names"]])}


def test_gt_sampling_adds_collision_free_objects_on_the_road(kitti_root, kitti_cfg):
    dataset = KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_root)
    sampler = DataBaseSampler(kitti_root, sampler_cfg(kitti_cfg, SAMPLE_GROUPS=["Car:15", "Pedestrian:8"]), CLASSES)
    for infos in sampler.db_infos.values():
        assert all(info["num_points_in_gt"] >= 5 and info["difficulty"] != -1 for info in infos)
    np.random.seed(2)
    data = frame_input(dataset, 0)
    num_before = len(data["gt_boxes"])
    road_plane = data["road_plane"]
    out = sampler(copy.deepcopy(data))
    boxes = out["gt_boxes"]
    assert len(boxes) > num_before and "gt_boxes_mask" not in out
    assert (out["gt_names"] == "Car").sum() <= 15
    iou = np.asarray(boxes_bev_iou_cpu(boxes.astype(np.float32), boxes.astype(np.float32)))
    np.fill_diagonal(iou, 0)
    assert iou.max() == 0
    sampled = boxes[num_before:]
    # bottoms on the road plane (rect camera frame: a x + b y + c z + d = 0)
    bottom = sampled[:, :3].copy()
    bottom[:, 2] -= sampled[:, 5] / 2
    cam = data["calib"].lidar_to_rect(bottom)
    np.testing.assert_allclose(cam @ road_plane[:3] + road_plane[3], 0, atol=1e-3)
    counts = inside_mask(out["points"], sampled).sum(axis=1)
    db_points = [info["num_points_in_gt"] for info in _sampled_infos(sampler, out, num_before)]
    np.testing.assert_array_equal(counts, db_points)  # old points inside the pasted boxes are gone


def _sampled_infos(sampler, out, num_before):
    """Match pasted boxes to their db infos by name and size."""
    infos = []
    for name, box in zip(out["gt_names"][num_before:], out["gt_boxes"][num_before:]):
        cands = [i for i in sampler.db_infos[name] if np.allclose(i["box3d_lidar"][3:7], box[3:7], atol=1e-5)]
        infos.append(cands[0])
    return infos


def test_gt_sampling_errors(kitti_root, kitti_cfg, tmp_path):
    with pytest.raises(FileNotFoundError, match="missing_dbinfos.pkl"):
        DataBaseSampler(kitti_root, sampler_cfg(kitti_cfg, DB_INFO_PATH=["missing_dbinfos.pkl"]), CLASSES)
    with pytest.raises(ValueError, match="SAMPLE_GROUPS"):
        DataBaseSampler(kitti_root, sampler_cfg(kitti_cfg, SAMPLE_GROUPS=["Car-15"]), CLASSES)
    with pytest.raises(ValueError, match="FAKELIDAR"):
        DataBaseSampler(kitti_root, sampler_cfg(kitti_cfg, DATABASE_WITH_FAKELIDAR=True), CLASSES)
    dataset = KittiDataset(kitti_cfg, CLASSES, training=False, root_path=kitti_root)
    sampler = DataBaseSampler(kitti_root, sampler_cfg(kitti_cfg), CLASSES)
    data = frame_input(dataset, 0)
    data.pop("road_plane")
    np.random.seed(2)
    with pytest.raises(ValueError, match="USE_ROAD_PLANE"):
        sampler(data)
