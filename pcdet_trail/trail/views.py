"""Two paired augmented views of one scene for TraIL-Det pre-training (paper §4.1, "Implementation Details").

Driven by `DATA_CONFIG.TRAIL_VIEWS` and run by `DatasetTemplate.prepare_data` for every dataset (KITTI,
Waymo, the simulator, users' folders) in training with `UNLABELED: True`; the block replaces
`DATA_AUGMENTOR` there; its `PRESET` names one of `VIEW_PRESETS` (the cfg's own keys override it key by key).
The order follows ProposalContrast (`det3d/datasets/pipelines/preprocess.py`):

1. shared augmentation, once (flip x / y, rotation, scaling) -> the "base" cloud;
2. centre restrictions on the base cloud: RANSAC road plane (a random `MARK_RATIO` of its points is
   marked ground), ego box, central region (`CENTRAL_RATIO` of the range's half-extent around its centre);
3. per view, independently: point dropout (a fixed "reserved" subset survives in both views), flips,
   rotation U[ROT_RANGE] (paper: [-π, π]), scaling U[SCALE_RANGE] (paper: [0.5, 1.5]); points left outside
   POINT_CLOUD_RANGE (x/y, as the data processor) are dropped here, so each view keeps, for every surviving
   point, its index in the original cloud;
4. overlap set = present in both views ∩ not ground ∩ not ego ∩ central; at most `MAX_OVERLAP` drawn at
   random; BEV farthest point sampling over it gives `NUM_PROPOSALS` centres, the same physical points in
   both views, so proposal i of view 1 pairs with proposal i of view 2. Fewer overlap points than
   `NUM_PROPOSALS`: the frame is skipped (ProposalContrast drops such samples too).

Each view then goes through the point feature encoder and the data processor as usual. `collate_batch`
flattens the pairs, batch element b = 2·scene + view, and adds (besides the usual keys of each view):

* `trail_centers` (B, N, 3): the centres in view b's coordinates;
* `trail_center_index` (B, N): their indices in the original (loaded) cloud, equal for b = 2s and 2s + 1;
* `trail_center_on_plane` (B, N) float 0/1: the centre lies on the RANSAC road plane (pre-training health);
* `trail_point_index` (sum M_b,): the original index of every row of `points`;
* `trail_view` (B,): 0 or 1; `lidar_aug_matrix` (B, 4, 4): view b = M_b @ original (homogeneous xyz).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..utils import common_utils
from ..utils.errors import ConfigError
from .proposals import bev_farthest_point_sample, ego_mask, ransac_ground_mask

_AUG_KEYS = {"FLIP_X", "FLIP_Y", "ROT_RANGE", "SCALE_RANGE", "TRANSLATE_STD", "DROPOUT", "MAX_POINTS", "CUBOID_CROP",
             "CUBOID_DROP"}
_CROP_KEYS = {"RATIO", "ASPECT", "MIN_POINTS", "TRIES"}
_GROUND_KEYS = {"ENABLED", "DISTANCE_THRESHOLD", "MAX_TRIALS", "FIT_POINTS", "MARK_RATIO", "SEED"}
_TOP_KEYS = {"ENABLED", "PRESET", "SHARED_AUG", "VIEW_AUG", "NUM_RESERVED", "CENTRAL_RATIO", "EGO_HALF_SIZE",
             "GROUND", "NUM_PROPOSALS", "MAX_OVERLAP"}
_SUB_BLOCKS = ("SHARED_AUG", "VIEW_AUG", "GROUND")  # merged with a preset key by key; other keys replace

# `DATA_CONFIG.TRAIL_VIEWS.PRESET`: named view settings, cfg-shaped; keys given in the cfg override them key by key
_PC_SHARED = {"FLIP_X": True, "FLIP_Y": True, "ROT_RANGE": [-0.3925, 0.3925], "SCALE_RANGE": [0.95, 1.05],
              "TRANSLATE_STD": [0.0, 0.0, 0.0]}
_NO_VIEW_CHANGE = {"FLIP_X": False, "FLIP_Y": False, "ROT_RANGE": [0.0, 0.0], "SCALE_RANGE": [1.0, 1.0],
                   "TRANSLATE_STD": [0.0, 0.0, 0.0]}
VIEW_PRESETS: Dict[str, dict] = {
    # ProposalContrast's released views (det3d/datasets/pipelines/preprocess.py, ssl_pretrain_voxelnet.py); its drop
    # (a cloud over 120 000 points keeps 18 000 reserved + 102 000 random others per view, a smaller one every point)
    # is DROPOUT 0 + MAX_POINTS 120 000 here: `_keep_after_dropout` keeps all others, capped at MAX_POINTS − reserved
    "proposalcontrast": {"SHARED_AUG": dict(_PC_SHARED), "NUM_RESERVED": 18000,
                         "VIEW_AUG": {"FLIP_X": True, "FLIP_Y": True, "ROT_RANGE": [-3.14159265, 3.14159265],
                                      "SCALE_RANGE": [0.8, 1.25], "TRANSLATE_STD": [0.0, 0.0, 0.0], "DROPOUT": 0.0,
                                      "MAX_POINTS": 120000}},
    # TraIL-Det paper §4.1 (flips, [−π, π], [0.5, 1.5], dropout rate not given: 0.1): the dataclass defaults
    "paper": {"SHARED_AUG": dict(_PC_SHARED), "NUM_RESERVED": 18000,
              "VIEW_AUG": {"FLIP_X": True, "FLIP_Y": True, "ROT_RANGE": [-float(np.pi), float(np.pi)],
                           "SCALE_RANGE": [0.5, 1.5], "TRANSLATE_STD": [0.0, 0.0, 0.0], "DROPOUT": 0.1,
                           "MAX_POINTS": 120000}},
    # the shift-only view of cfgs/trail_models/second_tiny_kitti.yaml (BENCHMARKS.md); 3 000 reserved = 0.15 · 20 000
    "translate": {"SHARED_AUG": dict(_PC_SHARED), "NUM_RESERVED": 3000,
                  "VIEW_AUG": {**_NO_VIEW_CHANGE, "TRANSLATE_STD": [2.0, 2.0, 0.2], "DROPOUT": 0.1,
                               "MAX_POINTS": 20000}},
    # between translate and paper: no flips, ±π/4, [0.8, 1.25], the views of cfgs/trail_models/second_tiny_kitti.yaml
    # since 2026-12-24 (at its 20 000-point budget); label_efficiency.py's `--views mild` is another one
    "mild": {"SHARED_AUG": dict(_PC_SHARED), "NUM_RESERVED": 18000,
             "VIEW_AUG": {**_NO_VIEW_CHANGE, "ROT_RANGE": [-0.78539816, 0.78539816], "SCALE_RANGE": [0.8, 1.25],
                          "DROPOUT": 0.1, "MAX_POINTS": 120000}},
    # the control for descriptor tests: both views are the base cloud (no per-view change, every point kept)
    "identical": {"SHARED_AUG": dict(_PC_SHARED), "NUM_RESERVED": 18000,
                  "VIEW_AUG": {**_NO_VIEW_CHANGE, "DROPOUT": 0.0, "MAX_POINTS": None}},
}


def _check_keys(block: dict, known: set, where: str) -> None:
    unknown = sorted(set(block) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {', '.join(sorted(known))}")


def _with_preset(block: dict) -> dict:
    """The cfg block over its `PRESET` (if any): sub-blocks merge key by key, other keys replace the preset's."""
    name = block.pop("PRESET", None)
    if name is None:
        return block
    if not isinstance(name, str) or name not in VIEW_PRESETS:
        raise ConfigError(f"DATA_CONFIG.TRAIL_VIEWS.PRESET: unknown preset {name!r}; known: "
                          f"{', '.join(sorted(VIEW_PRESETS))}")
    merged = copy.deepcopy(VIEW_PRESETS[name])
    for key, value in block.items():
        merged[key] = {**merged.get(key, {}), **(value or {})} if key in _SUB_BLOCKS else value
    return merged


