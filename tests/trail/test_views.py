"""Paired views: correspondence of centres and points with the original cloud, overlap rules, and the views
produced by the shared dataset pipeline (DatasetTemplate.prepare_data + collate_batch) on unlabeled folders."""
import copy
import logging

import numpy as np
import pytest
from easydict import EasyDict

from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file
from pcdet_trail.datasets import build_dataloader
from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.datasets.synthetic import kitti_writer, sensor, waymo_writer
from pcdet_trail.trail import views
from pcdet_trail.utils import common_utils
from pcdet_trail.utils.errors import ConfigError

RANGE = np.array([-40.0, -40.0, -3.0, 40.0, 40.0, 1.0])


def _cloud(seed: int = 0, num: int = 30000) -> np.ndarray:
    """Road plane at z = -1.7 plus raised clutter; 4 columns (x, y, z, intensity)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-45, 45, size=(num, 2))
    z = np.where(rng.random(num) < 0.5, -1.7 + rng.normal(0, 0.02, num), rng.uniform(-1.2, 1.0, num))
    return np.column_stack([xy, z, rng.random(num)]).astype(np.float32)


def _cfg(**top) -> views.TrailViewsConfig:
    block = {"NUM_PROPOSALS": 256, "MAX_OVERLAP": 4096, "NUM_RESERVED": 3000,
             "GROUND": {"FIT_POINTS": 5000}, **top}
    return views.TrailViewsConfig.from_cfg(block)


def _homogeneous(xyz: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return xyz.astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def test_centre_i_of_both_views_is_the_same_original_point():
    points = _cloud()
    pairs = views.make_paired_views(points, _cfg(), RANGE, np.random.default_rng(0))
    assert pairs is not None and pairs.center_index.shape == (256,)
    assert len(np.unique(pairs.center_index)) == 256
    for v in range(2):
        expected = _homogeneous(points[pairs.center_index, :3], pairs.matrices[v])  # augment_v(original)
        np.testing.assert_allclose(pairs.centers[v], expected, atol=1e-4)
    # the views differ (independent per-view augmentation), the original points are the same
    assert not np.allclose(pairs.centers[0], pairs.centers[1], atol=1e-2)
    dist0 = np.linalg.norm(pairs.centers[0][:, None, :2] - pairs.centers[0][None, :, :2], axis=-1)
    dist1 = np.linalg.norm(pairs.centers[1][:, None, :2] - pairs.centers[1][None, :, :2], axis=-1)
    ratio = dist1[dist0 > 1] / dist0[dist0 > 1]  # a rigid motion + uniform scale between the views
    assert ratio.std() < 1e-4 * ratio.mean()


def test_every_view_point_keeps_its_original_index_and_features():
    points = _cloud(1)
    pairs = views.make_paired_views(points, _cfg(), RANGE, np.random.default_rng(1))
    for v in range(2):
        idx = pairs.point_index[v]
        np.testing.assert_allclose(pairs.points[v][:, :3], _homogeneous(points[idx, :3], pairs.matrices[v]),
                                   atol=1e-4)
        np.testing.assert_array_equal(pairs.points[v][:, 3], points[idx, 3])
        inside = (np.abs(pairs.points[v][:, :2]) <= 40.0).all(1)
        assert inside.all()  # out-of-range points are dropped in the view


def test_overlap_is_in_both_views_not_ground_not_ego_and_central():
    points = _cloud(2)
    pairs = views.make_paired_views(points, _cfg(), RANGE, np.random.default_rng(2))
    overlap = pairs.overlap_index
    for v in range(2):
        assert np.isin(overlap, pairs.point_index[v]).all()
    assert not pairs.ground[overlap].any()
    assert pairs.ground.sum() > 0.3 * (points[:, 2] < -1.6).sum()  # 70 % of the road is marked
    assert np.isin(pairs.center_index, overlap).all()
    base = _homogeneous(points[overlap, :3], pairs.shared_matrix)
    assert (np.abs(base[:, :2]) >= 3.0).any(1).all()  # no ego point
    assert (np.abs(base[:, :2]) <= 0.8 * 40.0).all()  # central region


def test_dropout_keeps_reserved_points_in_both_views():
    points = _cloud(3)
    cfg = _cfg(VIEW_AUG={"DROPOUT": 0.5})
    pairs = views.make_paired_views(points, cfg, RANGE, np.random.default_rng(3))
    kept = [len(i) for i in pairs.point_index]
    assert all(k < 0.8 * len(points) for k in kept)
    common = np.intersect1d(pairs.point_index[0], pairs.point_index[1])
    assert len(common) >= 0.5 * cfg.num_reserved  # reserved points survive (unless a rotation pushed them out)


def test_too_few_overlap_points_gives_none():
    points = _cloud(4, num=500)
    assert views.make_paired_views(points, _cfg(NUM_PROPOSALS=400, MAX_OVERLAP=400), RANGE,
                                   np.random.default_rng(0)) is None


def test_translation_views_keep_headings_and_sizes():
    """TRANSLATE_STD alone: the views differ by a shift only (no flip, rotation or scale), so the distance between
    any two points, and every box's heading and size, is the same in both views; the shift is drawn per view."""
    points = _cloud(5)
    cfg = _cfg(VIEW_AUG={"FLIP_X": False, "FLIP_Y": False, "ROT_RANGE": [0.0, 0.0], "SCALE_RANGE": [1.0, 1.0],
                         "TRANSLATE_STD": [2.0, 2.0, 0.2]})
    pairs = views.make_paired_views(points, cfg, RANGE, np.random.default_rng(5))
    linear = [m[:3, :3] for m in pairs.matrices]
    np.testing.assert_allclose(linear[0], linear[1], atol=1e-12)  # the shared part only
    shift = pairs.matrices[1][:3, 3] - pairs.matrices[0][:3, 3]
    assert np.linalg.norm(shift[:2]) > 0.1 and abs(shift[2]) < 2.0
    np.testing.assert_allclose(pairs.centers[1] - pairs.centers[0], np.broadcast_to(shift, pairs.centers[0].shape),
                               atol=1e-4)
    for v in range(2):
        np.testing.assert_allclose(pairs.centers[v], _homogeneous(points[pairs.center_index, :3], pairs.matrices[v]),
                                   atol=1e-4)
    # off by default: the matrix has no translation part, so older cfgs draw the same views as before
    plain = views.make_paired_views(points, _cfg(), RANGE, np.random.default_rng(5))
    assert all(np.allclose(m[:3, 3], 0.0) for m in plain.matrices)


