"""DATA_PROCESSOR steps and the point feature encoder."""
import copy

import numpy as np
import pytest
from easydict import EasyDict

from pcdet_trail.datasets.processor.data_processor import DataProcessor
from pcdet_trail.datasets.processor.point_feature_encoder import PointFeatureEncoder

PCR = np.array([0, -40, -3, 70.4, 40, 1], dtype=np.float32)


def processor(configs, training=True, num_features=4):
    return DataProcessor([EasyDict(c) for c in configs], point_cloud_range=PCR, training=training,
                         num_point_features=num_features)


def random_points(num=2000, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-10, -50, -5, 0], [80, 50, 3, 1], size=(num, 4)).astype(np.float32)
    return pts


def test_mask_points_by_xy_and_boxes_by_centre_in_training():
    cfg = {"NAME": "mask_points_and_boxes_outside_range", "REMOVE_OUTSIDE_BOXES": True}
    points = random_points()
    boxes = np.array([[10, 0, -1, 4, 2, 1.5, 0, 1], [10, 0, 2, 4, 2, 1.5, 0, 1], [75, 0, -1, 4, 2, 1.5, 0, 1]],
                     dtype=np.float32)
    out = processor([cfg]).forward({"points": points.copy(), "gt_boxes": boxes.copy()})
    inside = (points[:, 0] >= 0) & (points[:, 0] <= 70.4) & (np.abs(points[:, 1]) <= 40)
    np.testing.assert_array_equal(out["points"], points[inside])  # z is not checked
    assert (out["points"][:, 2] < -3).any()
    np.testing.assert_array_equal(out["gt_boxes"], boxes[:1])
    out = processor([cfg], training=False).forward({"points": points.copy(), "gt_boxes": boxes.copy()})
    assert len(out["gt_boxes"]) == 3


def test_shuffle_only_where_enabled():
    cfg = {"NAME": "shuffle_points", "SHUFFLE_ENABLED": {"train": True, "test": False}}
    points = random_points()
    np.random.seed(0)
    shuffled = processor([cfg]).forward({"points": points.copy()})["points"]
    assert not np.array_equal(shuffled, points)
    np.testing.assert_array_equal(np.sort(shuffled[:, 0]), np.sort(points[:, 0]))
    np.testing.assert_array_equal(processor([cfg], training=False).forward({"points": points.copy()})["points"], points)


@pytest.mark.parametrize("num_points", [500, 1500, 5000])
def test_sample_points(num_points):
    cfg = {"NAME": "sample_points", "NUM_POINTS": {"train": num_points, "test": num_points}}
    points = random_points(2000)
    np.random.seed(1)
    out = processor([cfg]).forward({"points": points.copy()})["points"]
    assert out.shape == (num_points, 4)
    depth = np.linalg.norm(points[:, :3], axis=1)
    rows = {tuple(r) for r in out.tolist()}
    far = points[depth >= 40.0]
    if num_points > len(far):
        assert all(tuple(r) in rows for r in far.tolist())  # every far point kept
    if num_points <= len(points):
        assert len(rows) == num_points  # no duplicates
    else:
        assert len(rows) == len(points)  # all kept, then padded by repeats


def test_voxelization_outputs(tmp_path):
    cfg = {"NAME": "transform_points_to_voxels", "VOXEL_SIZE": [0.05, 0.05, 0.1], "MAX_POINTS_PER_VOXEL": 5,
           "MAX_NUMBER_OF_VOXELS": {"train": 500, "test": 40000}}
    proc = processor([cfg])
    assert proc.grid_size.tolist() == [1408, 1600, 40] and proc.voxel_size == [0.05, 0.05, 0.1]
    points = random_points(3000)
    points = points[(points[:, 0] >= 0) & (points[:, 0] < 70) & (np.abs(points[:, 1]) < 40)
                    & (points[:, 2] > -3) & (points[:, 2] < 1)]
    out = proc.forward({"points": points.copy(), "use_lead_xyz": True})
    voxels, coords, num = out["voxels"], out["voxel_coords"], out["voxel_num_points"]
    assert voxels.shape == (500, 5, 4) and voxels.dtype == np.float32  # capped at MAX_NUMBER_OF_VOXELS[train]
    assert coords.dtype == np.int32 and num.dtype == np.int32 and coords.shape == (500, 3)
    expected = np.floor((voxels[:, 0, :3] - PCR[:3]) / np.array([0.05, 0.05, 0.1])).astype(np.int32)[:, ::-1]
    np.testing.assert_array_equal(coords, expected)  # [z, y, x]
    test_out = processor([cfg], training=False).forward({"points": points.copy(), "use_lead_xyz": False})
    assert test_out["voxels"].shape[1:] == (5, 1) and len(test_out["voxels"]) == len(points)
    state = copy.deepcopy(proc.__getstate__())
    assert state["voxel_generator"] is None  # rebuilt per worker


def test_processor_errors_and_grid_without_voxels():
    proc = processor([{"NAME": "sample_points", "NUM_POINTS": {"train": 16384, "test": 16384}}])
    assert proc.grid_size is None and proc.voxel_size is None
    with pytest.raises(ValueError, match="DATA_PROCESSOR NAME 'voxelize'"):
        processor([{"NAME": "voxelize"}])


def test_point_feature_encoder():
    cfg = EasyDict({"encoding_type": "absolute_coordinates_encoding",
                    "used_feature_list": ["x", "y", "z", "elongation"],
                    "src_feature_list": ["x", "y", "z", "intensity", "elongation"]})
    encoder = PointFeatureEncoder(cfg)
    assert encoder.num_point_features == 4
    points = np.arange(15, dtype=np.float32).reshape(3, 5)
    out = encoder.forward({"points": points})
    np.testing.assert_array_equal(out["points"], points[:, [0, 1, 2, 4]])
    assert out["use_lead_xyz"] is True
    with pytest.raises(ValueError, match="src_feature_list expects 5"):
        encoder.forward({"points": points[:, :4]})
    with pytest.raises(ValueError, match="timestamp"):
        PointFeatureEncoder(EasyDict({**cfg, "used_feature_list": ["x", "y", "z", "timestamp"]}))
    with pytest.raises(ValueError, match="must start with x, y, z"):
        PointFeatureEncoder(EasyDict({**cfg, "src_feature_list": ["intensity", "x", "y", "z"]}))
    with pytest.raises(ValueError, match="encoding_type"):
        PointFeatureEncoder(EasyDict({**cfg, "encoding_type": "relative"}))
