"""Raw Waymo reading: CRC-32C and TFRecord framing, range-image geometry, and the per-frame info fields."""
import zlib

import numpy as np
import pytest

pytest.importorskip("google.protobuf", reason="the raw Waymo converter needs protobuf (pip install protobuf)")

from pcdet_trail.datasets.waymo.raw import crc32c, frame_info, protos, range_image, tfrecord  # noqa: E402
from pcdet_trail.utils.errors import DatasetError  # noqa: E402

# TensorFlow's tf.io.TFRecordWriter output for the records b"hello waymo" and b""
TF_RECORDS = bytes.fromhex("0b000000000000008615f50468656c6c6f207761796d6f5b320c56"
                           "000000000000000029039807d8ea82a2")


@pytest.mark.parametrize("fn", [crc32c.crc32c, crc32c.numpy_crc32c], ids=["crc32c", "numpy"])
def test_crc32c_known_vectors(fn):
    assert fn(b"123456789") == 0xE3069283
    assert fn(b"") == 0
    # RFC 3720 (iSCSI) appendix B.4
    assert fn(bytes(32)) == 0x8A9136AA
    assert fn(b"\xff" * 32) == 0x62A8AB43
    assert fn(bytes(range(32))) == 0x46DD794E
    assert fn(bytes(range(31, -1, -1))) == 0x113FDB5C


@pytest.mark.parametrize("size", [4096, 4097, 65537, 1_000_003])
def test_crc32c_lanes_equal_the_byte_loop(size):
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    assert crc32c.numpy_crc32c(data) == crc32c._raw_loop(data, 0xFFFFFFFF) ^ 0xFFFFFFFF


def test_google_crc32c_backend_equals_the_numpy_path():
    """The C library (the `[fast]` extra, installed by scripts/setup_env.sh) is the backend when present, and gives
    the numpy path's values, on short and multi-megabyte inputs."""
    pytest.importorskip("google_crc32c", reason="google-crc32c is not installed (scripts/setup_env.sh installs it)")
    assert crc32c.BACKEND == "google-crc32c"
    for size in (0, 1, 4095, 70_001, 3_000_017):
        data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
        assert crc32c.crc32c(data) == crc32c.numpy_crc32c(data), size


def test_tfrecord_framing_equals_tensorflow(tmp_path):
    assert tfrecord.encode_records([b"hello waymo", b""]) == TF_RECORDS
    path = tmp_path / "tf.tfrecord"
    path.write_bytes(TF_RECORDS)
    assert list(tfrecord.read_records(path)) == [(0, b"hello waymo"), (1, b"")]
    assert tfrecord.count_records(path) == 2


def _bad_file(tmp_path, data: bytes):
    path = tmp_path / "seg.tfrecord"
    path.write_bytes(data)
    with pytest.raises(DatasetError) as err:
        list(tfrecord.read_records(path))
    message = str(err.value)
    assert "\n" not in message and str(path) in message
    return message


def test_tfrecord_errors_name_file_and_record(tmp_path):
    good = tfrecord.encode_records([b"a" * 100, b"b" * 5000, b"c" * 10])
    second = len(tfrecord.encode_record(b"a" * 100))
    flipped = bytearray(good)
    flipped[second + 12 + 2500] ^= 0x01  # a payload byte of record 1
    message = _bad_file(tmp_path, bytes(flipped))
    assert "record 1:" in message and "payload CRC mismatch" in message
    flipped = bytearray(good)
    flipped[second + 3] ^= 0x10  # the length field of record 1
    assert "record 1: length CRC mismatch" in _bad_file(tmp_path, bytes(flipped))
    assert "record 1: file ends inside the payload" in _bad_file(tmp_path, good[:second + 100])
    assert "record 2: file ends inside the record header" in _bad_file(tmp_path, good[:-len(b"c" * 10) - 16 + 5])
    assert "record 0: file ends inside the payload checksum" in _bad_file(tmp_path, good[:second - 2])