def _range_pair(value: Any, where: str) -> Tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2 or float(value[0]) > float(value[1]):
        raise ConfigError(f"{where}: expected [low, high] with low <= high, got {value!r}")
    return float(value[0]), float(value[1])


def _translate_std(value: Any, where: str) -> Tuple[float, float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * 3
    if not isinstance(value, (list, tuple)) or len(value) != 3 or any(float(v) < 0 for v in value):
        raise ConfigError(f"{where}: expected [std_x, std_y, std_z] (metres, >= 0) or one number, got {value!r}")
    return tuple(float(v) for v in value)


@dataclass
class AugConfig:
    flip_x: bool = True  # y -> -y with p = 0.5 (OpenPCDet's "flip along x")
    flip_y: bool = True  # x -> -x with p = 0.5
    rot_range: Tuple[float, float] = (-np.pi, np.pi)
    scale_range: Tuple[float, float] = (0.5, 1.5)
    # N(0, std) shift per axis after rotation and scaling (OpenPCDet's NOISE_TRANSLATE_STD); the one view change
    # that leaves every box's heading and size as it was (see docs/trail_method.md, "View augmentation")
    translate_std: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    dropout: float = 0.0  # fraction of the non-reserved points dropped
    max_points: Optional[int] = None  # cap on the points of a view (reserved first)
    # DepthContrast's views (datasets/transforms/augment3d.py `randomcuboidLidar`, `randomdrop`): a BEV box of each
    # side U[RATIO] × the cloud's x / y extent (sides' ratio >= ASPECT, > MIN_POINTS inside, TRIES draws) is kept;
    # then a box of CUBOID_DROP × the extent per axis, centred on a random point, is removed. None / 0: off
    crop_ratio: Optional[Tuple[float, float]] = None
    crop_aspect: float = 0.75
    crop_min_points: int = 10000
    crop_tries: int = 100
    cuboid_drop: float = 0.0

    @classmethod
    def from_cfg(cls, block: Optional[dict], where: str, defaults: "AugConfig") -> "AugConfig":
        block = dict(block or {})
        _check_keys(block, _AUG_KEYS, where)
        out = AugConfig(**vars(defaults))
        out.flip_x = bool(block.get("FLIP_X", out.flip_x))
        out.flip_y = bool(block.get("FLIP_Y", out.flip_y))
        out.rot_range = _range_pair(block.get("ROT_RANGE", out.rot_range), f"{where}.ROT_RANGE")
        out.scale_range = _range_pair(block.get("SCALE_RANGE", out.scale_range), f"{where}.SCALE_RANGE")
        if out.scale_range[0] <= 0:
            raise ConfigError(f"{where}.SCALE_RANGE: expected positive scales, got {list(out.scale_range)}")
        out.translate_std = _translate_std(block.get("TRANSLATE_STD", out.translate_std), f"{where}.TRANSLATE_STD")
        out.dropout = float(block.get("DROPOUT", out.dropout))
        if not 0.0 <= out.dropout < 1.0:
            raise ConfigError(f"{where}.DROPOUT: expected a fraction in [0, 1), got {out.dropout}")
        max_points = block.get("MAX_POINTS", out.max_points)
        out.max_points = None if max_points in (None, -1) else int(max_points)
        out._crop_from_cfg(block, where)
        return out

    def _crop_from_cfg(self, block: dict, where: str) -> None:
        crop = block.get("CUBOID_CROP", None)
        if crop is not None:
            crop = dict(crop)
            _check_keys(crop, _CROP_KEYS, f"{where}.CUBOID_CROP")
            self.crop_ratio = _range_pair(crop.get("RATIO", (0.5, 1.0)), f"{where}.CUBOID_CROP.RATIO")
            if not 0.0 < self.crop_ratio[0] <= self.crop_ratio[1] <= 1.0:
                raise ConfigError(f"{where}.CUBOID_CROP.RATIO: expected 0 < low <= high <= 1, got "
                                  f"{list(self.crop_ratio)}")
            self.crop_aspect = float(crop.get("ASPECT", self.crop_aspect))
            self.crop_min_points = int(crop.get("MIN_POINTS", self.crop_min_points))
            self.crop_tries = int(crop.get("TRIES", self.crop_tries))
        self.cuboid_drop = float(block.get("CUBOID_DROP", self.cuboid_drop) or 0.0)
        if not 0.0 <= self.cuboid_drop < 1.0:
            raise ConfigError(f"{where}.CUBOID_DROP: expected a fraction of the extent in [0, 1), got "
                              f"{self.cuboid_drop}")


@dataclass
class TrailViewsConfig:
    shared: AugConfig = field(default_factory=lambda: AugConfig(rot_range=(-0.3925, 0.3925),
                                                                scale_range=(0.95, 1.05)))
    view: AugConfig = field(default_factory=lambda: AugConfig(dropout=0.1, max_points=120000))
    num_reserved: int = 18000
    central_ratio: float = 0.8
    ego_half_size: float = 3.0
    ground: bool = True
    ground_threshold: float = 0.2
    ground_max_trials: int = 100
    ground_fit_points: int = 20000
    ground_mark_ratio: float = 0.7
    ground_seed: int = 0
    num_proposals: int = 2048
    max_overlap: int = 16384

    @classmethod
    def from_cfg(cls, block: Optional[dict]) -> "TrailViewsConfig":
        """`DATA_CONFIG.TRAIL_VIEWS` -> config (the dataclass defaults, then `PRESET`'s keys, then the cfg's);
        unknown keys and bad values are one-line errors."""
        block = dict(block or {})
        _check_keys(block, _TOP_KEYS, "DATA_CONFIG.TRAIL_VIEWS")
        block = _with_preset(block)
        out = cls()
        out.shared = AugConfig.from_cfg(block.get("SHARED_AUG"), "DATA_CONFIG.TRAIL_VIEWS.SHARED_AUG", out.shared)
        out.view = AugConfig.from_cfg(block.get("VIEW_AUG"), "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG", out.view)
        ground = dict(block.get("GROUND") or {})
        _check_keys(ground, _GROUND_KEYS, "DATA_CONFIG.TRAIL_VIEWS.GROUND")
        out.ground = bool(ground.get("ENABLED", out.ground))
        out.ground_threshold = float(ground.get("DISTANCE_THRESHOLD", out.ground_threshold))
        out.ground_max_trials = int(ground.get("MAX_TRIALS", out.ground_max_trials))
        out.ground_fit_points = int(ground.get("FIT_POINTS", out.ground_fit_points))
        out.ground_mark_ratio = float(ground.get("MARK_RATIO", out.ground_mark_ratio))
        out.ground_seed = int(ground.get("SEED", out.ground_seed))
        out.num_reserved = int(block.get("NUM_RESERVED", out.num_reserved))
        out.central_ratio = float(block.get("CENTRAL_RATIO", out.central_ratio))
        out.ego_half_size = float(block.get("EGO_HALF_SIZE", out.ego_half_size))
        out.num_proposals = int(block.get("NUM_PROPOSALS", out.num_proposals))
        out.max_overlap = int(block.get("MAX_OVERLAP", out.max_overlap))
        if out.num_proposals < 1 or out.max_overlap < out.num_proposals:
            raise ConfigError(f"DATA_CONFIG.TRAIL_VIEWS: expected 1 <= NUM_PROPOSALS <= MAX_OVERLAP, got "
                             f"{out.num_proposals} and {out.max_overlap}")
        if not 0.0 < out.central_ratio <= 1.0:
            raise ConfigError(f"DATA_CONFIG.TRAIL_VIEWS.CENTRAL_RATIO: expected (0, 1], got {out.central_ratio}")
        return out


def trail_views_config(dataset_cfg: Any) -> Optional[TrailViewsConfig]:
    """The parsed `TRAIL_VIEWS` block of a dataset cfg, or None when absent or `ENABLED: False`."""
    block = dataset_cfg.get("TRAIL_VIEWS", None) if dataset_cfg is not None else None
    if block is None or not block.get("ENABLED", True):
        return None
    return TrailViewsConfig.from_cfg(block)


# ------------------------------------------------------------------------------------------- transforms
def sample_transform(aug: AugConfig, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) homogeneous matrix: flip x (y -> -y), flip y (x -> -x), rotation about z, uniform scale, shift."""
    linear = np.eye(3)
    if aug.flip_x and rng.random() < 0.5:
        linear = np.diag([1.0, -1.0, 1.0]) @ linear
    if aug.flip_y and rng.random() < 0.5:
        linear = np.diag([-1.0, 1.0, 1.0]) @ linear
    angle = rng.uniform(*aug.rot_range)
    cos_a, sin_a = np.cos(angle), np.sin(angle)
    linear = np.array([[cos_a, -sin_a, 0.0], [sin_a, cos_a, 0.0], [0.0, 0.0, 1.0]]) @ linear
    linear = linear * rng.uniform(*aug.scale_range)
    matrix = np.eye(4)
    matrix[:3, :3] = linear
    if any(aug.translate_std):  # no draw when off, so cfgs without the key keep their random streams
        matrix[:3, 3] = rng.normal(0.0, aug.translate_std)
    return matrix


def apply_transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """points (M, 3 + C) with xyz mapped by the (4, 4) matrix; other columns kept; same dtype."""
    out = points.copy()
    out[:, :3] = (points[:, :3].astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]).astype(points.dtype)
    return out


def central_mask(xyz: np.ndarray, point_cloud_range: np.ndarray, ratio: float) -> np.ndarray:
    """(M,) bool: x/y inside `ratio` of the range's half-extent around the range's centre."""
    low, high = point_cloud_range[0:2], point_cloud_range[3:5]
    centre, half = (low + high) / 2.0, (high - low) / 2.0 * ratio
    return np.all(np.abs(xyz[:, :2] - centre) <= half, axis=1)


def _keep_after_dropout(num_points: int, reserved: np.ndarray, aug: AugConfig,
                        rng: np.random.Generator) -> np.ndarray:
    """Indices (sorted) surviving the dropout of one view; `reserved` (R,) always survive."""
    others = np.setdiff1d(np.arange(num_points), reserved, assume_unique=True)
    num_keep = int(round(len(others) * (1.0 - aug.dropout)))
    if aug.max_points is not None:
        num_keep = min(num_keep, max(aug.max_points - len(reserved), 0))
    kept = rng.choice(others, num_keep, replace=False) if num_keep < len(others) else others
    return np.sort(np.concatenate([reserved, kept]))


def cuboid_crop(xyz: np.ndarray, aug: AugConfig, rng: np.random.Generator) -> np.ndarray:
    """(M,) bool: inside a random BEV box (DepthContrast's `randomcuboidLidar`): sides U[RATIO] × the x / y extent,
    their ratio >= ASPECT, centred on a random point; the first of TRIES boxes holding > MIN_POINTS points, else
    every point."""
    extent = xyz[:, :2].max(axis=0) - xyz[:, :2].min(axis=0)  # (2,)
    for _ in range(aug.crop_tries):
        sides = rng.uniform(aug.crop_ratio[0], aug.crop_ratio[1], size=2) * extent
        if sides.min() / max(sides.max(), 1e-9) < aug.crop_aspect:
            continue
        centre = xyz[rng.integers(len(xyz)), :2]
        inside = np.all(np.abs(xyz[:, :2] - centre) <= sides / 2.0, axis=1)
        if inside.sum() > aug.crop_min_points:
            return inside
    return np.ones(len(xyz), dtype=bool)


def cuboid_drop(xyz: np.ndarray, aug: AugConfig, rng: np.random.Generator) -> np.ndarray:
    """(M,) bool: outside a box of CUBOID_DROP × the cloud's extent per axis centred on a random point
    (DepthContrast's `randomdrop`)."""
    extent = xyz.max(axis=0) - xyz.min(axis=0)  # (3,)
    centre = xyz[rng.integers(len(xyz))]
    return ~np.all(np.abs(xyz - centre) <= aug.cuboid_drop * extent / 2.0, axis=1)


def _crop_and_drop(xyz: np.ndarray, aug: AugConfig, rng: np.random.Generator) -> np.ndarray:
    """(M,) bool: the points a view keeps after its cuboid crop and drop (all when both are off; no draw then)."""
    keep = np.ones(len(xyz), dtype=bool)
    if aug.crop_ratio is not None and len(xyz):
        keep &= cuboid_crop(xyz, aug, rng)
    if aug.cuboid_drop > 0 and keep.any():
        rows = np.nonzero(keep)[0]
        keep[rows] &= cuboid_drop(xyz[rows, :3], aug, rng)
    return keep


@dataclass
class PairedViews:
    """Two views of one cloud; index arrays refer to rows of the original (loaded) cloud."""

    points: List[np.ndarray]  # 2 x (M_v, 3 + C) augmented points
    point_index: List[np.ndarray]  # 2 x (M_v,) int64 original index of each row
    matrices: List[np.ndarray]  # 2 x (4, 4): view v = M_v @ original
    centers: List[np.ndarray]  # 2 x (N, 3) centres in view v
    center_index: np.ndarray  # (N,) int64 original indices of the centres
    overlap_index: np.ndarray  # (O,) int64 original indices of the overlap set
    ground: np.ndarray  # (M,) bool ground marks (after MARK_RATIO) of the original cloud
    plane: np.ndarray  # (M,) bool on the RANSAC road plane (before MARK_RATIO; all False with GROUND off)
    shared_matrix: np.ndarray  # (4, 4): the shared augmentation (base = S @ original)


def _centre_candidates(base: np.ndarray, cfg: TrailViewsConfig, point_cloud_range: np.ndarray,
                       rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(allowed, ground marks, road plane), each (M,) bool, on the base (shared-augmented) cloud."""
    plane = np.zeros(len(base), dtype=bool)
    ground = plane
    if cfg.ground:
        plane = ransac_ground_mask(base[:, :3], cfg.ground_threshold, cfg.ground_max_trials,
                                   cfg.ground_fit_points, cfg.ground_seed)
        ground = plane & (rng.random(len(base)) < cfg.ground_mark_ratio)
    allowed = ~ground & ~ego_mask(base[:, :3], cfg.ego_half_size) & \
        central_mask(base[:, :3], point_cloud_range, cfg.central_ratio)
    return allowed, ground, plane


def make_paired_views(points: np.ndarray, cfg: TrailViewsConfig, point_cloud_range: Sequence[float],
                      rng: np.random.Generator) -> Optional[PairedViews]:
    """points (M, 3 + C) -> two paired views, or None when fewer than NUM_PROPOSALS points overlap."""
    point_cloud_range = np.asarray(point_cloud_range, dtype=np.float64)
    shared = sample_transform(cfg.shared, rng)
    base = apply_transform(points, shared)
    allowed, ground, plane = _centre_candidates(base, cfg, point_cloud_range, rng)
    central = np.nonzero(central_mask(base[:, :3], point_cloud_range, cfg.central_ratio))[0]
    reserved = rng.choice(central, min(cfg.num_reserved, len(central)), replace=False)
    views, indices, matrices = [], [], []
    present = np.ones(len(points), dtype=bool)
    for _ in range(2):
        keep = _keep_after_dropout(len(points), reserved, cfg.view, rng)
        keep = keep[_crop_and_drop(base[keep, :3], cfg.view, rng)]
        view_matrix = sample_transform(cfg.view, rng)
        view = apply_transform(base[keep], view_matrix)
        inside = common_utils.mask_points_by_range(view, point_cloud_range)
        view, keep = view[inside], keep[inside]
        mask = np.zeros(len(points), dtype=bool)
        mask[keep] = True
        present &= mask
        views.append(view)
        indices.append(keep)
        matrices.append(view_matrix @ shared)
    overlap = np.nonzero(present & allowed)[0]
    if len(overlap) < cfg.num_proposals:
        return None
    if len(overlap) > cfg.max_overlap:
        overlap = np.sort(rng.choice(overlap, cfg.max_overlap, replace=False))
    center_index = overlap[bev_farthest_point_sample(points[overlap, :3], cfg.num_proposals)]
    centers = [view[row_of(index, len(points))[center_index], :3] for view, index in zip(views, indices)]
    return PairedViews(points=views, point_index=indices, matrices=matrices, centers=centers,
                       center_index=center_index, overlap_index=overlap, ground=ground, plane=plane,
                       shared_matrix=shared)


def _shift_matrix(shift: Optional[np.ndarray]) -> np.ndarray:
    """(4, 4) translation by DATA_CONFIG.SHIFT_COOR (identity without one), so `lidar_aug_matrix` maps the loaded
    cloud, not the shifted one, to the view."""
    matrix = np.eye(4)
    if shift is not None:
        matrix[:3, 3] = shift
    return matrix


def row_of(index: np.ndarray, num_points: int) -> np.ndarray:
    """Inverse of a view's `point_index`: (num_points,) row in the view, -1 for points not in it."""
    rows = np.full(num_points, -1, dtype=np.int64)
    rows[index] = np.arange(len(index))
    return rows


def match_rows(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """For each row of `after` (M', C), the index of an identical row of `before` (M, C) (the data
    processor only drops and reorders rows). Raises if a row has no match."""
    before = np.ascontiguousarray(before)
    after = np.ascontiguousarray(after, dtype=before.dtype)
    row_type = np.dtype((np.void, before.dtype.itemsize * before.shape[1]))
    keys_before, keys_after = before.view(row_type).ravel(), after.view(row_type).ravel()
    order = np.argsort(keys_before, kind="stable")
    pos = np.searchsorted(keys_before[order], keys_after)
    pos = np.minimum(pos, len(order) - 1)
    found = order[pos]
    if len(after) and not np.array_equal(keys_before[found], keys_after):
        raise ValueError("trail views: a processed point matches no point of its view (a DATA_PROCESSOR step "
                         "that changes coordinates cannot be used with TRAIL_VIEWS)")
    return found.astype(np.int64)


# ------------------------------------------------------------------------------------------- dataset hook
def prepare_paired_views(dataset: Any, data_dict: Dict[str, Any]) -> Optional[Dict[str, Any]]:
    """`DatasetTemplate.prepare_data` in pre-training: {'trail_views': [view0, view1]} (each view a processed
    sample dict), or the dataset's skip result when the frame gives too few overlap points."""
    cfg = dataset.trail_views
    rng = np.random.default_rng(np.random.randint(0, 2 ** 31 - 1))  # follows the worker's numpy seed
    pairs = make_paired_views(data_dict["points"], cfg, dataset.point_cloud_range, rng)
    if pairs is None:
        return dataset._skip_frame(data_dict, f"TRAIL_VIEWS: fewer than NUM_PROPOSALS={cfg.num_proposals} "
                                              f"points overlap in the two views")
    views = []
    for v in range(2):
        view = {k: val for k, val in data_dict.items() if k not in ("points", "gt_boxes", "gt_names")}
        view["points"] = pairs.points[v]
        view = dataset.point_feature_encoder.forward(view)
        encoded = view["points"]
        view = dataset.data_processor.forward(data_dict=view)
        if len(view["points"]) == 0:
            return dataset._skip_frame(data_dict, "TRAIL_VIEWS: a view has no point inside POINT_CLOUD_RANGE")
        view["trail_point_index"] = pairs.point_index[v][match_rows(encoded, view["points"])]
        view["trail_centers"] = pairs.centers[v].astype(np.float32)
        view["trail_center_index"] = pairs.center_index
        view["trail_center_on_plane"] = pairs.plane[pairs.center_index].astype(np.float32)
        view["trail_view"] = np.int64(v)
        view["lidar_aug_matrix"] = pairs.matrices[v] @ _shift_matrix(data_dict.get("shift_coor", None))
        view.pop("gt_names", None)
        views.append(view)
    dataset._consecutive_skips = 0
    return {"trail_views": views}


def flatten_paired_samples(batch_list: List[Optional[dict]]) -> List[Optional[dict]]:
    """`collate_batch`: each {'trail_views': [v0, v1], ...} becomes v0, v1 (b = 2·scene + view); keys added
    next to 'trail_views' by a dataset's `__getitem__` (e.g. KITTI's image_shape) are copied into both."""
    out = []
    for sample in batch_list:
        if sample is None or "trail_views" not in sample:
            out.append(sample)
            continue
        extra = {k: v for k, v in sample.items() if k != "trail_views"}
        out.extend({**view, **extra} for view in sample["trail_views"])
    return out