def test_centres_on_the_road_plane_are_flagged():
    points = _cloud(6)
    pairs = views.make_paired_views(points, _cfg(), RANGE, np.random.default_rng(6))
    road = np.abs(points[:, 2] + 1.7) < 0.1
    assert pairs.plane.shape == (len(points),) and pairs.plane[road].mean() > 0.9 and not pairs.plane[~road].all()
    assert (pairs.ground <= pairs.plane).all()  # the marks are a subset of the plane
    assert 0 < pairs.plane[pairs.center_index].sum() < len(pairs.center_index)  # unmarked road can be a centre


def test_bad_cfg_is_a_one_line_error():
    with pytest.raises(ConfigError, match="TRAIL_VIEWS.VIEW_AUG: unknown key"):
        views.TrailViewsConfig.from_cfg({"VIEW_AUG": {"ROTATION": [0, 1]}})
    with pytest.raises(ConfigError, match="SCALE_RANGE: expected \\[low, high\\]"):
        views.TrailViewsConfig.from_cfg({"VIEW_AUG": {"SCALE_RANGE": [1.5, 0.5]}})
    with pytest.raises(ConfigError, match="VIEW_AUG.TRANSLATE_STD: expected \\[std_x, std_y, std_z\\]"):
        views.TrailViewsConfig.from_cfg({"VIEW_AUG": {"TRANSLATE_STD": [1.0, -1.0, 0.0]}})
    assert views.TrailViewsConfig.from_cfg({"VIEW_AUG": {"TRANSLATE_STD": 0.5}}).view.translate_std == (0.5,) * 3


# ------------------------------------------------------------------------------------------ presets
# DATA_CONFIG.TRAIL_VIEWS of cfgs/trail_models/second_tiny_kitti.yaml, written out (since 2026-12-24: the `mild` views)
TINY_VIEWS_EXPLICIT = {
    "SHARED_AUG": {"FLIP_X": True, "FLIP_Y": True, "ROT_RANGE": [-0.3925, 0.3925], "SCALE_RANGE": [0.95, 1.05]},
    "VIEW_AUG": {"FLIP_X": False, "FLIP_Y": False, "ROT_RANGE": [-0.78539816, 0.78539816], "SCALE_RANGE": [0.8, 1.25],
                 "TRANSLATE_STD": [0.0, 0.0, 0.0], "DROPOUT": 0.1, "MAX_POINTS": 20000},
    "NUM_RESERVED": 3000, "CENTRAL_RATIO": 0.8, "EGO_HALF_SIZE": 3.0,
    "GROUND": {"ENABLED": True, "DISTANCE_THRESHOLD": 0.2, "MAX_TRIALS": 50, "FIT_POINTS": 5000, "MARK_RATIO": 0.7,
               "SEED": 0},
    "NUM_PROPOSALS": 128, "MAX_OVERLAP": 2048,
}
PC_SHARED = views.AugConfig(rot_range=(-0.3925, 0.3925), scale_range=(0.95, 1.05))


