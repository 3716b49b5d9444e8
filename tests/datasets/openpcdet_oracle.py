"""OpenPCDet's own info-creation code as an oracle: its module files, imported against stubs.

`with openpcdet_oracle(monkeypatch) as load: load("pcdet.datasets.kitti.kitti_dataset")` imports that file
from the checkout in env `OPENPCDET_ROOT` with
* bare `pcdet...` packages (their `__init__` files import every dataset and the CUDA extensions);
* `pcdet.ops.*` pointed at this project's ops (`roiaware_pool3d_utils.points_in_boxes_cpu/gpu`);
* `pcdet.datasets.dataset.DatasetTemplate` reduced to the attributes the info code reads (root_path, mode,
  logger, ...): the real one builds the augmentor and processor, which pull in skimage, torchvision, cumm;
* `SharedArray` empty, `skimage.io.imread` read by Pillow, and for `waymo_utils` a `tensorflow` /
  `waymo_open_dataset` that only the raw TFRecord conversion would touch (a processed sequence whose pkl
  exists is loaded before any record is read);
* `torch.Tensor.cuda` the identity, as its Waymo database calls `points_in_boxes_gpu(... .cuda())`.

`compare(ours, theirs)` lists every difference of nested dicts / lists / arrays / scalars by path; `load_cfg`
and `LOGGER` serve the tests beside it.
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import os
import sys
import types
from pathlib import Path
from typing import Any, Callable, Iterator, List

import numpy as np
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.datasets.dataset import ROOT_DIR

OPENPCDET_ROOT = os.environ.get("OPENPCDET_ROOT", "")
HAVE_OPENPCDET = bool(OPENPCDET_ROOT) and os.path.isfile(
    os.path.join(OPENPCDET_ROOT, "pcdet", "datasets", "kitti", "kitti_dataset.py"))
LOGGER = logging.getLogger("tests.datasets")  # not under "pcdet_trail", whose CLI logger stops propagation
SKIP_REASON = "set OPENPCDET_ROOT to an OpenPCDet checkout to compare with its own info code"

PACKAGES = ["pcdet", "pcdet.utils", "pcdet.datasets", "pcdet.datasets.kitti", "pcdet.datasets.waymo",
            "pcdet.datasets.custom"]
OPS = ["", ".roiaware_pool3d", ".roiaware_pool3d.roiaware_pool3d_utils", ".iou3d_nms", ".iou3d_nms.iou3d_nms_utils"]


def load_cfg(name: str) -> EasyDict:
    """This project's `cfgs/dataset_configs/<name>`."""
    return cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / name, EasyDict())


class _DatasetTemplate(torch.utils.data.Dataset):
    """What OpenPCDet's `DatasetTemplate.__init__` gives the info code (`pcdet/datasets/dataset.py`)."""

    def __init__(self, dataset_cfg=None, class_names=None, training=True, root_path=None, logger=None):
        super().__init__()
        self.dataset_cfg, self.class_names, self.training, self.logger = dataset_cfg, class_names, training, logger
        self.root_path = Path(root_path) if root_path is not None else Path(dataset_cfg.DATA_PATH)
        self._merge_all_iters_to_one_epoch = False
        self.total_epochs = 0

    @property
    def mode(self) -> str:
        return "train" if self.training else "test"


def _imread(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path))


class _NoRecords:
    """`tf.data.TFRecordDataset`: built by `process_single_sequence` before it finds the sequence's pkl."""

    def __init__(self, *args, **kwargs):
        pass

    def __iter__(self):
        raise RuntimeError("the oracle has no TFRecord reader: expected the processed pkl of every sequence")


def _module(name: str, **attrs: Any) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    return module


