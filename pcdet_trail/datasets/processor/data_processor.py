"""The `DATA_PROCESSOR` list of a dataset cfg (OpenPCDet's `DataProcessor`).

Each entry `NAME` is a method; called with `config` only it returns the bound step (and may set
`grid_size` / `voxel_size`), called with `data_dict` it processes one sample.
"""
from __future__ import annotations

from functools import partial
from typing import Callable, Optional

import numpy as np
import torch

from pcdet_trail.utils.errors import ConfigError
from ...ops.voxel import PointToVoxel
from ...utils import box_utils, common_utils

FAR_POINT_DEPTH = 40.0  # sample_points keeps every point at least this far (metres), as OpenPCDet


class DataProcessor:
    def __init__(self, processor_configs: list, point_cloud_range: np.ndarray, training: bool,
                 num_point_features: int):
        self.point_cloud_range = point_cloud_range
        self.training = training
        self.num_point_features = num_point_features
        self.mode = "train" if training else "test"
        self.grid_size = self.voxel_size = None
        self.voxel_generator = None
        self.data_processor_queue = []
        for cur_cfg in processor_configs:
            if not hasattr(self, cur_cfg["NAME"]) or cur_cfg["NAME"].startswith("_"):
                raise ConfigError(f"DATA_PROCESSOR NAME '{cur_cfg['NAME']}' is unknown; known: "
                                  f"{', '.join(self.known_processors())}")
            self.data_processor_queue.append(getattr(self, cur_cfg["NAME"])(config=cur_cfg))

    @staticmethod
    def known_processors() -> list:
        return ["mask_points_and_boxes_outside_range", "shuffle_points", "transform_points_to_voxels",
                "transform_points_to_voxels_placeholder", "calculate_grid_size", "sample_points"]

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["voxel_generator"] = None  # rebuilt lazily in each worker
        return state

    def mask_points_and_boxes_outside_range(self, data_dict: Optional[dict] = None, config=None):
        """Points by x/y range; in training, boxes by centre inside the 3D range (`REMOVE_OUTSIDE_BOXES`)."""
        if data_dict is None:
            return partial(self.mask_points_and_boxes_outside_range, config=config)
        if data_dict.get("points", None) is not None:
            mask = common_utils.mask_points_by_range(data_dict["points"], self.point_cloud_range)
            data_dict["points"] = data_dict["points"][mask]
        if data_dict.get("gt_boxes", None) is not None and config["REMOVE_OUTSIDE_BOXES"] and self.training:
            mask = box_utils.mask_boxes_outside_range_numpy(
                data_dict["gt_boxes"], self.point_cloud_range, min_num_corners=config.get("min_num_corners", 1),
                use_center_to_filter=config.get("USE_CENTER_TO_FILTER", True))
            data_dict["gt_boxes"] = data_dict["gt_boxes"][mask]
        return data_dict

    def shuffle_points(self, data_dict: Optional[dict] = None, config=None):
        if data_dict is None:
            return partial(self.shuffle_points, config=config)
        if config["SHUFFLE_ENABLED"][self.mode]:
            points = data_dict["points"]
            data_dict["points"] = points[np.random.permutation(points.shape[0])]
        return data_dict

    def _set_grid(self, config) -> None:
        grid_size = (self.point_cloud_range[3:6] - self.point_cloud_range[0:3]) / np.array(config["VOXEL_SIZE"])
        self.grid_size = np.round(grid_size).astype(np.int64)
        self.voxel_size = config["VOXEL_SIZE"]

    def calculate_grid_size(self, data_dict: Optional[dict] = None, config=None):
        """Only sets `grid_size` / `voxel_size` (for models that voxelise themselves)."""
        if data_dict is None:
            self._set_grid(config)
            return partial(self.calculate_grid_size, config=config)
        return data_dict

    def transform_points_to_voxels_placeholder(self, data_dict: Optional[dict] = None, config=None):
        if data_dict is None:
            self._set_grid(config)
            return partial(self.transform_points_to_voxels_placeholder, config=config)
        return data_dict

    def _build_voxel_generator(self, config) -> Callable:
        return PointToVoxel(
            vsize_xyz=list(config["VOXEL_SIZE"]), coors_range_xyz=list(self.point_cloud_range),
            num_point_features=self.num_point_features,
            max_num_voxels=config["MAX_NUMBER_OF_VOXELS"][self.mode],
            max_num_points_per_voxel=config["MAX_POINTS_PER_VOXEL"], device=torch.device("cpu"))

    def transform_points_to_voxels(self, data_dict: Optional[dict] = None, config=None):
        """`voxels` (V, P, C), `voxel_coords` (V, 3) int32 [z, y, x], `voxel_num_points` (V,) int32."""
        if data_dict is None:
            self._set_grid(config)
            return partial(self.transform_points_to_voxels, config=config)
        if self.voxel_generator is None:
            self.voxel_generator = self._build_voxel_generator(config)
        points = np.ascontiguousarray(data_dict["points"], dtype=np.float32)
        voxels, coordinates, num_points = self.voxel_generator(torch.from_numpy(points))
        voxels = voxels.numpy()
        if not data_dict["use_lead_xyz"]:
            voxels = voxels[..., 3:]
        data_dict["voxels"] = voxels
        data_dict["voxel_coords"] = coordinates.numpy().astype(np.int32, copy=False)
        data_dict["voxel_num_points"] = num_points.numpy().astype(np.int32, copy=False)
        return data_dict

    def sample_points(self, data_dict: Optional[dict] = None, config=None):
        """Exactly `NUM_POINTS[mode]` points: far points (>= 40 m) kept first, near ones drawn at random;
        too few points are padded by random repeats (-1 keeps all)."""
        if data_dict is None:
            return partial(self.sample_points, config=config)
        num_points = config["NUM_POINTS"][self.mode]
        if num_points == -1:
            return data_dict
        points = data_dict["points"]
        data_dict["points"] = points[self._sample_indices(points, num_points)]
        return data_dict

    @staticmethod
    def _sample_indices(points: np.ndarray, num_points: int) -> np.ndarray:
        all_idx = np.arange(len(points), dtype=np.int64)
        if num_points < len(points):
            depth = np.linalg.norm(points[:, 0:3], axis=1)
            far_idx, near_idx = all_idx[depth >= FAR_POINT_DEPTH], all_idx[depth < FAR_POINT_DEPTH]
            if num_points > len(far_idx):
                near_choice = np.random.choice(near_idx, num_points - len(far_idx), replace=False)
                choice = np.concatenate((near_choice, far_idx), axis=0)
            else:
                choice = np.random.choice(all_idx, num_points, replace=False)
        else:
            extra = num_points - len(points)
            choice = all_idx
            if extra > 0 and len(points) > 0:
                choice = np.concatenate((all_idx, np.random.choice(all_idx, extra, replace=extra > len(points))))
        np.random.shuffle(choice)
        return choice

    def forward(self, data_dict: dict) -> dict:
        """Run the queue; stops early once no point is left (the dataset then skips the frame)."""
        for cur_processor in self.data_processor_queue:
            data_dict = cur_processor(data_dict=data_dict)
            if data_dict.get("points", None) is not None and len(data_dict["points"]) == 0:
                break
        return data_dict
