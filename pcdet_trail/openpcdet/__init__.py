"""Plugin mode: TraIL-Det inside an existing OpenPCDet install.

    python -m pcdet_trail.openpcdet <OpenPCDet>/tools/train.py --cfg_file cfgs/trail_models/second_kitti.yaml [args]

`register()` puts the project's pre-training into OpenPCDet's own registries, so its `tools/` scripts build it
from a cfg like any of its detectors:

* `pcdet.models.detectors.__all__['TrailPretrain']`: `TrailPretrain` on OpenPCDet's module builders
  (`detector.trail_pretrain_class`): OpenPCDet's VFE / 3D / BEV backbones (its spconv, its ops) under the
  fine-tuning detectors' module names, then the TraIL proposals, MAE and D&S losses of this project;
* `pcdet.datasets.__all__[<name>]` for each of its datasets (`KittiDataset`, `WaymoDataset`, `CustomDataset`,
  ...): the same class with TraIL-Det's paired views when the cfg has `DATA_CONFIG.TRAIL_VIEWS`
  (`dataset.paired_view_dataset`), unchanged otherwise; also under `Trail<name>`.

`register(detectors=..., datasets=...)` takes the registry modules explicitly (tests pass OpenPCDet's module
files imported against stubs); by default it imports the real `pcdet.models.detectors` and `pcdet.datasets`.
"""
from __future__ import annotations

import importlib
from types import ModuleType
from typing import Dict, Optional

from pcdet_trail.openpcdet.dataset import paired_view_dataset
from pcdet_trail.openpcdet.detector import trail_pretrain_class

DATASET_TEMPLATE_NAMES = ("DatasetTemplate",)


def _import(name: str) -> ModuleType:
    try:
        return importlib.import_module(name)
    except ImportError as err:
        raise ImportError(f"plugin mode needs OpenPCDet importable as `pcdet` (pip install -e <OpenPCDet>, "
                          f"or `python setup.py develop` there): importing {name} failed: {err}") from err


def register(detectors: Optional[ModuleType] = None, datasets: Optional[ModuleType] = None) -> Dict[str, type]:
    """Register TrailPretrain and the paired-view dataset classes; returns {registry key: class registered}.
    Idempotent: a dataset class already wrapped is not wrapped again."""
    detectors = detectors if detectors is not None else _import("pcdet.models.detectors")
    datasets = datasets if datasets is not None else _import("pcdet.datasets")
    template = detectors.__all__.get("Detector3DTemplate", getattr(detectors, "Detector3DTemplate", None))
    if template is None:
        template = importlib.import_module(detectors.__name__ + ".detector3d_template").Detector3DTemplate
    added: Dict[str, type] = {}
    if getattr(detectors.__all__.get("TrailPretrain"), "openpcdet_template", None) is not template:
        detectors.__all__["TrailPretrain"] = trail_pretrain_class(template)
    added["TrailPretrain"] = detectors.__all__["TrailPretrain"]
    for name, cls in list(datasets.__all__.items()):
        if name in DATASET_TEMPLATE_NAMES or name.startswith("Trail") or not isinstance(cls, type):
            continue
        wrapped = cls if getattr(cls, "trail_base", None) is not None else paired_view_dataset(cls)
        datasets.__all__[name] = datasets.__all__["Trail" + name] = wrapped
        added[name] = added["Trail" + name] = wrapped
    return added


__all__ = ["register", "paired_view_dataset", "trail_pretrain_class"]
