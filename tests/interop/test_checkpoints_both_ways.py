"""Checkpoints both ways with OpenPCDet's own code (optional: OPENPCDET_ROOT, spconv).

For SECOND, CenterPoint, PointRCNN and PV-RCNN (the project's tiny cfgs: same modules and key names as the
full ones, smaller shapes; PV-RCNN on a smaller x/y range), with OpenPCDet's detector classes built by its `build_network` from the same cfg
(its python files on this project's ops and the real spconv, tests/openpcdet_stub.py):

* project -> OpenPCDet: a checkpoint written by `pcdet_trail.utils.checkpoint` (`checkpoint_state` +
  `save_checkpoint`, as scripts/train.py writes it, optimizer state included) loads into OpenPCDet's model with
  its `load_params_from_file` (every key loaded) and with a strict `load_state_dict`;
* OpenPCDet -> project: a checkpoint written by OpenPCDet's `tools/train_utils` (`checkpoint_state` +
  `save_checkpoint`, its adam_onecycle optimizer state after a scheduler step: numpy scalars) is refused by a
  plain weights-only load, loads here with `allow_numpy_scalars=True` (`--allow_numpy_scalars`) through
  `load_params_from_file` and strictly;
and each pair of models gives the same eval-mode predictions on the same batch: pred_boxes / pred_scores to
1e-4 (max abs), pred_labels equal. spconv and this project may list sparse sites in another order; PV-RCNN's
set abstraction keeps the first neighbours in storage order, so OpenPCDet's sparse tensors are permuted into
ours after the 3D backbone (same site set asserted), as benchmarks/compare_openpcdet_pvrcnn.py does.
"""
from __future__ import annotations

import copy
import logging
import sys
import types
from pathlib import Path
from typing import Dict, Tuple

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models import build_network, detectors
from pcdet_trail.utils import checkpoint as ckpt_io
from pcdet_trail.utils.errors import CheckpointError

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "benchmarks"))
from openpcdet_stub import HAVE_OPENPCDET, SKIP_REASON, openpcdet_installed  # noqa: E402

CFGS = {"SECONDNet": "kitti_models/second_tiny.yaml", "CenterPoint": "waymo_models/centerpoint_tiny.yaml",
        "PointRCNN": "kitti_models/pointrcnn_tiny.yaml", "PVRCNN": "kitti_models/pv_rcnn_tiny.yaml"}
NAMES = [n for n in CFGS if n in detectors.__all__ and (REPO / "cfgs" / CFGS[n]).is_file()]
TOL = 1e-4
LOGGER = logging.getLogger("tests.interop.checkpoints")

pytestmark = [pytest.mark.skipif(not HAVE_OPENPCDET, reason=SKIP_REASON)]


# PV-RCNN on a 25.6 m x 25.6 m part of KITTI's range (x/y extent changes no weight shape; z is kept)
SMALL_RANGE = {"PVRCNN": [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]}


def _cfg(name: str) -> EasyDict:
    cfg = cfg_from_yaml_file(REPO / "cfgs" / CFGS[name], EasyDict())
    if name in SMALL_RANGE:
        cfg.DATA_CONFIG.POINT_CLOUD_RANGE = SMALL_RANGE[name]
    if name == "PVRCNN":  # fewer keypoints and RoIs (no weight shape changes)
        cfg.MODEL.PFE.NUM_KEYPOINTS = 256
        cfg.MODEL.ROI_HEAD.NMS_CONFIG.TEST.NMS_POST_MAXSIZE = 32
    return cfg


def _voxel_proc(cfg: EasyDict):
    procs = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == "transform_points_to_voxels"]
    return procs[0] if procs else None


def _dataset_stub(cfg: EasyDict) -> types.SimpleNamespace:
    """What both `Detector3DTemplate.build_networks` read from a dataset."""
    proc, pcr = _voxel_proc(cfg), np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel = np.asarray(proc.VOXEL_SIZE, dtype=np.float32) if proc else None
    return types.SimpleNamespace(
        class_names=cfg.CLASS_NAMES, point_cloud_range=pcr, depth_downsample_factor=None,
        grid_size=np.round((pcr[3:6] - pcr[0:3]) / voxel).astype(np.int64) if proc else None,
        voxel_size=voxel.tolist() if proc else None, point_feature_encoder=types.SimpleNamespace(
            num_point_features=len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)))


