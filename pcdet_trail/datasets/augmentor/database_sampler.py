"""GT sampling ("copy-paste") from a ground-truth database (OpenPCDet's `DataBaseSampler`,
`pcdet/datasets/augmentor/database_sampler.py`).

cfg keys (the `gt_sampling` entry of AUG_CONFIG_LIST): DB_INFO_PATH (list, relative to the dataset root;
BACKUP_DB_INFO used when missing), PREPARE {filter_by_min_points: ['Car:5', ...], filter_by_difficulty: [-1]},
SAMPLE_GROUPS ['Car:20', ...], NUM_POINT_FEATURES, REMOVE_EXTRA_WIDTH, LIMIT_WHOLE_SCENE, USE_ROAD_PLANE,
DATABASE_WITH_FAKELIDAR (must be False), USE_SHARED_MEMORY + DB_DATA_PATH (here: the stacked
`*_global.npy` is memory-mapped instead of copied into /dev/shm).
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Collection, Dict, Hashable, List

import numpy as np

from pcdet_trail.utils.errors import ConfigError, DatasetError, MissingFileError
from pcdet_trail.utils.pickle_io import load_pickle
from ...ops.iou3d_nms import iou3d_nms_utils
from ...utils import box_utils


def frame_key(db_info: dict) -> Hashable:
    """The frame an object was cut from: KITTI `image_idx`, Waymo (`sequence_name`, `sample_idx`), custom
    data the `<idx>` of its `gt_database/<idx>_<name>_<gt_idx>.bin` (OpenPCDet's custom dbinfos have no id)."""
    if "image_idx" in db_info:
        return str(db_info["image_idx"])
    if "sequence_name" not in db_info:
        return Path(db_info["path"]).name[:-len("_%s_%d.bin" % (db_info["name"], db_info["gt_idx"]))]
    return str(db_info["sequence_name"]), int(db_info["sample_idx"])


class DataBaseSampler:
    def __init__(self, root_path: Path, sampler_cfg, class_names: List[str], logger=None):
        self.root_path = Path(root_path)
        self.class_names = class_names
        self.sampler_cfg = sampler_cfg
        self.logger = logger
        if sampler_cfg.get("DATABASE_WITH_FAKELIDAR", False):
            raise ConfigError("gt_sampling: DATABASE_WITH_FAKELIDAR databases are not supported; "
                              "re-create the GT database with create_kitti_infos")
        self.num_point_features = sampler_cfg["NUM_POINT_FEATURES"]
        self.db_data_path = list(sampler_cfg.get("DB_DATA_PATH", []))
        self.db_infos = self._load_db_infos(list(sampler_cfg["DB_INFO_PATH"]))
        for func_name, val in sampler_cfg.get("PREPARE", {}).items():
            if func_name not in ("filter_by_min_points", "filter_by_difficulty"):
                raise ConfigError(f"gt_sampling.PREPARE key '{func_name}' is unknown; "
                                  f"known: filter_by_min_points, filter_by_difficulty")
            self.db_infos = getattr(self, func_name)(self.db_infos, val)
        self.use_shared_memory = sampler_cfg.get("USE_SHARED_MEMORY", False)
        self._global_points = None  # memory map of the stacked database, opened lazily per worker
        self.limit_whole_scene = sampler_cfg.get("LIMIT_WHOLE_SCENE", False)
        self.sample_class_num, self.sample_groups = self._parse_sample_groups(sampler_cfg["SAMPLE_GROUPS"])

    # ------------------------------------------------------------------ construction
    def _load_db_infos(self, db_info_paths: List[str]) -> Dict[str, list]:
        db_infos = {name: [] for name in self.class_names}
        for rel_path in db_info_paths:
            path = self.root_path.resolve() / rel_path
            tried = [str(path)]
            if not path.exists() and "BACKUP_DB_INFO" in self.sampler_cfg and len(db_info_paths) == 1:
                backup = self.sampler_cfg["BACKUP_DB_INFO"]
                path = self.root_path.resolve() / backup["DB_INFO_PATH"]
                tried.append(f"BACKUP_DB_INFO {path}")
                self.db_data_path = [backup["DB_DATA_PATH"]]
                self.num_point_features = backup["NUM_POINT_FEATURES"]
            if not path.exists():
                raise MissingFileError(f"gt_sampling: DB_INFO_PATH file not found: {' nor '.join(tried)} "
                                       f"(create it with create_kitti_infos / create_waymo_infos)")
            infos = load_pickle(path, dict)
            for name in self.class_names:
                db_infos[name].extend(infos.get(name, []))
        return db_infos

    def _parse_sample_groups(self, sample_groups: List[str]):
        sample_class_num, groups = {}, {}
        for entry in sample_groups:
            try:
                class_name, sample_num = entry.split(":")
                sample_num = int(sample_num)
            except ValueError:
                raise ConfigError(f"gt_sampling.SAMPLE_GROUPS entry '{entry}' must look like 'Car:15'") from None
            if class_name not in self.class_names:
                continue
            sample_class_num[class_name] = sample_num
            groups[class_name] = {"sample_num": sample_num, "pointer": len(self.db_infos[class_name]),
                                  "indices": np.arange(len(self.db_infos[class_name]))}
        return sample_class_num, groups

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("logger", None)
        state["_global_points"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.logger = None

    def _log(self, message: str) -> None:
        if self.logger is not None:
            self.logger.info(message)

    def filter_by_difficulty(self, db_infos: Dict[str, list], removed_difficulty: List[int]) -> Dict[str, list]:
        new_db_infos = {}
        for key, dinfos in db_infos.items():
            new_db_infos[key] = [info for info in dinfos if info["difficulty"] not in removed_difficulty]
            self._log("Database filter by difficulty %s: %d => %d" % (key, len(dinfos), len(new_db_infos[key])))
        return new_db_infos

    def filter_by_min_points(self, db_infos: Dict[str, list], min_gt_points_list: List[str]) -> Dict[str, list]:
        for name_num in min_gt_points_list:
            name, min_num = name_num.split(":")
            min_num = int(min_num)
            if min_num > 0 and name in db_infos:
                filtered = [info for info in db_infos[name] if info["num_points_in_gt"] >= min_num]
                self._log("Database filter by min points %s: %d => %d" % (name, len(db_infos[name]), len(filtered)))
                db_infos[name] = filtered
        return db_infos

    def keep_frames(self, frame_keys: Collection[Hashable]) -> None:
        """Drop every database object whose source frame is not in `frame_keys` and reset the sampling."""
        keep = set(frame_keys)
        for name in list(self.db_infos):
            before = len(self.db_infos[name])
            self.db_infos[name] = [info for info in self.db_infos[name] if frame_key(info) in keep]
            self._log("Database restricted to labelled frames %s: %d => %d" % (name, before, len(self.db_infos[name])))
        for name, group in self.sample_groups.items():
            group["pointer"] = len(self.db_infos[name])
            group["indices"] = np.arange(len(self.db_infos[name]))

    # ------------------------------------------------------------------ sampling
    def sample_with_fixed_number(self, class_name: str, sample_group: dict) -> List[dict]:
        """The next `sample_num` infos of a shuffled order, reshuffled when exhausted."""
        sample_num, pointer, indices = int(sample_group["sample_num"]), sample_group["pointer"], sample_group["indices"]
        if pointer >= len(self.db_infos[class_name]):
            indices = np.random.permutation(len(self.db_infos[class_name]))
            pointer = 0
        sampled = [self.db_infos[class_name][idx] for idx in indices[pointer: pointer + sample_num]]
        sample_group["pointer"] = pointer + sample_num
        sample_group["indices"] = indices
        return sampled

    @staticmethod
    def put_boxes_on_road_planes(gt_boxes: np.ndarray, road_planes: np.ndarray, calib):
        """Move boxes vertically onto the road plane [a, b, c, d] (rect camera frame); returns the shift."""
        a, b, c, d = road_planes
        center_cam = calib.lidar_to_rect(gt_boxes[:, 0:3])
        center_cam[:, 1] = (-d - a * center_cam[:, 0] - c * center_cam[:, 2]) / b
        cur_lidar_height = calib.rect_to_lidar(center_cam)[:, 2]
        mv_height = gt_boxes[:, 2] - gt_boxes[:, 5] / 2 - cur_lidar_height
        gt_boxes[:, 2] -= mv_height
        return gt_boxes, mv_height

    def _load_object_points(self, info: dict) -> np.ndarray:
        if self.use_shared_memory:
            if self._global_points is None:
                self._global_points = np.load(self.root_path / self.db_data_path[0], mmap_mode="r")
            start, end = info["global_data_offset"]
            obj_points = np.array(self._global_points[start:end], dtype=np.float32)
        else:
            file_path = self.root_path / info["path"]
            if not file_path.is_file():
                raise MissingFileError(f"gt_sampling: database file not found: {file_path}")
            raw = np.fromfile(str(file_path), dtype=np.float32)
            if raw.size % self.num_point_features != 0:
                raise DatasetError(f"gt_sampling: {file_path} has {raw.size} floats, not a multiple of "
                                   f"NUM_POINT_FEATURES={self.num_point_features}")
            obj_points = raw.reshape(-1, self.num_point_features)
        if obj_points.shape[0] != info["num_points_in_gt"]:
            raise DatasetError(f"gt_sampling: {info['path']} holds {obj_points.shape[0]} points, its db info says "
                               f"num_points_in_gt={info['num_points_in_gt']}")
        return obj_points

    def add_sampled_boxes_to_scene(self, data_dict: dict, sampled_gt_boxes: np.ndarray,
                                   total_valid_sampled_dict: List[dict]) -> dict:
        gt_boxes_mask = data_dict["gt_boxes_mask"]
        gt_boxes = data_dict["gt_boxes"][gt_boxes_mask]
        gt_names = data_dict["gt_names"][gt_boxes_mask]
        points = data_dict["points"]
        mv_height = None
        if self.sampler_cfg.get("USE_ROAD_PLANE", False):
            if "road_plane" not in data_dict or "calib" not in data_dict:
                raise DatasetError(f"gt_sampling: USE_ROAD_PLANE is True but frame {data_dict.get('frame_id')} has no "
                                   f"road plane (planes/<id>.txt) or calib; set USE_ROAD_PLANE: False")
            sampled_gt_boxes, mv_height = self.put_boxes_on_road_planes(
                sampled_gt_boxes, data_dict["road_plane"], data_dict["calib"])
        obj_points_list = []
        for idx, info in enumerate(total_valid_sampled_dict):
            obj_points = self._load_object_points(info).copy()
            obj_points[:, :3] += info["box3d_lidar"][:3].astype(np.float32)
            if mv_height is not None:
                obj_points[:, 2] -= mv_height[idx]
            obj_points_list.append(obj_points)
        obj_points = np.concatenate(obj_points_list, axis=0)
        sampled_gt_names = np.array([x["name"] for x in total_valid_sampled_dict])
        large_sampled_gt_boxes = box_utils.enlarge_box3d(sampled_gt_boxes[:, 0:7],
                                                         extra_width=self.sampler_cfg["REMOVE_EXTRA_WIDTH"])
        points = box_utils.remove_points_in_boxes3d(points, large_sampled_gt_boxes)
        data_dict["points"] = np.concatenate([obj_points[:, :points.shape[-1]], points], axis=0)
        data_dict["gt_names"] = np.concatenate([gt_names, sampled_gt_names], axis=0)
        data_dict["gt_boxes"] = np.concatenate([gt_boxes, sampled_gt_boxes], axis=0)
        return data_dict

    def _collision_free(self, sampled_boxes: np.ndarray, existed_boxes: np.ndarray) -> np.ndarray:
        """Mask of sampled boxes whose rotated BEV box overlaps neither the scene nor another sample."""
        iou2 = np.asarray(iou3d_nms_utils.boxes_bev_iou_cpu(sampled_boxes[:, 0:7], sampled_boxes[:, 0:7]))
        iou2[range(sampled_boxes.shape[0]), range(sampled_boxes.shape[0])] = 0
        if existed_boxes.shape[0] > 0:
            iou1 = np.asarray(iou3d_nms_utils.boxes_bev_iou_cpu(sampled_boxes[:, 0:7], existed_boxes[:, 0:7]))
        else:
            iou1 = iou2
        return (iou1.max(axis=1) + iou2.max(axis=1)) == 0

    def __call__(self, data_dict: dict) -> dict:
        """data_dict: points (N, 3 + C), gt_boxes (M, 7 + C), gt_names (M,), gt_boxes_mask (M,)."""
        gt_boxes = data_dict["gt_boxes"]
        gt_names = data_dict["gt_names"].astype(str)
        existed_boxes = gt_boxes
        total_valid_sampled_dict = []
        for class_name, sample_group in self.sample_groups.items():
            if self.limit_whole_scene:
                sample_group["sample_num"] = self.sample_class_num[class_name] - int(np.sum(class_name == gt_names))
            if int(sample_group["sample_num"]) <= 0 or len(self.db_infos[class_name]) == 0:
                continue
            sampled_dict = self.sample_with_fixed_number(class_name, sample_group)
            sampled_boxes = np.stack([x["box3d_lidar"] for x in sampled_dict], axis=0).astype(np.float32)
            valid = np.nonzero(self._collision_free(sampled_boxes, existed_boxes))[0]
            total_valid_sampled_dict.extend(sampled_dict[x] for x in valid)
            existed_boxes = np.concatenate((existed_boxes, sampled_boxes[valid][:, :existed_boxes.shape[-1]]), axis=0)
        sampled_gt_boxes = copy.deepcopy(existed_boxes[gt_boxes.shape[0]:, :])
        if len(total_valid_sampled_dict) > 0:
            data_dict = self.add_sampled_boxes_to_scene(data_dict, sampled_gt_boxes, total_valid_sampled_dict)
        data_dict.pop("gt_boxes_mask")
        return data_dict