@pytest.mark.parametrize("name", sorted(views.VIEW_PRESETS))
def test_every_preset_parses_with_proposalcontrasts_shared_augmentation(name):
    cfg = views.TrailViewsConfig.from_cfg({"PRESET": name})
    assert cfg.shared == PC_SHARED
    assert (cfg.num_proposals, cfg.max_overlap, cfg.central_ratio) == (2048, 16384, 0.8)  # not preset keys


def test_preset_values():
    parse = views.TrailViewsConfig.from_cfg
    pc = parse({"PRESET": "proposalcontrast"})
    assert pc.view == views.AugConfig(rot_range=(-3.14159265, 3.14159265), scale_range=(0.8, 1.25), dropout=0.0,
                                      max_points=120000) and pc.num_reserved == 18000
    assert parse({"PRESET": "paper"}) == parse({}) == parse(None)  # the dataclass defaults: no PRESET as before
    assert parse({"PRESET": "translate"}).view == views.AugConfig(
        flip_x=False, flip_y=False, rot_range=(0.0, 0.0), scale_range=(1.0, 1.0), translate_std=(2.0, 2.0, 0.2),
        dropout=0.1, max_points=20000)
    assert parse({"PRESET": "translate"}).num_reserved == 3000
    assert parse({"PRESET": "mild"}).view == views.AugConfig(
        flip_x=False, flip_y=False, rot_range=(-0.78539816, 0.78539816), scale_range=(0.8, 1.25), dropout=0.1,
        max_points=120000)
    assert parse({"PRESET": "identical"}).view == views.AugConfig(
        flip_x=False, flip_y=False, rot_range=(0.0, 0.0), scale_range=(1.0, 1.0), dropout=0.0, max_points=None)


def test_proposalcontrast_preset_drops_points_only_above_its_cap():
    """ProposalContrast: a cloud of at most 120 000 points keeps every point, a larger one 18 000 reserved + 102 000."""
    aug = views.TrailViewsConfig.from_cfg({"PRESET": "proposalcontrast"}).view
    rng = np.random.default_rng(0)
    reserved = rng.choice(50000, 18000, replace=False)
    np.testing.assert_array_equal(views._keep_after_dropout(50000, reserved, aug, rng), np.arange(50000))
    keep = views._keep_after_dropout(130000, reserved, aug, rng)
    assert len(keep) == 120000 and np.isin(reserved, keep).all() and len(np.unique(keep)) == 120000


def test_cfg_keys_override_the_preset_key_by_key():
    cfg = views.TrailViewsConfig.from_cfg({"PRESET": "paper", "VIEW_AUG": {"DROPOUT": 0.2},
                                           "SHARED_AUG": {"FLIP_Y": False}, "NUM_RESERVED": 500})
    paper = views.TrailViewsConfig.from_cfg({"PRESET": "paper"})
    assert cfg.view == views.AugConfig(**{**vars(paper.view), "dropout": 0.2})  # rotation, scale, flips kept
    assert cfg.shared == views.AugConfig(**{**vars(paper.shared), "flip_y": False}) and cfg.num_reserved == 500
    translate = views.TrailViewsConfig.from_cfg({"PRESET": "translate", "VIEW_AUG": {"MAX_POINTS": None}})
    assert translate.view.max_points is None and translate.view.translate_std == (2.0, 2.0, 0.2)
    assert views.TrailViewsConfig.from_cfg({"PRESET": "translate", "VIEW_AUG": None}).view.max_points == 20000
    assert views.TrailViewsConfig.from_cfg({"PRESET": None}) == views.TrailViewsConfig.from_cfg({})


def test_unknown_preset_is_a_one_line_error():
    with pytest.raises(ConfigError) as err:
        views.TrailViewsConfig.from_cfg({"PRESET": "strong"})
    assert str(err.value) == ("DATA_CONFIG.TRAIL_VIEWS.PRESET: unknown preset 'strong'; known: identical, mild, paper, "
                              "proposalcontrast, translate")
    with pytest.raises(ConfigError, match="VIEW_AUG: unknown key"):  # the cfg's keys are checked as before
        views.TrailViewsConfig.from_cfg({"PRESET": "paper", "VIEW_AUG": {"ROTATION": [0, 1]}})


