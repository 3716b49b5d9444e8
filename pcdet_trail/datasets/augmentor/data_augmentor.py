"""The `DATA_AUGMENTOR` of a dataset cfg (OpenPCDet's `DataAugmentor`): a queue of augmentations built
from `AUG_CONFIG_LIST`, skipping the names in `DISABLE_AUG_LIST`.

Names and cfg keys: `gt_sampling` (see database_sampler), `random_world_flip` (ALONG_AXIS_LIST),
`random_world_rotation` (WORLD_ROT_ANGLE), `random_world_scaling` (WORLD_SCALE_RANGE),
`random_world_translation` (NOISE_TRANSLATE_STD) and `random_points_dropout` (DROP_RATIO: the probability
of dropping each point; not in OpenPCDet).
"""
from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Collection, Hashable, List, Optional

import numpy as np

from pcdet_trail.utils.errors import ConfigError
from ...utils import common_utils
from . import augmentor_utils, database_sampler

AUGMENTATIONS = ("gt_sampling", "random_world_flip", "random_world_rotation", "random_world_scaling",
                 "random_world_translation", "random_points_dropout")


class DataAugmentor:
    def __init__(self, root_path: Path, augmentor_configs, class_names: List[str], logger=None,
                 skip: Collection[str] = ()):
        """`skip`: augmentation names to leave out besides DISABLE_AUG_LIST (e.g. gt_sampling without labels)."""
        self.root_path = root_path
        self.class_names = class_names
        self.logger = logger
        self.skip = tuple(skip)
        self.data_augmentor_queue = self._build_queue(augmentor_configs)

    def _build_queue(self, augmentor_configs) -> list:
        is_list = isinstance(augmentor_configs, list)
        config_list = augmentor_configs if is_list else augmentor_configs.get("AUG_CONFIG_LIST", [])
        disabled = set(self.skip) | (set() if is_list else set(augmentor_configs.get("DISABLE_AUG_LIST", [])))
        queue = []
        for cur_cfg in config_list:
            name = cur_cfg["NAME"]
            if name not in AUGMENTATIONS:
                raise ConfigError(f"DATA_AUGMENTOR.AUG_CONFIG_LIST NAME '{name}' is unknown; "
                                  f"known: {', '.join(AUGMENTATIONS)}")
            if name in disabled:
                continue
            queue.append(getattr(self, name)(config=cur_cfg))
        return queue

    def disable_augmentation(self, augmentor_configs) -> None:
        """Rebuild the queue (e.g. DisableAugmentationHook for the last epochs)."""
        self.data_augmentor_queue = self._build_queue(augmentor_configs)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("logger", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.logger = None

    def database_samplers(self) -> list:
        return [aug for aug in self.data_augmentor_queue if isinstance(aug, database_sampler.DataBaseSampler)]

    def restrict_gt_database(self, frame_keys: Collection[Hashable]) -> None:
        """Keep only database objects cut from the given frames (label-ratio training: no label leak)."""
        for sampler in self.database_samplers():
            sampler.keep_frames(frame_keys)

    def gt_sampling(self, config=None):
        return database_sampler.DataBaseSampler(root_path=self.root_path, sampler_cfg=config,
                                                class_names=self.class_names, logger=self.logger)

    def random_world_flip(self, data_dict: Optional[dict] = None, config=None):
        if data_dict is None:
            for axis in config["ALONG_AXIS_LIST"]:
                if axis not in ("x", "y"):
                    raise ConfigError(f"random_world_flip: ALONG_AXIS_LIST entries must be 'x' or 'y', got '{axis}'")
            return partial(self.random_world_flip, config=config)
        gt_boxes, points = data_dict["gt_boxes"], data_dict["points"]
        for cur_axis in config["ALONG_AXIS_LIST"]:
            flip = getattr(augmentor_utils, "random_flip_along_%s" % cur_axis)
            gt_boxes, points, enable = flip(gt_boxes, points, return_flip=True)
            data_dict["flip_%s" % cur_axis] = enable
        data_dict["gt_boxes"], data_dict["points"] = gt_boxes, points
        return data_dict

    def random_world_rotation(self, data_dict: Optional[dict] = None, config=None):
        if data_dict is None:
            return partial(self.random_world_rotation, config=config)
        rot_range = config["WORLD_ROT_ANGLE"]
        if not isinstance(rot_range, (list, tuple)):
            rot_range = [-rot_range, rot_range]
        gt_boxes, points, noise_rot = augmentor_utils.global_rotation(
            data_dict["gt_boxes"], data_dict["points"], rot_range=rot_range, return_rot=True)
        data_dict["gt_boxes"], data_dict["points"], data_dict["noise_rot"] = gt_boxes, points, noise_rot
        return data_dict

    def random_world_scaling(self, data_dict: Optional[dict] = None, config=None):
        if data_dict is None:
            return partial(self.random_world_scaling, config=config)
        gt_boxes, points, noise_scale = augmentor_utils.global_scaling(
            data_dict["gt_boxes"], data_dict["points"], config["WORLD_SCALE_RANGE"], return_scale=True)
        data_dict["gt_boxes"], data_dict["points"], data_dict["noise_scale"] = gt_boxes, points, noise_scale
        return data_dict

    def random_world_translation(self, data_dict: Optional[dict] = None, config=None):
        if data_dict is None:
            if len(config["NOISE_TRANSLATE_STD"]) != 3:
                raise ConfigError("random_world_translation: NOISE_TRANSLATE_STD must have 3 values (x, y, z)")
            return partial(self.random_world_translation, config=config)
        gt_boxes, points, noise_translate = augmentor_utils.global_translation(
            data_dict["gt_boxes"], data_dict["points"], config["NOISE_TRANSLATE_STD"], return_translate=True)
        data_dict["gt_boxes"], data_dict["points"] = gt_boxes, points
        data_dict["noise_translate"] = noise_translate[None, :]  # (1, 3), as OpenPCDet
        return data_dict

    def random_points_dropout(self, data_dict: Optional[dict] = None, config=None):
        if data_dict is None:
            augmentor_utils.check_drop_ratio(config["DROP_RATIO"])
            return partial(self.random_points_dropout, config=config)
        data_dict["points"] = augmentor_utils.random_points_dropout(data_dict["points"], config["DROP_RATIO"])
        return data_dict

    def forward(self, data_dict: dict) -> dict:
        """Run the queue; wrap headings into [-pi, pi); drop `road_plane` and the boxes masked out by
        `gt_boxes_mask` (classes not in CLASS_NAMES)."""
        for cur_augmentor in self.data_augmentor_queue:
            data_dict = cur_augmentor(data_dict=data_dict)
        data_dict["gt_boxes"][:, 6] = common_utils.limit_period(data_dict["gt_boxes"][:, 6], offset=0.5,
                                                                period=2 * np.pi)
        data_dict.pop("road_plane", None)
        if "gt_boxes_mask" in data_dict:
            gt_boxes_mask = data_dict.pop("gt_boxes_mask")
            data_dict["gt_boxes"] = data_dict["gt_boxes"][gt_boxes_mask]
            data_dict["gt_names"] = data_dict["gt_names"][gt_boxes_mask]
            if "gt_boxes2d" in data_dict:
                data_dict["gt_boxes2d"] = data_dict["gt_boxes2d"][gt_boxes_mask]
        return data_dict