def _stub_modules(monkeypatch) -> None:
    root = Path(OPENPCDET_ROOT)
    for name in PACKAGES:
        package = _module(name)
        package.__path__ = [str(root.joinpath(*name.split(".")))]
        monkeypatch.setitem(sys.modules, name, package)
    for name in OPS:
        monkeypatch.setitem(sys.modules, "pcdet.ops" + name, importlib.import_module("pcdet_trail.ops" + name))
    monkeypatch.setitem(sys.modules, "pcdet.datasets.dataset",
                        _module("pcdet.datasets.dataset", DatasetTemplate=_DatasetTemplate))
    monkeypatch.setitem(sys.modules, "SharedArray", _module("SharedArray"))
    skimage_io = _module("skimage.io", imread=_imread)
    monkeypatch.setitem(sys.modules, "skimage", _module("skimage", io=skimage_io))
    monkeypatch.setitem(sys.modules, "skimage.io", skimage_io)
    tf = _module("tensorflow", data=_module("tensorflow.data", TFRecordDataset=_NoRecords))
    monkeypatch.setitem(sys.modules, "tensorflow", tf)
    wod_utils = _module("waymo_open_dataset.utils", frame_utils=None, transform_utils=None, range_image_utils=None)
    monkeypatch.setitem(sys.modules, "waymo_open_dataset", _module("waymo_open_dataset", dataset_pb2=None,
                                                                   utils=wod_utils))
    monkeypatch.setitem(sys.modules, "waymo_open_dataset.utils", wod_utils)
    monkeypatch.setattr(torch.Tensor, "cuda", lambda self, *args, **kwargs: self)
    # create_waymo_infos sets CUDA_VISIBLE_DEVICES; monkeypatch restores it afterwards
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", os.environ.get("CUDA_VISIBLE_DEVICES", ""))


@contextlib.contextmanager
def openpcdet_oracle(monkeypatch) -> Iterator[Callable[[str], types.ModuleType]]:
    """Yields `load(name)`, which imports OpenPCDet's module `name` (e.g.
    `pcdet.datasets.kitti.kitti_dataset`) against the stubs; every `pcdet` module is dropped afterwards."""
    before = set(sys.modules)
    _stub_modules(monkeypatch)
    try:
        yield importlib.import_module
    finally:
        for name in set(sys.modules) - before:
            if name == "pcdet" or name.startswith("pcdet."):
                sys.modules.pop(name, None)


def compare(ours: Any, theirs: Any, path: str = "") -> List[str]:
    """Every difference between two nested structures: keys, types, dtypes, shapes, values (exact for
    strings and integers, float32 to 1 ulp-ish relative 1e-6, float64 to 1e-12)."""
    where = path or "<root>"
    if isinstance(theirs, dict):
        if not isinstance(ours, dict):
            return [f"{where}: ours is a {type(ours).__name__}, OpenPCDet's a dict"]
        diffs = [f"{where}: keys only in ours {sorted(set(ours) - set(theirs))}, only in OpenPCDet's "
                 f"{sorted(set(theirs) - set(ours))}"] if set(ours) != set(theirs) else []
        for key in theirs:
            if key in ours:
                diffs += compare(ours[key], theirs[key], f"{path}[{key!r}]")
        return diffs
    if isinstance(theirs, (list, tuple)):
        if type(ours) is not type(theirs) or len(ours) != len(theirs):
            return [f"{where}: ours {type(ours).__name__} of {len(ours) if hasattr(ours, '__len__') else '?'}, "
                    f"OpenPCDet's {type(theirs).__name__} of {len(theirs)}"]
        return [d for k, (a, b) in enumerate(zip(ours, theirs)) for d in compare(a, b, f"{path}[{k}]")]
    if type(ours) is not type(theirs):
        return [f"{where}: ours is {type(ours).__name__} {ours!r}, OpenPCDet's {type(theirs).__name__} {theirs!r}"]
    if isinstance(theirs, np.ndarray):
        if ours.dtype != theirs.dtype or ours.shape != theirs.shape:
            return [f"{where}: ours {ours.dtype}{ours.shape}, OpenPCDet's {theirs.dtype}{theirs.shape}"]
        if theirs.dtype.kind == "f":
            rtol = 1e-6 if theirs.dtype == np.float32 else 1e-12
            if not np.allclose(ours, theirs, rtol=rtol, atol=0.0, equal_nan=True):
                return [f"{where}: max |diff| {np.abs(ours - theirs).max():.3g}"]
            return []
        return [] if np.array_equal(ours, theirs) else [f"{where}: values differ ({ours!r} vs {theirs!r})"]
    if isinstance(theirs, (float, np.floating)):
        return [] if np.isclose(ours, theirs, rtol=1e-12, atol=0.0) else [f"{where}: {ours!r} vs {theirs!r}"]
    return [] if ours == theirs else [f"{where}: {ours!r} vs {theirs!r}"]
