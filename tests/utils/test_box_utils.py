"""box_utils, calibration_kitti and object3d_kitti: conventions, round trips and errors."""
import numpy as np
import pytest
import torch

from pcdet_trail.utils import box_utils
from pcdet_trail.utils.calibration_kitti import Calibration, get_calib_from_file
from pcdet_trail.utils.object3d_kitti import Object3d, get_objects_from_label

# KITTI 000000-like calibration with a real (non-trivial) rotation
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])
R0 = np.array([[0.9999239, 0.00983776, -0.007445048], [-0.009869795, 0.9999421, -0.004278459],
               [0.007402527, 0.004351614, 0.9999631]])
V2C = np.array([[7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
                [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
                [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01]])


@pytest.fixture
def calib() -> Calibration:
    return Calibration({"P2": P2.astype(np.float32), "R0": R0.astype(np.float32), "Tr_velo2cam": V2C.astype(np.float32)})


def random_boxes(num: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centers = rng.uniform([5, -20, -2], [60, 20, 0], size=(num, 3))
    sizes = rng.uniform([0.5, 0.5, 1.4], [4.8, 2.0, 1.9], size=(num, 3))
    return np.concatenate([centers, sizes, rng.uniform(-np.pi, np.pi, (num, 1))], axis=1)


def test_corner_order_and_heading_convention():
    box = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, np.pi / 2]], dtype=np.float32)
    corners = box_utils.boxes_to_corners_3d(box)[0]
    # heading 90 deg: the box's +x (length) axis points along +y; corner 0 is (+l/2, +w/2, -h/2) in box frame
    np.testing.assert_allclose(corners[0], [1.0 - 1.0, 2.0 + 2.0, 2.5], atol=1e-5)
    np.testing.assert_allclose(corners[6], [1.0 + 1.0, 2.0 - 2.0, 3.5], atol=1e-5)
    assert (corners[:4, 2] < corners[4:, 2]).all()
    torch_corners = box_utils.boxes_to_corners_3d(torch.from_numpy(box))
    assert isinstance(torch_corners, torch.Tensor)
    np.testing.assert_allclose(torch_corners.numpy()[0], corners, atol=1e-6)


def test_camera_lidar_round_trip(calib):
    boxes = random_boxes(50)
    cam = box_utils.boxes3d_lidar_to_kitti_camera(boxes, calib)
    back = box_utils.boxes3d_kitti_camera_to_lidar(cam, calib)
    np.testing.assert_allclose(back, boxes, atol=1e-5)
    pts = boxes[:, :3]
    np.testing.assert_allclose(calib.rect_to_lidar(calib.lidar_to_rect(pts)), pts, atol=1e-5)
    # float32 input stays float32 and is exact to float32 rounding
    pts32 = pts.astype(np.float32)
    out32 = calib.rect_to_lidar(calib.lidar_to_rect(pts32))
    assert out32.dtype == np.float32
    np.testing.assert_allclose(out32, pts32, atol=2e-5)


def test_camera_box_fields(calib):
    box = np.array([[20.0, 1.0, -0.8, 4.0, 1.6, 1.5, 0.3]])
    cam = box_utils.boxes3d_lidar_to_kitti_camera(box, calib)[0]
    np.testing.assert_allclose(cam[3:6], [4.0, 1.5, 1.6])  # l, h, w
    np.testing.assert_allclose(cam[6], -0.3 - np.pi / 2)
    bottom = calib.lidar_to_rect(np.array([[20.0, 1.0, -0.8 - 0.75]]))[0]
    np.testing.assert_allclose(cam[0:3], bottom, atol=1e-6)


def test_kitti_camera_corners_match_lidar_corners(calib):
    boxes = random_boxes(10, seed=1)
    cam = box_utils.boxes3d_lidar_to_kitti_camera(boxes, calib)
    corners_cam = box_utils.boxes3d_to_corners3d_kitti_camera(cam)
    corners_lidar = box_utils.boxes_to_corners_3d(boxes.astype(np.float32))
    back = calib.rect_to_lidar(corners_cam.reshape(-1, 3)).reshape(-1, 8, 3)
    # same corner sets (the camera box's heading approximation is exact only for V2C axis permutations)
    dist = np.linalg.norm(back[:, :, None, :] - corners_lidar[:, None, :, :], axis=-1).min(axis=2)
    assert dist.max() < 0.05


def test_imageboxes_are_clipped(calib):
    boxes = np.array([[10.0, 0.0, -0.9, 4.0, 1.7, 1.5, 0.0], [8.0, 6.0, -0.9, 4.0, 1.7, 1.5, 0.0]])
    cam = box_utils.boxes3d_lidar_to_kitti_camera(boxes, calib)
    raw = box_utils.boxes3d_kitti_camera_to_imageboxes(cam, calib)
    clipped = box_utils.boxes3d_kitti_camera_to_imageboxes(cam, calib, image_shape=(375, 1242))
    assert raw[1, 0] < 0 and clipped[1, 0] == 0
    assert (clipped[:, [0, 2]] <= 1241).all() and (clipped[:, [1, 3]] <= 374).all()
    np.testing.assert_allclose(raw[0], clipped[0])


def test_enlarge_and_mask_outside_range():
    boxes = np.array([[1.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0], [80.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]], dtype=np.float32)
    large = box_utils.enlarge_box3d(boxes, extra_width=(0.2, 0.3, 0.4))
    assert isinstance(large, np.ndarray)
    np.testing.assert_allclose(large[:, 3:6], [[2.2, 2.3, 2.4]] * 2, atol=1e-6)
    mask = box_utils.mask_boxes_outside_range_numpy(boxes, np.array([0, -40, -3, 70.4, 40, 1]))
    assert mask.tolist() == [True, False]
    mask = box_utils.mask_boxes_outside_range_numpy(boxes, np.array([1.5, -40, -3, 70.4, 40, 1]),
                                                   use_center_to_filter=False, min_num_corners=2)
    assert mask.tolist() == [True, False]


