"""OpenPCDet's own python code (detectors, datasets, tools/train_utils) importable on a CPU-only machine.

`with openpcdet_installed() as pc:` imports, from the checkout in env `OPENPCDET_ROOT`,
* every `pcdet...` package as a bare package pointing at the checkout's folder (its `__init__` files import
  every detector and dataset and the compiled CUDA extensions), each with an empty `__all__` registry that is
  then filled with the module classes of SECOND, CenterPoint, PointRCNN and PV-RCNN (and `Detector3DTemplate`);
  `pcdet.models.detectors.build_detector` looks up that `__all__` as OpenPCDet's does;
* `pcdet/models/__init__.py` itself (real `build_network`, `model_fn_decorator`, `load_data_to_gpu`),
* `pcdet/datasets/dataset.py` and `kitti/kitti_dataset.py` (real `DatasetTemplate` with its augmentor, point
  feature encoder and data processor, whose voxel generator is spconv's `Point2VoxelCPU3d`),
* `tools/train_utils` (`train_one_epoch`, `checkpoint_state`, `save_checkpoint`) and `tools/train_utils/optimization`;
with `pcdet.ops.*` pointed at this project's ops, the real `spconv.pytorch` for the sparse backbones, `skimage`
and `torchvision` reduced to what those files call at import or on the paths used (`skimage.io.imread` by
Pillow), an empty `SharedArray`, and `torch.Tensor.cuda` the identity on a CPU-only torch. Everything is
undone on exit. `pc.models`, `pc.detectors`, `pc.datasets`, `pc.train_utils`, `pc.optimization` are the modules.
"""
from __future__ import annotations

import contextlib
import importlib
import os
import sys
import types
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

OPENPCDET_ROOT = os.environ.get("OPENPCDET_ROOT", "")
HAVE_OPENPCDET = bool(OPENPCDET_ROOT) and os.path.isfile(
    os.path.join(OPENPCDET_ROOT, "pcdet", "models", "detectors", "detector3d_template.py"))
SKIP_REASON = "set OPENPCDET_ROOT to an OpenPCDet checkout to run its own model code"

PACKAGES = ["", "utils", "models", "models.backbones_3d", "models.backbones_3d.pfe", "models.backbones_3d.vfe",
            "models.backbones_2d", "models.backbones_2d.map_to_bev", "models.dense_heads",
            "models.dense_heads.target_assigner", "models.roi_heads", "models.roi_heads.target_assigner",
            "models.model_utils", "models.detectors", "datasets", "datasets.kitti",
            "datasets.kitti.kitti_object_eval_python", "datasets.augmentor", "datasets.processor"]
OPS = ["", ".pointnet2", ".pointnet2.pointnet2_batch", ".pointnet2.pointnet2_batch.pointnet2_utils",
       ".pointnet2.pointnet2_batch.pointnet2_modules", ".pointnet2.pointnet2_stack",
       ".pointnet2.pointnet2_stack.pointnet2_utils", ".pointnet2.pointnet2_stack.pointnet2_modules",
       ".iou3d_nms", ".iou3d_nms.iou3d_nms_utils", ".roiaware_pool3d", ".roiaware_pool3d.roiaware_pool3d_utils",
       ".roipoint_pool3d", ".roipoint_pool3d.roipoint_pool3d_utils"]
REGISTRIES = {  # OpenPCDet registry package -> [(module file, class)]
    "models.backbones_3d.vfe": [("mean_vfe", "MeanVFE")],
    "models.backbones_3d": [("spconv_backbone", "VoxelBackBone8x"), ("spconv_backbone", "VoxelResBackBone8x"),
                            ("pointnet2_backbone", "PointNet2MSG")],
    "models.backbones_2d.map_to_bev": [("height_compression", "HeightCompression")],
    "models.backbones_3d.pfe": [("voxel_set_abstraction", "VoxelSetAbstraction")],
    "models.backbones_2d": [("base_bev_backbone", "BaseBEVBackbone")],
    "models.dense_heads": [("anchor_head_single", "AnchorHeadSingle"), ("center_head", "CenterHead"),
                           ("point_head_simple", "PointHeadSimple"), ("point_head_box", "PointHeadBox")],
    "models.roi_heads": [("pvrcnn_head", "PVRCNNHead"), ("pointrcnn_head", "PointRCNNHead")],
    "models.detectors": [("detector3d_template", "Detector3DTemplate"), ("second_net", "SECONDNet"),
                         ("centerpoint", "CenterPoint"), ("point_rcnn", "PointRCNN"), ("pv_rcnn", "PVRCNN")],
    "datasets": [("dataset", "DatasetTemplate"), ("kitti.kitti_dataset", "KittiDataset")],
}


