"""The LiDAR simulator: determinism, label/point consistency, KITTI and Waymo layouts, CLI."""
import filecmp
import pickle
from pathlib import Path

import numpy as np
import pytest

from pcdet_trail.datasets.kitti import kitti_utils
from pcdet_trail.datasets.synthetic import __main__ as sim_cli
from pcdet_trail.datasets.synthetic import kitti_writer, raycast, sensor, waymo_writer
from pcdet_trail.datasets.synthetic import scene as scene_lib
from pcdet_trail.ops.roiaware_pool3d.roiaware_pool3d_utils import points_in_boxes_cpu
from pcdet_trail.utils import box_utils, object3d_kitti


def _quiet(*_args):
    return None


def _all_files(root: Path):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _same_tree(a: Path, b: Path) -> bool:
    files = _all_files(a)
    return files == _all_files(b) and all(filecmp.cmp(a / f, b / f, shallow=False) for f in files)


def test_same_seed_same_bytes(tmp_path):
    lidar = sensor.hdl64e(num_azimuth=256)
    for name in ("a", "b"):
        kitti_writer.write_dataset(tmp_path / name, 2, 1, seed=11, lidar=lidar, log=_quiet)
    assert _same_tree(tmp_path / "a", tmp_path / "b")
    kitti_writer.write_dataset(tmp_path / "c", 2, 1, seed=12, lidar=lidar, log=_quiet)
    assert not filecmp.cmp(tmp_path / "a/training/velodyne/000000.bin", tmp_path / "c/training/velodyne/000000.bin",
                           shallow=False)
    wlidar = sensor.waymo_top(num_azimuth=256)
    for name in ("wa", "wb"):
        waymo_writer.write_dataset(tmp_path / name, 2, seed=4, frames_per_sequence=2, lidar=wlidar, log=_quiet)
    assert _same_tree(tmp_path / "wa", tmp_path / "wb")


def test_object_points_lie_in_their_boxes():
    lidar = sensor.hdl64e()
    for seed in range(2):
        scene, scan = kitti_writer.simulate_frame(np.random.default_rng([seed, 0, 0]), lidar)
        assert len(scene.objects) > 3
        boxes = np.stack([obj.box for obj in scene.objects]).astype(np.float32)
        enlarged = box_utils.enlarge_box3d(boxes, extra_width=(0.2, 0.2, 0.2))  # range noise <= 3 sigma = 6 cm
        mask = points_in_boxes_cpu(scan.points.astype(np.float32), enlarged)  # (K, N)
        for k in range(len(scene.objects)):
            own = scan.entity == k
            assert mask[k][own].all(), f"object {k} ({scene.objects[k].name}) has points outside its box"
        assert (scan.entity >= 0).sum() > 500  # objects and statics are hit
        assert scan.potential[:len(scene.objects)].min() >= 0


def test_written_labels_match_the_simulated_geometry(tmp_path):
    lidar = sensor.hdl64e()
    rng_seed = [21, 0, 0]
    scene, _ = kitti_writer.simulate_frame(np.random.default_rng(rng_seed), lidar)
    kitti_writer.write_frame(tmp_path, "training", "000000", np.random.default_rng(rng_seed), lidar, with_labels=True)
    objects = object3d_kitti.get_objects_from_label(tmp_path / "training/label_2/000000.txt")
    names = [o.cls_type for o in objects]
    assert "DontCare" not in names or names.index("DontCare") == sum(n != "DontCare" for n in names)
    calib = kitti_writer.calibration()
    labelled = [o for o in objects if o.cls_type != "DontCare"]
    assert len(labelled) > 0
    cam = np.array([[*o.loc, o.l, o.h, o.w, o.ry] for o in labelled], dtype=np.float32)
    lidar_boxes = box_utils.boxes3d_kitti_camera_to_lidar(cam, calib)
    truth = np.stack([obj.box for obj in scene.objects])
    for box, obj in zip(lidar_boxes, labelled):
        dist = np.abs(truth[:, :6] - box[:6]).max(axis=1)
        k = int(np.argmin(dist))
        assert dist[k] < 1e-4 and scene.objects[k].name == obj.cls_type
        assert abs(np.sin(truth[k, 6] - box[6])) < 1e-4
        assert 0.0 <= obj.truncation <= 1.0 and obj.occlusion in (0, 1, 2)
        x1, y1, x2, y2 = obj.box2d
        assert 0 <= x1 < x2 <= 1241 and 0 <= y1 < y2 <= 374