def _calibration(name: int, inclinations=(), low: float = 0.0, high: float = 0.0, yaw: float = 0.0):
    frame = protos.Frame()
    calib = frame.context.laser_calibrations.add(name=name, beam_inclination_min=low, beam_inclination_max=high)
    calib.beam_inclinations.extend(inclinations)
    extrinsic = np.eye(4)
    extrinsic[0:2, 0:2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    extrinsic[0:3, 3] = (1.0, -2.0, 0.5)
    calib.extrinsic.transform.extend(extrinsic.ravel().tolist())
    return frame, calib


def _matrix(array: np.ndarray) -> bytes:
    matrix = protos.MatrixFloat()
    matrix.data.extend(array.ravel().tolist())
    matrix.shape.dims.extend(array.shape)
    return zlib.compress(matrix.SerializeToString())


def test_row_inclinations_are_reversed_and_uniform_when_absent():
    _, calib = _calibration(1, inclinations=(-0.3, -0.1, 0.05))
    np.testing.assert_array_equal(range_image.row_inclinations(calib, 3), np.float32([0.05, -0.1, -0.3]))
    _, calib = _calibration(2, low=-1.0, high=0.5)
    expected = -1.0 + (np.arange(3) + 0.5) / 3 * 1.5  # pixel centres, bottom row last
    np.testing.assert_allclose(range_image.row_inclinations(calib, 3), expected[::-1], rtol=1e-6)


def test_single_pixels_land_where_waymo_conventions_put_them():
    """Hand-computed points: column w of W looks at ((W - w - 0.5) / W * 2 - 1) pi in the vehicle frame, row 0 is
    the highest beam, then the extrinsic; for TOP, the pixel pose then the inverse frame pose."""
    frame, calib = _calibration(1, inclinations=(-0.1, 0.2), yaw=0.3)
    frame.pose.transform.extend(np.eye(4).ravel().tolist())
    image = np.full((2, 4, 4), -1.0, dtype=np.float32)
    image[0, 1] = (10.0, 0.5, 0.1, -1.0)  # top row, azimuth pi / 4 in the vehicle frame
    image[1, 3] = (4.0, 1.5, 0.2, 1.0)  # bottom row, azimuth -3 pi / 4
    pose = np.zeros((2, 4, 6), dtype=np.float32)
    pose[:, :, 3:6] = (100.0, 200.0, 3.0)  # the vehicle 100, 200, 3 m away in the global frame at pixel time
    frame.pose.transform[:] = np.array([[1, 0, 0, 99.0], [0, 1, 0, 200.0], [0, 0, 1, 3.0], [0, 0, 0, 1]]).ravel()
    laser = frame.lasers.add(name=1)
    laser.ri_return1.range_image_compressed = _matrix(image)
    laser.ri_return1.range_image_pose_compressed = _matrix(pose)
    laser.ri_return2.range_image_compressed = _matrix(np.full((2, 4, 4), -1.0, dtype=np.float32))
    points, counts = range_image.frame_points(frame)
    expected = []
    for r, az, incl in ((10.0, np.pi / 4, 0.2), (4.0, -3 * np.pi / 4, -0.1)):
        direction = [np.cos(az) * np.cos(incl), np.sin(az) * np.cos(incl), np.sin(incl)]
        expected.append(np.array(direction) * r + (1.0, -2.0, 0.5) + (1.0, 0.0, 0.0))  # 1 m ahead at pixel time
    assert counts == [2]
    np.testing.assert_allclose(points[:, 0:3], np.array(expected), atol=2e-5)
    np.testing.assert_array_equal(points[:, 3:6], np.float32([[0.5, 0.1, -1.0], [1.5, 0.2, 1.0]]))


def test_undecodable_range_image_is_named():
    frame, _ = _calibration(2, low=-1.0, high=0.5)
    frame.pose.transform.extend(np.eye(4).ravel().tolist())
    laser = frame.lasers.add(name=2)
    laser.ri_return1.range_image_compressed = b"not zlib"
    with pytest.raises(range_image.BadRecord, match="laser FRONT return 1 range image: not zlib data"):
        range_image.frame_points(frame)
    laser.ri_return1.range_image_compressed = zlib.compress(b"\xff\xff\xff")
    with pytest.raises(range_image.BadRecord, match="not a serialized MatrixFloat"):
        range_image.frame_points(frame)
    laser.ri_return1.range_image_compressed = _matrix(np.zeros((3, 5, 2), dtype=np.float32))
    with pytest.raises(range_image.BadRecord, match=r"shape \[3, 5, 2\]"):
        range_image.frame_points(frame)


def _labelled_frame(types, speed=(3.0, 4.0)):
    frame = protos.Frame(timestamp_micros=123)
    frame.context.name = "ctx"
    for k in range(5):
        frame.context.camera_calibrations.add(name=k + 1, width=1920, height=1280 if k < 3 else 886)
    yaw = 0.5
    pose = np.eye(4)
    pose[0:2, 0:2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    frame.pose.transform.extend(pose.ravel().tolist())
    for k, label_type in enumerate(types):
        label = frame.laser_labels.add(type=label_type, id="obj%d" % k, num_lidar_points_in_box=10 + k,
                                       detection_difficulty_level=k % 3, tracking_difficulty_level=1)
        label.box.center_x, label.box.center_y, label.box.center_z = 1.0 + k, 2.0, 0.5
        label.box.length, label.box.width, label.box.height, label.box.heading = 4.0, 2.0, 1.5, 0.1
        label.metadata.speed_x, label.metadata.speed_y, label.metadata.accel_x, label.metadata.accel_y = (
            speed[0], speed[1], 0.25, -0.5)
    return frame, yaw


def test_frame_info_fields_as_openpcdet():
    frame, yaw = _labelled_frame([1, 0, 2, 4])  # Vehicle, unknown (dropped), Pedestrian, Cyclist
    info = frame_info.frame_info(frame, "segment-x", 7, [5, 1, 1, 1, 1])
    assert list(info) == ["point_cloud", "frame_id", "metadata", "image", "pose", "annos", "num_points_of_each_lidar"]
    assert info["point_cloud"] == {"num_features": 5, "lidar_sequence": "segment-x", "sample_idx": 7}
    assert info["frame_id"] == "segment-x_007" and info["metadata"] == {"context_name": "ctx", "timestamp_micros": 123}
    assert info["image"]["image_shape_0"] == (1280, 1920) and info["image"]["image_shape_4"] == (886, 1920)
    assert info["pose"].dtype == np.float32 and info["pose"].shape == (4, 4)
    annos = info["annos"]
    assert list(annos) == ["name", "difficulty", "dimensions", "location", "heading_angles", "obj_ids",
                           "tracking_difficulty", "num_points_in_gt", "speed_global", "accel_global", "gt_boxes_lidar"]
    assert annos["name"].tolist() == ["Vehicle", "Pedestrian", "Cyclist"]
    assert annos["obj_ids"].tolist() == ["obj0", "obj2", "obj3"] and annos["num_points_in_gt"].tolist() == [10, 12, 13]
    assert annos["difficulty"].dtype == np.int64 and annos["difficulty"].tolist() == [0, 2, 0]
    np.testing.assert_array_equal(annos["accel_global"], [[0.25, -0.5]] * 3)
    boxes = annos["gt_boxes_lidar"]
    assert boxes.dtype == np.float64 and boxes.shape == (3, 9)
    np.testing.assert_array_equal(boxes[:, 0:7], [[1.0 + k, 2.0, 0.5, 4.0, 2.0, 1.5, 0.1] for k in (0, 2, 3)])
    vehicle_speed = [np.cos(yaw) * 3.0 + np.sin(yaw) * 4.0, -np.sin(yaw) * 3.0 + np.cos(yaw) * 4.0]
    np.testing.assert_allclose(boxes[:, 7:9], [vehicle_speed] * 3, rtol=1e-6)


def test_frame_info_without_labels_has_openpcdets_empty_arrays():
    frame, _ = _labelled_frame([])
    annos = frame_info.frame_info(frame, "s", 0, [0] * 5)["annos"]
    assert annos["name"].shape == (0,) and annos["name"].dtype == np.float64  # np.array([]) as there
    assert annos["gt_boxes_lidar"].shape == (0, 9)
    frame, _ = _labelled_frame([0])
    annos = frame_info.frame_info(frame, "s", 0, [0] * 5)["annos"]
    assert annos["location"].shape == (0, 3) and annos["gt_boxes_lidar"].shape == (0, 9)
    frame.context.ClearField("camera_calibrations")
    with pytest.raises(range_image.BadRecord, match="0 camera calibrations, expected 5"):
        frame_info.frame_info(frame, "s", 0, [0] * 5)