def test_identical_preset_gives_two_equal_views():
    points = _cloud(7)
    pairs = views.make_paired_views(points, _cfg(PRESET="identical"), RANGE, np.random.default_rng(7))
    np.testing.assert_array_equal(pairs.point_index[0], pairs.point_index[1])
    np.testing.assert_array_equal(pairs.points[0], pairs.points[1])
    np.testing.assert_array_equal(pairs.matrices[0], pairs.matrices[1])
    np.testing.assert_array_equal(pairs.matrices[0], pairs.shared_matrix)  # each view is the base cloud
    inside = common_utils.mask_points_by_range(views.apply_transform(points, pairs.shared_matrix), RANGE)
    np.testing.assert_array_equal(pairs.point_index[0], np.nonzero(inside)[0])  # no point dropped
    np.testing.assert_array_equal(pairs.centers[0], pairs.centers[1])


def test_second_tiny_cfg_views_are_the_mild_preset_at_its_point_budget():
    """The shipped cfg parses as its explicit values, and so does `PRESET: mild` with the cfg's point
    budget (dropout 0.1, 20 000 points, 3 000 reserved) and its non-view keys (the cfg itself must write the views
    out: its _BASE_CONFIG_ second_kitti.yaml does, and those keys win over a preset)."""
    explicit = views.TrailViewsConfig.from_cfg(TINY_VIEWS_EXPLICIT)
    shipped = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "trail_models" / "second_tiny_kitti.yaml", EasyDict())
    assert views.TrailViewsConfig.from_cfg(shipped.DATA_CONFIG.TRAIL_VIEWS) == explicit
    rest = {k: v for k, v in TINY_VIEWS_EXPLICIT.items() if k not in ("SHARED_AUG", "VIEW_AUG")}
    preset = {"PRESET": "mild", **rest, "VIEW_AUG": {"MAX_POINTS": 20000}}
    assert views.TrailViewsConfig.from_cfg(preset) == explicit


@pytest.mark.parametrize("cfg_name", ["second_tiny_kitti.yaml", "second_kitti.yaml"])
def test_set_names_a_preset_in_any_trail_cfg(cfg_name):
    """`--set DATA_CONFIG.TRAIL_VIEWS.PRESET paper` adds the key to a cfg without one (config.OPTIONAL_KEYS); keys the
    cfg has (its _BASE_CONFIG_'s included; the shipped cfgs write every view key out) still win over the preset's."""
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "trail_models" / cfg_name, EasyDict())
    before = views.TrailViewsConfig.from_cfg(cfg.DATA_CONFIG.TRAIL_VIEWS)
    cfg_from_list(["DATA_CONFIG.TRAIL_VIEWS.PRESET", "paper"], cfg)
    block = cfg.DATA_CONFIG.TRAIL_VIEWS
    assert block.PRESET == "paper" and views.TrailViewsConfig.from_cfg(block) == before
    del block.VIEW_AUG["SCALE_RANGE"]  # a key the cfg leaves out comes from the preset
    assert views.TrailViewsConfig.from_cfg(block).view.scale_range == (0.5, 1.5)


# ------------------------------------------------------------------------------------ dataset pipeline
def _quiet(*_args):
    return None


@pytest.fixture(scope="module")
def unlabeled_kitti(tmp_path_factory):
    """A simulated KITTI folder without label_2/ and without info files."""
    root = tmp_path_factory.mktemp("trail_kitti")
    kitti_writer.write_dataset(root, 4, 0, seed=0, lidar=sensor.hdl64e(1024), log=_quiet)
    import shutil

    shutil.rmtree(root / "training" / "label_2")
    return root


def _tiny_cfg(data_path) -> EasyDict:
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "trail_models" / "second_tiny_kitti.yaml", EasyDict())
    cfg.DATA_CONFIG.DATA_PATH = str(data_path)
    return cfg