def test_remove_points_in_boxes3d():
    points = np.array([[0.0, 0.0, 0.0, 1.0], [5.0, 5.0, 0.0, 2.0], [0.4, -0.4, 0.4, 3.0]], dtype=np.float32)
    boxes = np.array([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.3]], dtype=np.float32)
    kept = box_utils.remove_points_in_boxes3d(points, boxes)
    np.testing.assert_array_equal(kept[:, 3], [2.0])
    kept_t = box_utils.remove_points_in_boxes3d(torch.from_numpy(points), torch.from_numpy(boxes))
    np.testing.assert_array_equal(kept_t.numpy(), kept)


def test_aligned_bev_and_normal_iou():
    boxes = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0], [0.0, 0.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2]])
    bev = box_utils.boxes3d_lidar_to_aligned_bev_boxes(boxes)
    np.testing.assert_allclose(bev.numpy(), [[-2, -1, 2, 1], [-1, -2, 1, 2]], atol=1e-6)
    iou = box_utils.boxes3d_nearest_bev_iou(boxes, boxes)
    np.testing.assert_allclose(iou.numpy(), [[1.0, 4 / 12], [4 / 12, 1.0]], atol=1e-6)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        box_utils.boxes_iou_normal(boxes, boxes)


def test_calib_file_parsing_and_errors(tmp_path):
    lines = ["P0: " + " ".join(["0"] * 12), "P1: " + " ".join(["0"] * 12),
             "P2: " + " ".join(map(str, P2.reshape(-1))), "P3: " + " ".join(map(str, P2.reshape(-1))),
             "R0_rect: " + " ".join(map(str, R0.reshape(-1))), "Tr_velo_to_cam: " + " ".join(map(str, V2C.reshape(-1))),
             "Tr_imu_to_velo: " + " ".join(["0"] * 12)]
    good = tmp_path / "000000.txt"
    good.write_text("\n".join(lines) + "\n")
    calib = get_calib_from_file(good)
    np.testing.assert_allclose(calib["Tr_velo2cam"], V2C.astype(np.float32))
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        Calibration(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("\n".join(lines[:4]) + "\n")
    with pytest.raises(ValueError, match="bad.txt.*R0_rect"):
        Calibration(bad)


def test_projection_consistency(calib):
    pts = random_boxes(20)[:, :3]
    img1, depth1 = calib.rect_to_img(calib.lidar_to_rect(pts))
    img2, depth2 = calib.lidar_to_img(pts)
    np.testing.assert_allclose(img1, img2, atol=1e-6)
    np.testing.assert_allclose(depth1, depth2, atol=1e-9)
    back = calib.img_to_rect(img1[:, 0], img1[:, 1], depth1)
    np.testing.assert_allclose(back, calib.lidar_to_rect(pts), atol=1e-4)


def test_object3d_levels_and_errors(tmp_path):
    # the 2D height is y2 - y1 + 1: 27.8 px -> at best moderate
    moderate = Object3d("Car 0.00 0 -1.58 587.0 173.3 614.1 200.1 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59")
    assert moderate.level == 1 and moderate.score == -1.0 and moderate.cls_id == 1
    hard = Object3d("Car 0.40 2 -1.58 587.0 173.3 614.1 200.1 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59 0.9")
    assert hard.level == 2 and hard.score == pytest.approx(0.9)
    assert Object3d("Car 0.00 0 -1.58 587.0 173.3 614.1 190.1 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59").level == -1
    assert Object3d("Pedestrian 0.00 0 0.2 10 10 40 60 1.7 0.6 0.8 1 1.6 10 0.1").level == 0
    label = tmp_path / "000001.txt"
    label.write_text("Car 0.00 0 -1.58 587.0 173.3 614.1 200.1 1.65 1.67 3.64 -0.65 1.71 46.70\n")
    with pytest.raises(ValueError, match=r"000001.txt:1: .*14 fields, expected 15"):
        get_objects_from_label(label)
    label.write_text("Truck 0 0 0 0 0 10 10 1 1 1 0 0 10 0\nBus 0 0 0 0 0 10 10 1 1 1 0 0 10 0\n")
    with pytest.raises(ValueError, match=r"000001.txt:2: unknown KITTI class 'Bus'"):
        get_objects_from_label(label)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU; the CPU path it mirrors is tested")
def test_torch_box_ops_on_cuda_match_cpu():
    boxes = torch.from_numpy(random_boxes(30, seed=5).astype(np.float32))
    cuda = boxes.cuda()
    for fn in (box_utils.boxes_to_corners_3d, box_utils.boxes3d_lidar_to_aligned_bev_boxes,
               lambda b: box_utils.enlarge_box3d(b, (0.1, 0.2, 0.3)),
               lambda b: box_utils.boxes3d_nearest_bev_iou(b, b)):
        out = fn(cuda)
        assert out.device.type == "cuda"
        np.testing.assert_allclose(out.cpu().numpy(), fn(boxes).numpy(), atol=1e-5)
    points = torch.rand(500, 4, device="cuda") * 40
    kept = box_utils.remove_points_in_boxes3d(points, cuda)
    assert kept.device.type == "cuda"
    np.testing.assert_array_equal(kept.cpu().numpy(), box_utils.remove_points_in_boxes3d(points.cpu(), boxes).numpy())