def test_kitti_layout_is_complete(kitti_root):
    for split_dir, subdirs in (("training", ("velodyne", "label_2", "calib", "image_2", "planes")),
                               ("testing", ("velodyne", "calib", "image_2"))):
        for sub in subdirs:
            assert any((kitti_root / split_dir / sub).iterdir()), f"{split_dir}/{sub} is empty"
    assert not (kitti_root / "testing" / "label_2").exists()
    ids = {name: (kitti_root / "ImageSets" / f"{name}.txt").read_text().split() for name in ("train", "val", "test")}
    assert ids["train"] == ["000000", "000002", "000004"] and ids["val"] == ["000001", "000003", "000005"]
    assert ids["test"] == ["000000", "000001"]
    assert kitti_utils.read_png_shape(kitti_root / "training/image_2/000000.png").tolist() == [375, 1242]
    plane = kitti_utils.read_road_plane(kitti_root / "training/planes/000000.txt")
    assert plane[1] < -0.99 and 1.5 < plane[3] < 1.8  # normal up, camera ~1.65 m above the road


def test_png_decodes_with_pillow(kitti_root):
    image_module = pytest.importorskip("PIL.Image")
    image = np.asarray(image_module.open(kitti_root / "training/image_2/000001.png"))
    assert image.shape == (375, 1242, 3) and image.dtype == np.uint8 and image.std() > 10


def test_kitti_clouds_look_like_hdl64e(kitti_root):
    calib = kitti_writer.calibration()
    points = kitti_utils.read_points_bin(kitti_root / "training/velodyne/000002.bin")
    assert 90_000 < points.shape[0] < 135_000
    fov = kitti_utils.get_fov_flag_lidar(points, np.array(kitti_writer.IMAGE_SHAPE), calib)
    assert 12_000 < fov.sum() < 30_000
    assert points[:, 3].min() >= 0 and points[:, 3].max() <= 1 and points[:, 3].std() > 0.02
    elevation = np.degrees(np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1)))
    assert elevation.max() < 2.5 and elevation.min() > -25.5
    ground = np.abs(points[:, 2] + 1.73) < 0.3
    assert 0.3 < ground.mean() < 0.8