def _module(name: str, **attrs) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    return module


def _imread(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path))


def _build_detector(model_cfg, num_class, dataset):
    """`pcdet/models/detectors/__init__.py`'s `build_detector` over the stub registry."""
    registry = sys.modules["pcdet.models.detectors"].__all__
    return registry[model_cfg.NAME](model_cfg=model_cfg, num_class=num_class, dataset=dataset)


def _install(root: Path) -> types.SimpleNamespace:
    import spconv.pytorch  # noqa: F401  (OpenPCDet's spconv_utils needs the real package)
    import spconv.pytorch.ops as spconv_ops

    if not torch.cuda.is_available():  # spconv 2.3.8 asks for a CUDA stream in its CPU backward
        spconv_ops.get_current_stream = lambda: 0
        torch.Tensor.cuda = lambda self, *args, **kwargs: self  # OpenPCDet moves tensors with .cuda()
    for sub in PACKAGES:
        name = "pcdet" + ("." + sub if sub else "")
        package = _module(name, __all__={}, __package__=name)
        package.__path__ = [str(root.joinpath("pcdet", *sub.split(".")))] if sub else [str(root / "pcdet")]
        sys.modules[name] = package
    for name in OPS:
        sys.modules["pcdet.ops" + name] = importlib.import_module("pcdet_trail.ops" + name)
    sys.modules["pcdet.models.detectors"].build_detector = _build_detector
    sys.modules["SharedArray"] = _module("SharedArray")
    skimage_io, skimage_transform = _module("skimage.io", imread=_imread), _module("skimage.transform")
    sys.modules["skimage"] = _module("skimage", io=skimage_io, transform=skimage_transform)
    sys.modules["skimage.io"], sys.modules["skimage.transform"] = skimage_io, skimage_transform
    sys.modules.setdefault("torchvision", _module("torchvision"))
    for package, entries in REGISTRIES.items():
        for module, cls in entries:
            loaded = importlib.import_module(f"pcdet.{package}.{module}")
            sys.modules[f"pcdet.{package}"].__all__[cls] = getattr(loaded, cls)
    models = sys.modules["pcdet.models"]
    init = root / "pcdet" / "models" / "__init__.py"
    exec(compile(init.read_text(), str(init), "exec"), models.__dict__)  # build_network, model_fn_decorator
    sys.path.insert(0, str(root / "tools"))
    return types.SimpleNamespace(
        root=root, models=models, detectors=sys.modules["pcdet.models.detectors"],
        datasets=sys.modules["pcdet.datasets"],
        train_utils=importlib.import_module("train_utils.train_utils"),
        optimization=importlib.import_module("train_utils.optimization"))


STUBBED = ("SharedArray", "skimage", "skimage.io", "skimage.transform", "torchvision", "test")


def _is_openpcdet_module(name: str, module, root: Path) -> bool:
    if name.split(".")[0] in ("pcdet", "train_utils") or name in STUBBED:
        return True
    filename = getattr(module, "__file__", None) or ""
    return filename.startswith(str(root))


@contextlib.contextmanager
def openpcdet_installed(root: str = OPENPCDET_ROOT) -> Iterator[types.SimpleNamespace]:
    """OpenPCDet's python code importable as `pcdet` (see the module docstring); undone on exit."""
    import spconv.pytorch.ops as spconv_ops

    saved = dict(sys.modules), list(sys.path), torch.Tensor.cuda, spconv_ops.get_current_stream
    try:
        yield _install(Path(root))
    finally:
        modules, path, cuda, stream = saved
        for name in list(sys.modules):  # only OpenPCDet's and the stubs: numba & co. must not be imported twice
            if name not in modules and _is_openpcdet_module(name, sys.modules[name], Path(root)):
                del sys.modules[name]
        sys.modules.update({k: v for k, v in modules.items() if k in STUBBED or k.split(".")[0] == "pcdet"})
        sys.path[:] = path
        torch.Tensor.cuda = cuda
        spconv_ops.get_current_stream = stream