def _batch(cfg: EasyDict, frames: int = 2, seed: int = 0) -> dict:
    """Simulated frames as the dataloader + load_data_to_gpu give them (points, voxels for voxel models)."""
    from bench_second import kitti_like_points, voxelize

    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    proc = _voxel_proc(cfg)
    sample = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == "sample_points"]
    arrays: Dict[str, list] = {"points": [], "voxels": [], "voxel_coords": [], "voxel_num_points": []}
    for b in range(frames):
        pts, _ = kitti_like_points(6000, pcr, num_features, seed=seed + b)
        if sample:  # PointRCNN: a fixed number of points per frame
            pts = pts[:sample[0].NUM_POINTS["test"]]
        arrays["points"].append(np.pad(pts, ((0, 0), (1, 0)), constant_values=b))
        if proc is not None:
            v, c, n = voxelize(pts, pcr, np.asarray(proc.VOXEL_SIZE, np.float32), proc.MAX_POINTS_PER_VOXEL,
                               proc.MAX_NUMBER_OF_VOXELS["test"])
            arrays["voxels"].append(v)
            arrays["voxel_coords"].append(np.pad(c, ((0, 0), (1, 0)), constant_values=b))
            arrays["voxel_num_points"].append(n)
    batch = {k: torch.from_numpy(np.concatenate(v)).float() for k, v in arrays.items() if v}
    batch.update(batch_size=frames, frame_id=np.arange(frames))
    return batch