def test_waymo_layout_and_infos(waymo_root):
    train = (waymo_root / "ImageSets/train.txt").read_text().split()
    val = (waymo_root / "ImageSets/val.txt").read_text().split()
    assert len(train) == 2 and len(val) == 1 and all(n.endswith("_with_camera_labels.tfrecord") for n in train + val)
    seq = train[0][: -len(".tfrecord")]
    seq_dir = waymo_root / waymo_writer.PROCESSED_DATA_TAG / seq
    infos = pickle.loads((seq_dir / f"{seq}.pkl").read_bytes())
    assert [info["point_cloud"]["sample_idx"] for info in infos] == [0, 1, 2]
    info = infos[1]
    assert info["frame_id"] == f"{seq}_001" and info["point_cloud"]["lidar_sequence"] == seq
    assert info["pose"].shape == (4, 4) and info["pose"][0, 3] > 0  # the ego drives forward
    annos = info["annos"]
    assert set(annos["name"]) <= {"Vehicle", "Pedestrian", "Cyclist"}
    assert annos["gt_boxes_lidar"].shape == (len(annos["name"]), 9)
    assert set(np.unique(annos["difficulty"])) <= {0, 2}
    points = np.load(seq_dir / "0001.npy")
    assert points.dtype == np.float32 and points.shape[1] == 6 and (points[:, 5] == -1).all()
    assert points[:, 4].min() >= 0 and np.abs(np.arctan2(points[:, 1], points[:, 0])).max() > 3.0  # 360 deg
    boxes = annos["gt_boxes_lidar"][:, :7].astype(np.float32)
    in_box = points_in_boxes_cpu(points[:, :3], box_utils.enlarge_box3d(boxes, (0.1, 0.1, 0.1))).sum(axis=1)
    assert (in_box >= annos["num_points_in_gt"]).all() and annos["num_points_in_gt"].max() > 50
    np.testing.assert_allclose(annos["speed_global"], annos["gt_boxes_lidar"][:, 7:9])
    moving = np.linalg.norm(annos["speed_global"], axis=1) > 1.0
    nxt = infos[2]["annos"]
    ids = list(nxt["obj_ids"])
    for k in np.nonzero(moving)[0][:5]:
        if annos["obj_ids"][k] in ids:
            j = ids.index(annos["obj_ids"][k])
            shift = nxt["gt_boxes_lidar"][j, :2] - annos["gt_boxes_lidar"][k, :2]
            ego_shift = infos[2]["pose"][0, 3] - info["pose"][0, 3]
            np.testing.assert_allclose(shift + [ego_shift, 0], annos["speed_global"][k] * 0.1, atol=1e-4)


def test_raycast_primitives_analytically():
    origin = np.zeros(3)
    dirs = raycast.ray_directions(np.array([0.0]), np.array([0.0, np.pi / 2]))  # +x and +y
    box = raycast.Primitive("box", np.array([10.0, 0.0, 0.0]), np.array([2.0, 2.0, 2.0]), 0.0, 0.5)
    t, cos = raycast.box_hit(dirs, origin, box)
    np.testing.assert_allclose(t[0], [9.0, np.inf])
    np.testing.assert_allclose(cos[0, 0], 1.0)
    cyl = raycast.Primitive("cyl", np.array([0.0, 5.0, 0.0]), np.array([0.5, -1.0, 1.0]), 0.0, 0.5)
    t, _ = raycast.cylinder_hit(dirs, origin, cyl)
    np.testing.assert_allclose(t[0], [np.inf, 4.5])
    down = raycast.ray_directions(np.array([-np.pi / 4]), np.array([0.0]))
    t, _ = raycast.ground_hit(down, origin, np.array([0.0, 0.0, 1.0]), 1.73)
    np.testing.assert_allclose(t[0, 0], 1.73 * np.sqrt(2))
    hits = raycast.cast(dirs, 0.0, np.pi / 2, origin, (np.array([0.0, 0.0, 1.0]), 1.73, 0.1), [[box], [cyl]], 100.0)
    assert hits.entity[0].tolist() == [0, 1] and hits.potential.tolist() == [1, 1]


def test_scene_objects_do_not_overlap():
    scene = scene_lib.street_scene(np.random.default_rng(3), -1.73, 0.008, (-60.0, 100.0))
    boxes = np.stack([obj.box for obj in scene.objects])
    from pcdet_trail.ops.iou3d_nms.iou3d_nms_utils import boxes_bev_iou_cpu

    iou = np.asarray(boxes_bev_iou_cpu(boxes.astype(np.float32), boxes.astype(np.float32)))
    np.fill_diagonal(iou, 0.0)
    assert iou.max() == 0.0
    for obj in scene.objects:
        l_range, w_range, h_range = scene_lib.CLASS_SIZES[obj.name]
        assert l_range[0] <= obj.box[3] <= l_range[1] and h_range[0] <= obj.box[5] <= h_range[1]
        assert abs(obj.box[2] - obj.box[5] / 2 - scene.ground_z(obj.box[0], obj.box[1])) < 1e-9


