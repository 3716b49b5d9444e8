"""`DatasetTemplate` and `collate_batch` (OpenPCDet's `pcdet/datasets/dataset.py`).

A subclass loads one frame into `input_dict` (points, gt_boxes, gt_names, frame_id, calib, ...) and calls
`prepare_data`, which runs: data augmentor (training) -> keep CLASS_NAMES boxes, append the 1-based class
-> point feature encoder -> data processor. `collate_batch` merges samples into a `batch_dict`.

Frames that cannot be used are skipped with a warning: an empty cloud, no point left inside
POINT_CLOUD_RANGE (and, in labelled training, no box left, silently, as OpenPCDet). In training a random
other frame is returned instead; in evaluation `__getitem__` returns None, `collate_batch` leaves it out
(a batch of only skipped frames has `batch_size` 0) and `evaluation` scores a missing frame as having
no detections.
"""
from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Union

import numpy as np
import torch
import torch.utils.data as torch_data
from easydict import EasyDict

from pcdet_trail.config import ROOT_DIR, cfg_from_yaml_file
from pcdet_trail.utils.errors import ConfigError, DatasetError
from pcdet_trail.utils.pickle_io import load_pickle
from ..trail.views import flatten_paired_samples, prepare_paired_views, trail_views_config
from ..utils import common_utils
from .augmentor.data_augmentor import DataAugmentor
from .label_ratio import apply_label_ratio
from .processor.data_processor import DataProcessor
from .processor.point_feature_encoder import PointFeatureEncoder

MAX_CONSECUTIVE_SKIPS = 100


def resolve_data_path(data_path: Union[str, Path]) -> Path:
    """A cfg `DATA_PATH`: absolute as is; relative to the scripts folder (OpenPCDet's `tools/`), so the
    shipped `../data/kitti` is `<repo>/data/kitti` wherever the command runs."""
    path = Path(data_path).expanduser()
    if path.is_absolute():
        return path
    return (ROOT_DIR / "scripts" / path).resolve()


def load_dataset_cfg(cfg_file: Union[str, Path]):
    """A dataset yaml (or a model yaml's DATA_CONFIG) as an EasyDict (for the info-creation commands)."""
    config = cfg_from_yaml_file(cfg_file, EasyDict())
    return config.DATA_CONFIG if "DATA_CONFIG" in config else config


def check_finite_points(points: np.ndarray, source: Union[str, Path]) -> np.ndarray:
    """Raise if a loaded cloud has NaN / inf values (naming the file)."""
    finite = np.isfinite(points)
    if not finite.all():
        bad_rows = int((~finite.all(axis=1)).sum())
        raise DatasetError(f"point file {source}: {bad_rows} of {points.shape[0]} points have NaN/inf values "
                           f"(expected finite float32 coordinates and features)")
    return points


def _rotation_z(angle: float) -> np.ndarray:
    cos_a, sin_a = np.cos(angle), np.sin(angle)
    return np.array([[cos_a, -sin_a, 0.0], [sin_a, cos_a, 0.0], [0.0, 0.0, 1.0]])


def shift_coor_of(dataset_cfg: Any) -> Optional[np.ndarray]:
    """`DATA_CONFIG.SHIFT_COOR` [dx, dy, dz] as float32 (3,), or None when absent or all zero. The convention of
    OpenPCDet-based domain-adaptation work (ST3D, `pcdet/datasets/*/..._dataset.py`): points and ground-truth boxes
    are moved by the vector when a frame is prepared (e.g. [0, 0, 1.6] lifts KITTI's road, 1.6-1.73 m below the
    sensor, to Waymo's z = 0), and predictions are moved back (`undo_shift_coor`) before evaluation and output, so
    results stay in the dataset's own frame."""
    value = dataset_cfg.get("SHIFT_COOR", None) if dataset_cfg is not None else None
    if value is None:
        return None
    try:
        shift = np.asarray(value, dtype=np.float32).reshape(-1)
    except (TypeError, ValueError):
        shift = np.zeros(0)
    if shift.shape != (3,) or not np.isfinite(shift).all():
        raise ConfigError(f"DATA_CONFIG.SHIFT_COOR: expected [dx, dy, dz] (three finite numbers, metres), "
                          f"got {value!r}")
    return shift if shift.any() else None


def apply_shift_coor(data_dict: dict, shift: Optional[np.ndarray]) -> dict:
    """Points (M, 3 + C) and gt_boxes (N, 7+) moved by `shift` (3,); records it as 'shift_coor'."""
    if shift is None:
        return data_dict
    if data_dict.get("points", None) is not None:
        points = data_dict["points"].copy()
        points[:, 0:3] += shift.astype(points.dtype)
        data_dict["points"] = points
    if data_dict.get("gt_boxes", None) is not None and len(data_dict["gt_boxes"]):
        boxes = data_dict["gt_boxes"].copy()
        boxes[:, 0:3] += shift.astype(boxes.dtype)
        data_dict["gt_boxes"] = boxes
    data_dict["shift_coor"] = shift
    return data_dict