def _randomize_(model: torch.nn.Module, seed: int) -> None:
    """Random weights (fan-in scaled) and BN statistics, so eval mode exercises every parameter."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in model.state_dict().items():
            if not tensor.is_floating_point():
                continue
            if name.endswith("running_var") or (tensor.dim() == 1 and name.endswith("weight")):
                tensor.copy_(torch.rand(tensor.shape, generator=gen) + 0.5)
            elif tensor.dim() <= 1:
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * 0.1)
            else:
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * (2.0 / tensor[0].numel()) ** 0.5)


def _spconv_eval(model: torch.nn.Module) -> None:
    """eval(); spconv's CPU build runs biased sparse convs only with their training flag on (it then adds the
    bias after the conv: the same arithmetic), so those modules keep it. Their BatchNorms stay in eval mode."""
    model.eval()
    if not torch.cuda.is_available():
        import spconv.pytorch as spconv
        for module in model.modules():
            if isinstance(module, spconv.conv.SparseConvolution) and module.bias is not None:
                module.train()


def _predict(ours: torch.nn.Module, theirs: torch.nn.Module, batch: dict) -> Tuple[list, list]:
    """Eval-mode pred_dicts of both models on copies of `batch`, module by module (OpenPCDet's sparse sites
    permuted into ours after its 3D backbone)."""
    from compare_openpcdet_pvrcnn import align_backbone_outputs

    ours.eval(), _spconv_eval(theirs)
    data_o = {k: (v.clone() if torch.is_tensor(v) else copy.deepcopy(v)) for k, v in batch.items()}
    data_t = {k: (v.clone() if torch.is_tensor(v) else copy.deepcopy(v)) for k, v in batch.items()}
    with torch.no_grad():
        for mod_o, mod_t in zip(ours.module_list, theirs.module_list):
            data_o, data_t = mod_o(data_o), mod_t(data_t)
            if "encoded_spconv_tensor" in data_t and type(mod_t).__name__.startswith("Voxel"):
                rows = align_backbone_outputs(data_t, data_o)
                assert all(ok for _, _, ok in rows), rows  # same sparse sites
        return ours.post_processing(data_o)[0], theirs.post_processing(data_t)[0]


def _max_diffs(preds_o: list, preds_t: list) -> Dict[str, float]:
    assert len(preds_o) == len(preds_t)
    diffs = {"boxes": 0.0, "scores": 0.0, "num": 0}
    for po, pt in zip(preds_o, preds_t):
        assert po["pred_boxes"].shape == pt["pred_boxes"].shape, (po["pred_boxes"].shape, pt["pred_boxes"].shape)
        assert torch.equal(po["pred_labels"].long(), pt["pred_labels"].long())
        if len(pt["pred_boxes"]):
            diffs["boxes"] = max(diffs["boxes"], (po["pred_boxes"] - pt["pred_boxes"]).abs().max().item())
            diffs["scores"] = max(diffs["scores"], (po["pred_scores"] - pt["pred_scores"]).abs().max().item())
        diffs["num"] += len(pt["pred_boxes"])
    return diffs


def _check_same_predictions(name: str, ours, theirs, direction: str) -> None:
    diffs = _max_diffs(*_predict(ours, theirs, _batch(_cfg(name))))
    print(f"{direction} {name}: {diffs['num']} boxes, max |d box| {diffs['boxes']:.2e}, "
          f"max |d score| {diffs['scores']:.2e}")
    assert diffs["num"] > 0, "no predictions to compare (random weights predicted nothing)"
    assert diffs["boxes"] <= TOL and diffs["scores"] <= TOL, diffs


class _Records(logging.Handler):
    def __init__(self):
        super().__init__()
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def _with_records(fn, **kwargs):
    records = _Records()
    LOGGER.addHandler(records)
    LOGGER.setLevel(logging.INFO)
    try:
        fn(logger=LOGGER, **kwargs)
    finally:
        LOGGER.removeHandler(records)
    return records.lines


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # spconv's CPU rulebook is racy with several threads
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("name", NAMES)
def test_project_checkpoint_loads_into_openpcdet(name, tmp_path, one_thread):
    pytest.importorskip("spconv.pytorch", reason="OpenPCDet's sparse backbones need spconv")
    from pcdet_trail.engine.optimization import build_optimizer

    cfg = _cfg(name)
    ours = build_network(copy.deepcopy(cfg.MODEL), len(cfg.CLASS_NAMES), _dataset_stub(cfg))
    _randomize_(ours, seed=1)
    optimizer = build_optimizer(ours, cfg.OPTIMIZATION)
    path = ckpt_io.save_checkpoint(ckpt_io.checkpoint_state(ours, optimizer, epoch=3, it=42), tmp_path / "ours")
    with openpcdet_installed() as pc:
        theirs = pc.models.build_network(model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES),
                                         dataset=_dataset_stub(cfg))
        lines = _with_records(theirs.load_params_from_file, filename=str(path), to_cpu=True)
        total = len(theirs.state_dict())
        assert f"==> Done (loaded {total}/{total})" in lines, lines
        strict = pc.models.build_network(model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES),
                                         dataset=_dataset_stub(cfg))
        strict.load_state_dict(torch.load(path, map_location="cpu", weights_only=True)["model_state"], strict=True)
        for key, value in theirs.state_dict().items():
            assert torch.equal(value, strict.state_dict()[key]), key
        _check_same_predictions(name, ours, theirs, "project -> OpenPCDet")


@pytest.mark.parametrize("name", NAMES)
def test_openpcdet_checkpoint_loads_here(name, tmp_path, one_thread):
    pytest.importorskip("spconv.pytorch", reason="OpenPCDet's sparse backbones need spconv")
    cfg = _cfg(name)
    with openpcdet_installed() as pc:
        theirs = pc.models.build_network(model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES),
                                         dataset=_dataset_stub(cfg))
        _randomize_(theirs, seed=2)
        optim_cfg = copy.deepcopy(cfg.OPTIMIZATION)
        optimizer = pc.optimization.build_optimizer(theirs, optim_cfg)
        scheduler, _ = pc.optimization.build_scheduler(optimizer, total_iters_each_epoch=20, total_epochs=1,
                                                       last_epoch=-1, optim_cfg=optim_cfg)
        scheduler.step(5, 0)  # as train_one_epoch does: the learning rate / momentum become numpy scalars
        filename = tmp_path / "openpcdet"
        pc.train_utils.save_checkpoint(pc.train_utils.checkpoint_state(theirs, optimizer, 3, 42), filename=filename)
        path = Path(str(filename) + ".pth")
        with pytest.raises(CheckpointError, match="numpy scalars"):
            ckpt_io.load_checkpoint(path)
        ours = build_network(copy.deepcopy(cfg.MODEL), len(cfg.CLASS_NAMES), _dataset_stub(cfg))
        lines = _with_records(ours.load_params_from_file, filename=path, to_cpu=True, allow_numpy_scalars=True)
        assert not [line for line in lines if "Not updated" in line], lines
        strict = build_network(copy.deepcopy(cfg.MODEL), len(cfg.CLASS_NAMES), _dataset_stub(cfg))
        state = ckpt_io.load_checkpoint(path, allow_numpy_scalars=True)["model_state"]
        strict.load_state_dict(state, strict=True)
        for key, value in ours.state_dict().items():
            assert torch.equal(value, strict.state_dict()[key]), key
        _check_same_predictions(name, ours, theirs, "OpenPCDet -> project")