def test_cli_writes_and_creates_infos(tmp_path, capsys):
    out = tmp_path / "kitti"
    sim_cli.main(["--out", str(out), "--format", "kitti", "--frames", "2", "--test_frames", "1",
                  "--azimuth_steps", "512", "--create_infos"])
    for name in ("kitti_infos_train.pkl", "kitti_infos_val.pkl", "kitti_infos_test.pkl", "kitti_dbinfos_train.pkl"):
        assert (out / name).is_file()
    with pytest.raises(SystemExit):
        sim_cli.main(["--out", str(out), "--frames", "0"])
    assert "--frames" in capsys.readouterr().err


def _labelled_cars(seed: int, car_density: float, lidar) -> int:
    scene, scan = kitti_writer.simulate_frame(np.random.default_rng([seed, 0, 0]), lidar, car_density)
    labels = kitti_writer.make_labels(scene, scan, kitti_writer.calibration())
    return sum(label.name == "Car" and label.box_cam is not None for label in labels)


def test_car_density_packs_more_cars():
    lidar = sensor.hdl64e(num_azimuth=1024)
    default = [_labelled_cars(seed, 1.0, lidar) for seed in range(3)]
    dense = [_labelled_cars(seed, 3.0, lidar) for seed in range(3)]
    assert np.mean(dense) >= 10 and np.mean(dense) > 1.5 * np.mean(default)
    with pytest.raises(ValueError, match="car_density"):
        scene_lib.street_scene(np.random.default_rng(0), -1.73, 0.0, (-10.0, 10.0), car_density=0.0)


def test_cli_waymo_end_to_end(tmp_path, capsys):
    out = tmp_path / "waymo"
    sim_cli.main(["--out", str(out), "--format", "waymo", "--frames", "3", "--frames_per_sequence", "1",
                  "--azimuth_steps", "256", "--create_infos"])
    tag = waymo_writer.PROCESSED_DATA_TAG
    for name in (f"{tag}_infos_train.pkl", f"{tag}_infos_val.pkl", f"{tag}_waymo_dbinfos_train_sampled_1.pkl",
                 f"{tag}_gt_database_train_sampled_1_global.npy"):
        assert (out / name).is_file(), name
    assert len(pickle.loads((out / f"{tag}_infos_val.pkl").read_bytes())) == 1  # 3 sequences: 2 train, 1 val
    sim_cli.main(["--out", str(tmp_path / "one"), "--format", "waymo", "--frames", "2", "--azimuth_steps", "128"])
    assert "ImageSets/val.txt is empty" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        sim_cli.main(["--out", str(out), "--car_density", "0"])
    assert "--car_density" in capsys.readouterr().err


def test_intensity_follows_incidence_and_material():
    """Same road material: steep returns near the sensor are brighter than grazing far ones, and elongation
    grows at grazing incidence; car glass (cabin, reflectivity 0.08) is darker than car paint on average."""
    lidar = sensor.hdl64e(num_azimuth=1024)
    scene, scan = kitti_writer.simulate_frame(np.random.default_rng([4, 0, 0]), lidar)
    ground = scan.entity == raycast.GROUND_ENTITY
    dist = np.linalg.norm(scan.points[:, :2], axis=1)
    near, far = ground & (dist < 8), ground & (dist > 30)
    assert near.sum() > 1000 and far.sum() > 300
    assert scan.intensity[near].mean() > 1.5 * scan.intensity[far].mean()
    assert scan.elongation[far].mean() > scan.elongation[near].mean()
    cars = [k for k, obj in enumerate(scene.objects) if obj.name == "Car" and obj.reflectivity > 0.3]
    compared = 0
    for k in cars:
        pts = scan.entity == k
        z_bottom = scene.objects[k].box[2] - scene.objects[k].box[5] / 2
        cabin = pts & (scan.points[:, 2] > z_bottom + 0.62 * scene.objects[k].box[5])
        body = pts & (scan.points[:, 2] < z_bottom + 0.55 * scene.objects[k].box[5])
        if cabin.sum() > 5 and body.sum() > 5:
            assert scan.intensity[cabin].mean() < scan.intensity[body].mean()
            compared += 1
    assert compared >= 2