def _check_batch(batch: dict, load_original, num_scenes: int, num_proposals: int) -> None:
    assert batch["batch_size"] == 2 * num_scenes
    assert batch["trail_centers"].shape == (2 * num_scenes, num_proposals, 3)
    assert batch["trail_view"].tolist() == [0, 1] * num_scenes
    for s in range(num_scenes):
        np.testing.assert_array_equal(batch["trail_center_index"][2 * s], batch["trail_center_index"][2 * s + 1])
        np.testing.assert_array_equal(batch["trail_center_on_plane"][2 * s], batch["trail_center_on_plane"][2 * s + 1])
    assert batch["trail_center_on_plane"].shape == (2 * num_scenes, num_proposals)
    for b in range(batch["batch_size"]):
        original = load_original(batch["frame_id"][b])
        matrix = batch["lidar_aug_matrix"][b]
        centre_idx = batch["trail_center_index"][b].astype(np.int64)
        np.testing.assert_allclose(batch["trail_centers"][b], _homogeneous(original[centre_idx, :3], matrix),
                                   atol=1e-3)
        rows = batch["points"][:, 0] == b
        point_idx = batch["trail_point_index"][rows]
        np.testing.assert_allclose(batch["points"][rows, 1:4], _homogeneous(original[point_idx, :3], matrix),
                                   atol=1e-3)
        assert (batch["voxel_coords"][:, 0] == b).any()


def test_kitti_folder_without_labels_feeds_paired_views(unlabeled_kitti):
    cfg = _tiny_cfg(unlabeled_kitti)
    cfg.DATA_CONFIG.FOV_POINTS_ONLY = False  # the indices below refer to the file's points (the whole sweep)

    def load(frame_id):
        return np.fromfile(unlabeled_kitti / "training" / "velodyne" / f"{frame_id}.bin", np.float32).reshape(-1, 4)

    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False, workers=0,
                                          training=True, logger=logging.getLogger("tests.trail"))
    assert len(dataset) >= 2
    batch = next(iter(loader))
    _check_batch(batch, load, num_scenes=2, num_proposals=128)
    assert "gt_boxes" not in batch


def test_evaluation_split_has_no_views(unlabeled_kitti):
    cfg = _tiny_cfg(unlabeled_kitti)
    cfg.DATA_CONFIG.DATA_SPLIT["test"] = "train"
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                     training=False, logger=logging.getLogger("tests.trail"))
    assert dataset.trail_views is None


def test_waymo_layout_feeds_paired_views(tmp_path):
    waymo_writer.write_dataset(tmp_path, 2, seed=5, frames_per_sequence=2, log=_quiet)
    cfg = _tiny_cfg(tmp_path)
    base = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "trail_models" / "second_waymo.yaml", EasyDict())
    data_cfg = copy.deepcopy(base.DATA_CONFIG)
    data_cfg.DATA_PATH = str(tmp_path)
    data_cfg.SAMPLED_INTERVAL = EasyDict({"train": 1, "test": 1})
    data_cfg.DATA_PROCESSOR = cfg.DATA_CONFIG.DATA_PROCESSOR
    data_cfg.TRAIL_VIEWS = cfg.DATA_CONFIG.TRAIL_VIEWS
    dataset, loader, _ = build_dataloader(data_cfg, base.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                          training=True, logger=logging.getLogger("tests.trail"))
    batch = next(iter(loader))
    assert batch["points"].shape[1] == 1 + 5  # x, y, z, intensity, elongation
    by_frame = {info["frame_id"]: info["point_cloud"] for info in dataset.infos}

    def load(frame_id):
        pc_info = by_frame[frame_id]
        return dataset.get_lidar(pc_info["lidar_sequence"], pc_info["sample_idx"])

    _check_batch(batch, load, num_scenes=1, num_proposals=128)


def test_users_custom_folder_feeds_paired_views(tmp_path):
    """An unlabelled custom folder (points/ only) through the same pipeline."""
    custom_writer = pytest.importorskip("pcdet_trail.datasets.synthetic.custom_writer",
                                        reason="the custom dataset is not in this checkout")
    custom_writer.write_dataset(tmp_path, 1, seed=2, lidar=sensor.hdl64e(1024), log=_quiet, with_labels=False)
    base = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "custom_dataset.yaml", EasyDict())
    tiny = _tiny_cfg(tmp_path)
    base.DATA_PATH, base.UNLABELED = str(tmp_path), True
    base.DATA_AUGMENTOR = tiny.DATA_CONFIG.DATA_AUGMENTOR
    base.DATA_PROCESSOR = tiny.DATA_CONFIG.DATA_PROCESSOR
    base.TRAIL_VIEWS = tiny.DATA_CONFIG.TRAIL_VIEWS
    base.POINT_CLOUD_RANGE = tiny.DATA_CONFIG.POINT_CLOUD_RANGE
    dataset, loader, _ = build_dataloader(base, ["Vehicle", "Pedestrian", "Cyclist"], batch_size=1, dist=False,
                                          workers=0, training=True, logger=logging.getLogger("tests.trail"))
    batch = next(iter(loader))
    _check_batch(batch, lambda frame_id: dataset.get_lidar(frame_id), num_scenes=1, num_proposals=128)
