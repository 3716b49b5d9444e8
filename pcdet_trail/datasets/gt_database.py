"""The ground-truth database shared by the datasets' `create_groundtruth_database` (OpenPCDet's
`pcdet/datasets/kitti/kitti_dataset.py` and `pcdet/datasets/waymo/waymo_dataset.py`): one `.bin` of float32
points per object, relative to its box centre, and the `<...>_dbinfos_<split>.pkl` dict {class: [db_info, ...]}
that `DataBaseSampler` reads. Which points belong to a box and which fields a db info holds stay with each
dataset (they differ in OpenPCDet); every file is written atomically.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Dict, List, Tuple, Union

import numpy as np

from pcdet_trail.utils import common_utils

PathLike = Union[str, Path]


class GtDatabaseWriter:
    """Writes object point files under `database_dir` and collects their db infos by class."""

    def __init__(self, root_path: PathLike, database_dir: PathLike, logger: logging.Logger):
        self.root_path = Path(root_path)
        self.database_dir = Path(database_dir)
        self.database_dir.mkdir(parents=True, exist_ok=True)
        self.logger = logger
        self.db_infos: Dict[str, List[dict]] = {}

    def write_object(self, file_name: str, points: np.ndarray, box_center: np.ndarray) -> Tuple[str, np.ndarray]:
        """Write `points` (K, C) minus `box_center` (3,) as float32 to `<database_dir>/<file_name>`; returns
        (its path relative to the dataset root, as db infos store it, the points written (K, C))."""
        gt_points = points.astype(np.float32, copy=True)
        gt_points[:, :3] -= box_center[:3]
        filepath = self.database_dir / file_name
        common_utils.atomic_write_bytes(filepath, gt_points.tobytes())
        return str(filepath.relative_to(self.root_path)), gt_points

    def add(self, db_info: dict) -> None:
        self.db_infos.setdefault(db_info["name"], []).append(db_info)

    def save(self, db_info_save_path: PathLike) -> Dict[str, List[dict]]:
        """Log the count per class (OpenPCDet's `Database <name>: <n>` lines) and write the db-info pickle."""
        for name, db_list in self.db_infos.items():
            self.logger.info("Database %s: %d" % (name, len(db_list)))
        common_utils.atomic_pickle_dump(self.db_infos, db_info_save_path)
        return self.db_infos
