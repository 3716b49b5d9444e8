"""Select and order the per-point features the model sees (OpenPCDet's `PointFeatureEncoder`)."""
from __future__ import annotations

from typing import Optional, Tuple, Union

import numpy as np
from pcdet_trail.utils.errors import ConfigError, DatasetError

ENCODINGS = ("absolute_coordinates_encoding",)


class PointFeatureEncoder:
    """`POINT_FEATURE_ENCODING`: `encoding_type`, `src_feature_list` (columns of the loaded points, x, y, z
    first) and `used_feature_list` (columns kept, xyz always first)."""

    def __init__(self, config: dict, point_cloud_range: Optional[np.ndarray] = None):
        self.point_encoding_config = config
        self.src_feature_list = list(config["src_feature_list"])
        self.used_feature_list = list(config["used_feature_list"])
        self.point_cloud_range = point_cloud_range
        if self.src_feature_list[0:3] != ["x", "y", "z"]:
            raise ConfigError(f"POINT_FEATURE_ENCODING.src_feature_list must start with x, y, z, "
                              f"got {self.src_feature_list}")
        unknown = [f for f in self.used_feature_list if f not in self.src_feature_list]
        if unknown:
            raise ConfigError(f"POINT_FEATURE_ENCODING.used_feature_list has {unknown} not in "
                              f"src_feature_list {self.src_feature_list}")
        if config["encoding_type"] not in ENCODINGS:
            raise ConfigError(f"POINT_FEATURE_ENCODING.encoding_type '{config['encoding_type']}' is unknown; "
                              f"known: {', '.join(ENCODINGS)}")

    @property
    def num_point_features(self) -> int:
        return getattr(self, self.point_encoding_config["encoding_type"])(points=None)

    def forward(self, data_dict: dict) -> dict:
        """points (N, len(src_feature_list)) -> (N, num_point_features); sets `use_lead_xyz`."""
        data_dict["points"], use_lead_xyz = getattr(self, self.point_encoding_config["encoding_type"])(
            data_dict["points"])
        data_dict["use_lead_xyz"] = use_lead_xyz
        return data_dict

    def absolute_coordinates_encoding(self, points: Optional[np.ndarray] = None
                                      ) -> Union[int, Tuple[np.ndarray, bool]]:
        """xyz followed by the used non-xyz features; with `points=None` the output width."""
        if points is None:
            return len(self.used_feature_list)
        if points.shape[-1] != len(self.src_feature_list):
            raise DatasetError(f"points have {points.shape[-1]} columns, POINT_FEATURE_ENCODING.src_feature_list "
                               f"expects {len(self.src_feature_list)} ({self.src_feature_list})")
        columns = [0, 1, 2] + [self.src_feature_list.index(f) for f in self.used_feature_list
                               if f not in ("x", "y", "z")]
        return points[:, columns], True