def undo_shift_coor(pred_dicts: List[dict], shift: Optional[np.ndarray]) -> List[dict]:
    """Predictions back in the dataset's frame: `pred_boxes[:, :3] - shift` (copies; the model's dicts are kept)."""
    if shift is None:
        return pred_dicts
    out = []
    for pred in pred_dicts:
        boxes = pred["pred_boxes"].clone()
        boxes[:, 0:3] -= torch.as_tensor(shift, dtype=boxes.dtype, device=boxes.device)
        out.append({**pred, "pred_boxes": boxes})
    return out


class DatasetTemplate(torch_data.Dataset):
    def __init__(self, dataset_cfg=None, class_names: Optional[List[str]] = None, training: bool = True,
                 root_path: Optional[Union[str, Path]] = None, logger: Optional[logging.Logger] = None):
        super().__init__()
        self.dataset_cfg = dataset_cfg
        self.training = training
        self.class_names = class_names
        self.logger = logger if logger is not None else logging.getLogger("pcdet_trail")
        if root_path is not None:
            self.root_path = Path(root_path)
        else:
            self.root_path = resolve_data_path(dataset_cfg.DATA_PATH) if dataset_cfg is not None else None
        self._consecutive_skips = 0
        if self.dataset_cfg is None or class_names is None:
            return
        self.unlabeled = bool(self.dataset_cfg.get("UNLABELED", False))
        self.point_cloud_range = np.array(self.dataset_cfg.POINT_CLOUD_RANGE, dtype=np.float32)
        self.point_feature_encoder = PointFeatureEncoder(self.dataset_cfg.POINT_FEATURE_ENCODING,
                                                         point_cloud_range=self.point_cloud_range)
        self.data_augmentor = DataAugmentor(
            self.root_path, self.dataset_cfg.DATA_AUGMENTOR, self.class_names, logger=self.logger,
            skip=("gt_sampling",) if self.unlabeled else ()) if self.training else None
        self.data_processor = DataProcessor(
            self.dataset_cfg.DATA_PROCESSOR, point_cloud_range=self.point_cloud_range, training=self.training,
            num_point_features=self.point_feature_encoder.num_point_features)
        self.grid_size = self.data_processor.grid_size
        self.voxel_size = self.data_processor.voxel_size
        self.total_epochs = 0
        self._merge_all_iters_to_one_epoch = False
        self.depth_downsample_factor = getattr(self.data_processor, "depth_downsample_factor", None)
        # TraIL-Det pre-training: two paired views per frame (pcdet_trail/trail/views.py)
        self.trail_views = trail_views_config(self.dataset_cfg) if self.training else None
        self.shift_coor = shift_coor_of(self.dataset_cfg)

    @property
    def mode(self) -> str:
        return "train" if self.training else "test"

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("logger", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.logger = logging.getLogger("pcdet_trail")

    def check_class_names(self, known: List[str]) -> None:
        """Raise if CLASS_NAMES has a name this dataset never labels."""
        unknown = [name for name in (self.class_names or []) if name not in known]
        if unknown:
            raise ConfigError(f"{type(self).__name__}: unknown class name(s) {unknown} in CLASS_NAMES; "
                              f"known: {', '.join(known)}")

    def read_info_files(self, info_paths: List[str], dataset_name: str, create_command: str,
                        unlabeled_note: Optional[str] = None) -> List[dict]:
        """The infos of the `INFO_PATH` files under root_path, concatenated; a missing file is logged and skipped
        (a warning naming `create_command`, or with UNLABELED an info line, silent when `unlabeled_note` is None)."""
        infos: List[dict] = []
        for info_path in info_paths:
            info_path = self.root_path / info_path
            if not info_path.exists():
                if not self.unlabeled:
                    self.logger.warning(f"{dataset_name} info file not found: {info_path} (run {create_command})")
                elif unlabeled_note is not None:
                    self.logger.info(f"{dataset_name} info file not found: {info_path} ({unlabeled_note})")
                continue
            infos.extend(load_pickle(info_path, list))
        return infos

    def select_labelled_infos(self, infos: List[dict], frame_key: Callable[[dict], Any]) -> List[dict]:
        """Training infos kept by LABEL_RATIO, with the gt database restricted to their frames (no label leaks)."""
        if not self.training:
            return infos
        infos = apply_label_ratio(infos, self.dataset_cfg, self.training, self.logger)
        self.restrict_gt_database([frame_key(info) for info in infos])
        return infos

    def restrict_gt_database(self, frame_keys) -> None:
        """With LABEL_RATIO set, keep only gt-sampling objects from the kept training frames."""
        if self.training and self.data_augmentor is not None and self.dataset_cfg.get("LABEL_RATIO") is not None:
            self.data_augmentor.restrict_gt_database(frame_keys)

    def generate_prediction_dicts(self, batch_dict: dict, pred_dicts: List[dict], class_names: List[str],
                                  output_path: Optional[Path] = None) -> List[dict]:
        """Per frame {'name', 'score', 'boxes_lidar', 'pred_labels', 'frame_id', ('metadata')}."""
        box_dim = 9 if self.dataset_cfg.get("TRAIN_WITH_SPEED", False) else 7
        annos = []
        for index, box_dict in enumerate(pred_dicts):
            pred_scores = box_dict["pred_scores"].cpu().numpy()
            pred_boxes = box_dict["pred_boxes"].cpu().numpy()
            pred_labels = box_dict["pred_labels"].cpu().numpy()
            num = pred_scores.shape[0]
            single = {"name": np.zeros(num), "score": np.zeros(num), "boxes_lidar": np.zeros([num, box_dim]),
                      "pred_labels": np.zeros(num)}
            if num > 0:
                single.update(name=np.array(class_names)[pred_labels - 1], score=pred_scores,
                              boxes_lidar=pred_boxes, pred_labels=pred_labels)
            single["frame_id"] = batch_dict["frame_id"][index]
            if "metadata" in batch_dict:
                single["metadata"] = batch_dict["metadata"][index]
            annos.append(single)
        return annos

    def merge_all_iters_to_one_epoch(self, merge: bool = True, epochs: Optional[int] = None) -> None:
        self._merge_all_iters_to_one_epoch = merge
        if merge:
            self.total_epochs = epochs

    def __len__(self) -> int:
        raise TypeError(f"{type(self).__name__} must define __len__ (DatasetTemplate is abstract)")

    def __getitem__(self, index: int) -> Optional[dict]:
        raise TypeError(f"{type(self).__name__} must define __getitem__ (DatasetTemplate is abstract)")

    @staticmethod
    def set_lidar_aug_matrix(data_dict: dict) -> dict:
        """`lidar_aug_matrix` (4, 4): augmented = M @ original, from flip_x/flip_y, noise_rot, noise_scale and
        noise_translate (in that order)."""
        matrix = np.eye(4)
        if data_dict.get("flip_x", False):
            matrix[:3, :3] = np.diag([1.0, -1.0, 1.0]) @ matrix[:3, :3]
        if data_dict.get("flip_y", False):
            matrix[:3, :3] = np.diag([-1.0, 1.0, 1.0]) @ matrix[:3, :3]
        if "noise_rot" in data_dict:
            matrix[:3, :3] = _rotation_z(data_dict["noise_rot"]) @ matrix[:3, :3]
        if "noise_scale" in data_dict:
            matrix[:3, :3] *= data_dict["noise_scale"]
        if "noise_translate" in data_dict:
            matrix[:3, 3] = np.asarray(data_dict["noise_translate"]).reshape(3)
        if "shift_coor" in data_dict:  # DATA_CONFIG.SHIFT_COOR, applied after the augmentation
            matrix[:3, 3] += np.asarray(data_dict["shift_coor"]).reshape(3)
        data_dict["lidar_aug_matrix"] = matrix
        return data_dict

    def _skip_frame(self, data_dict: dict, reason: Optional[str]) -> Optional[dict]:
        """Skip an unusable frame: a random other frame in training, None (dropped by collate) otherwise."""
        if reason is not None:
            self.logger.warning("frame %s: %s; frame skipped" % (data_dict.get("frame_id", "?"), reason))
        if not self.training:
            return None
        self._consecutive_skips += 1
        if self._consecutive_skips > MAX_CONSECUTIVE_SKIPS:
            raise RuntimeError(f"{type(self).__name__}: {MAX_CONSECUTIVE_SKIPS} frames in a row were skipped "
                               f"(empty clouds, no points in POINT_CLOUD_RANGE or no boxes of CLASS_NAMES)")
        return self.__getitem__(np.random.randint(self.__len__()))

    def _append_class_column(self, data_dict: dict) -> dict:
        selected = common_utils.keep_arrays_by_name(data_dict["gt_names"], self.class_names)
        data_dict["gt_boxes"] = data_dict["gt_boxes"][selected]
        data_dict["gt_names"] = data_dict["gt_names"][selected]
        gt_classes = np.array([self.class_names.index(n) + 1 for n in data_dict["gt_names"]], dtype=np.int32)
        data_dict["gt_boxes"] = np.concatenate(
            (data_dict["gt_boxes"], gt_classes.reshape(-1, 1).astype(np.float32)), axis=1).astype(np.float32)
        if data_dict.get("gt_boxes2d", None) is not None:
            data_dict["gt_boxes2d"] = data_dict["gt_boxes2d"][selected]
        return data_dict

    def _augment(self, data_dict: dict) -> dict:
        labeled = not self.unlabeled
        if labeled and "gt_boxes" not in data_dict:
            raise DatasetError(f"{type(self).__name__}: training sample {data_dict.get('frame_id')} has no gt_boxes "
                               f"(set DATA_CONFIG.UNLABELED: True for label-free pre-training)")
        if not labeled:
            data_dict["gt_boxes"] = np.zeros((0, 7), dtype=np.float32)
            data_dict["gt_names"] = np.zeros(0, dtype=str)
        gt_boxes_mask = np.array([n in self.class_names for n in data_dict["gt_names"]], dtype=np.bool_)
        calib = data_dict.get("calib", None)
        data_dict = self.data_augmentor.forward(data_dict={**data_dict, "gt_boxes_mask": gt_boxes_mask})
        if calib is not None:
            data_dict["calib"] = calib
        if not labeled:
            data_dict.pop("gt_boxes")
            data_dict.pop("gt_names")
        return data_dict

    def prepare_data(self, data_dict: dict) -> Optional[dict]:
        """Augment (training), encode and process one frame; returns None for a skipped evaluation frame."""
        points = data_dict.get("points", None)
        if points is not None and len(points) == 0:
            return self._skip_frame(data_dict, "empty point cloud")
        shift = getattr(self, "shift_coor", None)
        if self.training and getattr(self, "trail_views", None) is not None:
            data_dict = apply_shift_coor(data_dict, shift)  # the views are drawn in the shifted frame
            return prepare_paired_views(self, data_dict)  # {'trail_views': [view0, view1]}
        if self.training:
            data_dict = self._augment(data_dict)  # in the dataset's own frame, where its gt database lives
        data_dict = self.set_lidar_aug_matrix(apply_shift_coor(data_dict, shift))
        if data_dict.get("gt_boxes", None) is not None:
            data_dict = self._append_class_column(data_dict)
        if data_dict.get("points", None) is not None:
            data_dict = self.point_feature_encoder.forward(data_dict)
        data_dict = self.data_processor.forward(data_dict=data_dict)
        if data_dict.get("points", None) is not None and len(data_dict["points"]) == 0:
            return self._skip_frame(data_dict, "no point inside POINT_CLOUD_RANGE")
        if self.training and not self.unlabeled and len(data_dict["gt_boxes"]) == 0:
            return self._skip_frame(data_dict, None)
        self._consecutive_skips = 0
        data_dict.pop("gt_names", None)
        return data_dict

    @staticmethod
    def collate_batch(batch_list: List[Optional[dict]], _unused: bool = False) -> Dict[str, Any]:
        """Samples -> batch_dict (as OpenPCDet's `DatasetTemplate.collate_batch`); skipped (None) samples are
        left out."""
        batch_list = [sample for sample in flatten_paired_samples(batch_list) if sample is not None]
        data_dict = defaultdict(list)
        for cur_sample in batch_list:
            for key, val in cur_sample.items():
                data_dict[key].append(val)
        batch_size = len(batch_list)
        ret = {}
        for key, val in data_dict.items():
            try:
                ret[key] = _collate_key(key, val, batch_size)
            except (ValueError, TypeError) as err:
                shapes = [getattr(v, "shape", type(v).__name__) for v in val]
                raise ValueError(f"collate_batch: cannot batch key '{key}' (per-sample shapes {shapes}): {err}") \
                    from None
        ret["batch_size"] = batch_size
        return ret


def _pad_stack(val: List[np.ndarray], batch_size: int) -> np.ndarray:
    """(B, M_max, C) float32, zero rows after each sample's M boxes."""
    max_num = max(len(x) for x in val)
    out = np.zeros((batch_size, max_num, val[0].shape[-1]), dtype=np.float32)
    for k in range(batch_size):
        out[k, :len(val[k]), :] = val[k]
    return out


def _collate_key(key: str, val: list, batch_size: int) -> Any:
    if key in ("voxels", "voxel_num_points", "trail_point_index"):
        return np.concatenate(val, axis=0)
    if key in ("points", "voxel_coords"):
        padded = [np.pad(coor, ((0, 0), (1, 0)), mode="constant", constant_values=i) for i, coor in enumerate(val)]
        return np.concatenate(padded, axis=0)
    if key in ("gt_boxes", "gt_boxes2d"):
        return _pad_stack(val, batch_size)
    if key == "calib":
        return val
    if key == "camera_imgs":
        return torch.stack([torch.stack(imgs, dim=0) for imgs in val], dim=0)
    return np.stack(val, axis=0)
