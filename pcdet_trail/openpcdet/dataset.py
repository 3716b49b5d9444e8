"""The paired views of TraIL-Det pre-training on OpenPCDet's own dataset classes.

`paired_view_dataset(base)` subclasses an OpenPCDet dataset (`KittiDataset`, `WaymoDataset`, `CustomDataset`,
...: anything derived from its `pcdet/datasets/dataset.py` `DatasetTemplate`). Without `DATA_CONFIG.TRAIL_VIEWS`
(or outside training) it is the base class unchanged. With it, `prepare_data` returns the two views of
`pcdet_trail.trail.views.prepare_paired_views` (each view encoded and processed by the base's own
`point_feature_encoder` and `data_processor`, so voxels come from OpenPCDet's voxel generator), and
`collate_batch` flattens them (b = 2·scene + view) before the base's collate; `trail_point_index`, one entry per
point, is concatenated like `voxels`.
"""
from __future__ import annotations

from typing import Any, Dict, List, Optional

import numpy as np

from pcdet_trail.trail.views import flatten_paired_samples, prepare_paired_views, trail_views_config
from pcdet_trail.utils.errors import MissingFileError

MAX_RETRIES = 20  # frames in a row that give no usable view pair before training stops


def _collate(base: type, batch_list: List[Optional[dict]], _unused: bool = False) -> Dict[str, Any]:
    samples = [dict(s) for s in flatten_paired_samples(batch_list) if s is not None]
    point_index = [s.pop("trail_point_index") for s in samples if "trail_point_index" in s]
    ret = base.collate_batch(samples, _unused)
    if point_index:
        ret["trail_point_index"] = np.concatenate(point_index, axis=0)  # (sum of the views' points,)
    return ret


def paired_view_dataset(base: type) -> type:
    """`base` (an OpenPCDet dataset class) that yields TraIL-Det's two paired views when `TRAIL_VIEWS` is set."""

    def __init__(self, *args, **kwargs):
        base.__init__(self, *args, **kwargs)
        cfg = getattr(self, "dataset_cfg", None)
        self.trail_views = trail_views_config(cfg) if cfg is not None and self.training else None
        self._consecutive_skips = 0
        if self.trail_views is not None and hasattr(self, "__len__") and len(self) == 0:
            raise MissingFileError(f"{base.__name__}: no frames under {self.root_path} (DATA_CONFIG.INFO_PATH "
                                    f"{dict(cfg.get('INFO_PATH', {}))}); OpenPCDet's datasets read info files: "
                                    f"create them first (create_kitti_infos of either tool)")

    def prepare_data(self, data_dict: dict):
        if getattr(self, "trail_views", None) is None:
            return base.prepare_data(self, data_dict=data_dict)
        return prepare_paired_views(self, data_dict)  # {'trail_views': [view0, view1]}

    def _skip_frame(self, data_dict: dict, reason: Optional[str]):
        if reason is not None and getattr(self, "logger", None) is not None:
            self.logger.warning("frame %s: %s; frame skipped" % (data_dict.get("frame_id", "?"), reason))
        self._consecutive_skips += 1
        if self._consecutive_skips > MAX_RETRIES:
            raise RuntimeError(f"{base.__name__}: {MAX_RETRIES} frames in a row gave no TRAIL_VIEWS pair")
        return self.__getitem__(np.random.randint(len(self)))

    def collate_batch(batch_list, _unused=False):
        return _collate(base, batch_list, _unused)

    attrs = {"__init__": __init__, "prepare_data": prepare_data, "_skip_frame": _skip_frame,
             "collate_batch": staticmethod(collate_batch), "__module__": __name__,
             "__doc__": f"{base.__name__} with TraIL-Det's paired views (DATA_CONFIG.TRAIL_VIEWS)",
             "trail_base": base}
    cls = type(base.__name__, (base,), attrs)
    globals()[base.__name__] = cls  # importable by name, so DataLoader workers can pickle it
    return cls
