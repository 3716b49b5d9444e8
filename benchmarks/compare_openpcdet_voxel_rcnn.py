"""Compare pcdet-trail's Voxel R-CNN and the CenterHead-RPN two-stage models with OpenPCDet's own model code,
module by module.

    python benchmarks/compare_openpcdet_voxel_rcnn.py --openpcdet /path/to/OpenPCDet \
        [--cfg_file cfgs/kitti_models/voxel_rcnn_car.yaml] [--frames 2] [--points 20000] [--modes eval train]

The cfgs: OpenPCDet's `kitti_models/voxel_rcnn_car.yaml` (VoxelRCNN: MeanVFE, AnchorHeadSingle, VoxelRCNNHead),
`waymo_models/pv_rcnn_with_centerhead_rpn.yaml` (PVRCNN with a CenterHead RPN) and
`waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml` (VoxelRCNN: DynMeanVFE, CenterHead, VoxelRCNNHead),
read from the checkout's `tools/cfgs/` (else ours, which are copies), or any `--cfg_file` (the `_tiny` ones).

OpenPCDet's detector files (`detectors/voxel_rcnn.py`, `pv_rcnn.py`, `detector3d_template.py`) and module files
(`vfe/mean_vfe.py`, `vfe/dynamic_mean_vfe.py`, `spconv_backbone.py`, `height_compression.py`,
`voxel_set_abstraction.py`, `base_bev_backbone.py`, `anchor_head_single.py`, `center_head.py`,
`point_head_simple.py`, `pvrcnn_head.py`, `voxelrcnn_head.py`, `roi_head_template.py`, the target assigners,
`model_nms_utils.py`, `centernet_utils.py`, `utils/`) are imported from the checkout as
`compare_openpcdet_pvrcnn.install_openpcdet` does (bare packages, the real spconv 2.3.8 CPU build for the sparse
backbone). Voxel R-CNN's pooling runs OpenPCDet's own `pointnet2_stack/voxel_pool_modules.py` and
`voxel_query_utils.py`: only their compiled kernel `pointnet2_stack_cuda.voxel_query_wrapper` is replaced, by
ours (`pcdet_trail.ops.pointnet2.voxel_query`), and `torch_scatter.scatter_mean` (DynMeanVFE) by our op's
arithmetic (`scatter_mean_shim`); the other `pcdet.ops.*` modules are ours, as in the PV-RCNN comparison. Our
random weights and BN statistics are copied into OpenPCDet's model with `load_state_dict(strict=True)`, and
both get the same frames.

* eval: every batch_dict tensor after every module (OpenPCDet's sparse tensors put into our site order), the
  pred_dicts and the recall counters;
* train (numpy and torch seeded alike before each module): every batch_dict tensor after every module, the
  heads' forward_ret_dicts, every tb_dict loss, the total loss and every parameter gradient;
* train_rois (anchor-head cfgs only; a CenterHead RPN writes its own rois in training): the same with given
  RoIs (jittered gt boxes + random boxes), so that foreground RoIs and the box losses are exercised.

Pass: relative L2 ||ours - theirs|| / ||theirs|| <= 1e-4 for float tensors, equality for integer/bool ones.
Everything runs at 1 thread (spconv's CPU rulebook is racy with several). Exit status 1 on a mismatch.
"""
from __future__ import annotations

import argparse
import copy
import importlib
import os
import sys
import types
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from easydict import EasyDict

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import compare_openpcdet_pvrcnn as pvrcnn_compare  # noqa: E402
from bench_second import kitti_like_points, voxelize  # noqa: E402
from compare_openpcdet_pointrcnn import (  # noqa: E402
    clone_batch, given_rois, randomize_, snapshot, tensor_row, uninstall_openpcdet)
from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402

REL_TOL = pvrcnn_compare.REL_TOL
ZERO_GRAD = 1e-6  # |grad| / max |grad| below which a gradient that is 0 in exact arithmetic counts as 0
Row = Tuple[str, float, bool]
CFG_FILES = ['kitti_models/voxel_rcnn_car.yaml', 'waymo_models/pv_rcnn_with_centerhead_rpn.yaml',
             'waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml']
STACK = 'pcdet.ops.pointnet2.pointnet2_stack'
EXTRA_REGISTRIES = {  # OpenPCDet registry package -> (cfg NAME, module file, class)
    'pcdet.models.backbones_3d.vfe': [('DynMeanVFE', 'pcdet.models.backbones_3d.vfe.dynamic_mean_vfe',
                                       'DynamicMeanVFE')],
    'pcdet.models.dense_heads': [('CenterHead', 'pcdet.models.dense_heads.center_head', 'CenterHead')],
    'pcdet.models.roi_heads': [('VoxelRCNNHead', 'pcdet.models.roi_heads.voxelrcnn_head', 'VoxelRCNNHead')],
}
DETECTORS = {'VoxelRCNN': 'pcdet.models.detectors.voxel_rcnn', 'PVRCNN': 'pcdet.models.detectors.pv_rcnn'}


# ------------------------------------------------------------------------------------- OpenPCDet import
def scatter_mean_shim() -> types.ModuleType:
    """`torch_scatter` with the one function DynamicMeanVFE calls, scatter-mean along dim 0, in the arithmetic of
    our op (`pcdet_trail.ops.dynamic_voxel`: float64 sums divided by the count, then rounded), as every other
    compiled op here is ours. torch_scatter's float32 sums differ from it by float32 rounding (relative L2
    ~1e-8 on the voxel features), which BatchNorm in training mode amplifies to ~1e-3 in the gradients."""
    module = types.ModuleType('torch_scatter')

    def scatter_mean(src: torch.Tensor, index: torch.Tensor, dim: int = 0) -> torch.Tensor:
        if dim != 0:
            raise NotImplementedError('the shim only reduces along dim 0')
        size = int(index.max()) + 1 if index.numel() else 0
        sums = torch.zeros((size,) + tuple(src.shape[1:]), dtype=torch.float64, device=src.device)
        sums.index_add_(0, index, src.double())
        counts = torch.bincount(index, minlength=size).clamp(min=1).double()
        return (sums / counts.view(-1, *([1] * (src.dim() - 1)))).to(src.dtype)

    module.scatter_mean = scatter_mean
    return module


def kernel_shim() -> types.ModuleType:
    """`pointnet2_stack_cuda` with `voxel_query_wrapper` run by our kernel (OpenPCDet's argument order)."""
    from pcdet_trail.ops.pointnet2 import voxel_query
    module = types.ModuleType(STACK + '.pointnet2_stack_cuda')

    def voxel_query_wrapper(m, size_z, size_y, size_x, nsample, radius, z_range, y_range, x_range, new_xyz, xyz,
                            new_coords, point_indices, idx):
        idx.copy_(voxel_query.voxel_query((z_range, y_range, x_range), radius, nsample, xyz, new_xyz, new_coords,
                                          point_indices))
        return 1

    module.voxel_query_wrapper = voxel_query_wrapper
    return module


def _cpu_int_tensor_torch() -> types.ModuleType:
    """A `torch` for OpenPCDet's voxel_query_utils on a CPU-only build: `torch.cuda.IntTensor(M, n)` -> CPU int32."""
    proxy = types.ModuleType('torch_with_cpu_int_tensor')
    proxy.__dict__.update(torch.__dict__)
    proxy.cuda = types.SimpleNamespace(IntTensor=lambda *shape: torch.zeros(*shape, dtype=torch.int32))
    return proxy


def install_voxel_pool_ops(openpcdet_dir: Path) -> None:
    """OpenPCDet's own voxel_query_utils / voxel_pool_modules in a bare `pointnet2_stack` package whose
    pointnet2_utils / pointnet2_modules are ours and whose CUDA extension is `kernel_shim()`."""
    ours = importlib.import_module('pcdet_trail.ops.pointnet2.pointnet2_stack')
    package = types.ModuleType(STACK)
    package.__path__ = [str(Path(openpcdet_dir) / 'pcdet' / 'ops' / 'pointnet2' / 'pointnet2_stack')]
    for name in ('pointnet2_utils', 'pointnet2_modules'):
        setattr(package, name, importlib.import_module(f'{ours.__name__}.{name}'))
    package.pointnet2_stack_cuda = kernel_shim()
    sys.modules[STACK] = package
    sys.modules[STACK + '.pointnet2_stack_cuda'] = package.pointnet2_stack_cuda
    theirs = importlib.import_module(STACK + '.voxel_query_utils')
    if not torch.cuda.is_available():
        theirs.torch = _cpu_int_tensor_torch()
    importlib.import_module(STACK + '.voxel_pool_modules')


def install_openpcdet(openpcdet_dir: Path) -> Dict[str, type]:
    """Import OpenPCDet's model code for the three cfgs; returns {'VoxelRCNN': cls, 'PVRCNN': cls}.
    Undo with `uninstall_openpcdet(saved)` where `saved = snapshot()` was taken before."""
    root = Path(openpcdet_dir) / 'pcdet'
    if not (root / 'models' / 'roi_heads' / 'voxelrcnn_head.py').is_file():
        raise FileNotFoundError(f"{openpcdet_dir}: not an OpenPCDet checkout (pcdet/models/roi_heads/voxelrcnn_head.py "
                                f"missing)")
    pvrcnn_compare.install_openpcdet(openpcdet_dir)
    sys.modules['torch_scatter'] = scatter_mean_shim()
    install_voxel_pool_ops(openpcdet_dir)
    for package, entries in EXTRA_REGISTRIES.items():
        for cfg_name, module, cls in entries:
            sys.modules[package].__all__[cfg_name] = getattr(importlib.import_module(module), cls)
    return {name: getattr(importlib.import_module(module), name) for name, module in DETECTORS.items()}


# ---------------------------------------------------------------------------------------------- inputs
def load_cfg(cfg_file: str, openpcdet_dir: Optional[Path] = None) -> EasyDict:
    """A cfg by path, or by its name under cfgs/ (OpenPCDet's own file when the checkout has it)."""
    path = Path(cfg_file)
    if not path.is_file():
        theirs = Path(openpcdet_dir) / 'tools' / 'cfgs' / cfg_file if openpcdet_dir else None
        path = theirs if theirs is not None and theirs.is_file() else REPO_ROOT / 'cfgs' / cfg_file
    return cfg_from_yaml_file(str(path), EasyDict())


def voxel_setup(cfg: EasyDict):
    """(voxel processor cfg or None for dynamic voxels, pcr, voxel_size, grid_size)."""
    procs = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if 'VOXEL_SIZE' in p]
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel_size = np.asarray(procs[0].VOXEL_SIZE, dtype=np.float32)
    grid = np.round((pcr[3:6] - pcr[0:3]) / voxel_size).astype(np.int64)
    hard = procs[0] if procs[0].NAME == 'transform_points_to_voxels' else None
    return hard, pcr, voxel_size, grid


def dataset_stub(cfg: EasyDict) -> types.SimpleNamespace:
    _, pcr, voxel_size, grid = voxel_setup(cfg)
    return types.SimpleNamespace(
        class_names=cfg.CLASS_NAMES, grid_size=grid, voxel_size=voxel_size.tolist(), depth_downsample_factor=None,
        point_cloud_range=pcr, point_feature_encoder=types.SimpleNamespace(
            num_point_features=len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)))


def make_batch(cfg: EasyDict, frames: int, num_points: int, seed: int, mode: str = 'test') -> dict:
    """Simulated frames as the dataloader gives them: points [bs, x, y, z, features...], voxels / voxel_coords /
    voxel_num_points unless the cfg voxelizes in the model, gt_boxes (B, 15, 8) with classes cycling 1..K."""
    hard, pcr, voxel_size, _ = voxel_setup(cfg)
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    arrays: Dict[str, list] = {k: [] for k in ('points', 'voxels', 'voxel_coords', 'voxel_num_points', 'gt_boxes')}
    for b in range(frames):
        pts, boxes = kitti_like_points(num_points, pcr, num_features, seed=seed + b)
        arrays['points'].append(np.pad(pts, ((0, 0), (1, 0)), constant_values=b))
        labels = (np.arange(len(boxes)) % len(cfg.CLASS_NAMES) + 1).astype(np.float32)
        arrays['gt_boxes'].append(np.concatenate([boxes, labels[:, None]], axis=1))
        if hard is not None:
            v, c, n = voxelize(pts, pcr, voxel_size, hard.MAX_POINTS_PER_VOXEL, hard.MAX_NUMBER_OF_VOXELS[mode])
            arrays['voxels'].append(v)
            arrays['voxel_coords'].append(np.pad(c, ((0, 0), (1, 0)), constant_values=b))
            arrays['voxel_num_points'].append(n)
    batch = {k: torch.from_numpy(np.ascontiguousarray(np.concatenate(v) if k != 'gt_boxes' else np.stack(v))).float()
             for k, v in arrays.items() if v}
    batch.update(batch_size=frames, frame_id=np.arange(frames))
    return batch


def build_pair(cfg: EasyDict, detectors: Dict[str, type], seed: int):
    from pcdet_trail.models import build_network
    dataset = dataset_stub(cfg)
    ours = build_network(copy.deepcopy(cfg.MODEL), len(cfg.CLASS_NAMES), dataset)
    theirs = detectors[cfg.MODEL.NAME](model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES),
                                       dataset=dataset)
    randomize_(ours, seed)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    return ours, theirs


# ------------------------------------------------------------------------------------------ comparison
def nested_rows(prefix: str, ours, theirs) -> List[Row]:
    """tensor_row of every leaf of nested dicts / lists / tuples (CenterHead's pred_dicts, target_dicts)."""
    if isinstance(theirs, dict) and isinstance(ours, dict):
        rows = []
        for key in sorted(set(ours) | set(theirs), key=str):
            if key not in ours or key not in theirs:
                rows.append((f'{prefix}{key} only in {"ours" if key in ours else "OpenPCDet"}', float('nan'), False))
            else:
                rows += nested_rows(f'{prefix}{key}.', ours[key], theirs[key])
        return rows
    if isinstance(theirs, (list, tuple)) and not (theirs and isinstance(theirs[0], (int, float, str))):
        if not isinstance(ours, (list, tuple)) or len(ours) != len(theirs):
            return [(f'{prefix} length differs', float('nan'), False)]
        return [row for i, (a, b) in enumerate(zip(ours, theirs)) for row in nested_rows(f'{prefix}[{i}].', a, b)]
    return [tensor_row(prefix.rstrip('.'), ours, theirs)]


def batch_rows(prefix: str, ours: dict, theirs: dict) -> List[Row]:
    skip = set(pvrcnn_compare.SPARSE_KEYS)
    return nested_rows(prefix, {k: v for k, v in ours.items() if k not in skip},
                       {k: v for k, v in theirs.items() if k not in skip})


def run_both(ours, theirs, batch: dict, label: str, seed: Optional[int] = None) -> Tuple[dict, dict, List[Row]]:
    """Module by module, ours then theirs (seeded alike in training); OpenPCDet's sparse tensors are put into
    our site order after the 3D backbone."""
    rows: List[Row] = []
    data_o, data_t = clone_batch(batch), clone_batch(batch)
    for k, (mod_o, mod_t) in enumerate(zip(ours.module_list, theirs.module_list)):
        if seed is not None:
            np.random.seed(seed + k), torch.manual_seed(seed + k)
        data_o = mod_o(data_o)
        if seed is not None:
            np.random.seed(seed + k), torch.manual_seed(seed + k)
        data_t = mod_t(data_t)
        name = f'{label}{type(mod_t).__name__}: '
        if 'encoded_spconv_tensor' in data_t and type(mod_t).__name__.startswith('VoxelBackBone'):
            rows += [(name + r[0], r[1], r[2]) for r in pvrcnn_compare.align_backbone_outputs(data_t, data_o)]
        rows += pvrcnn_compare.sparse_rows(name, data_o, data_t) if 'encoded_spconv_tensor' in data_t else []
        rows += batch_rows(name, data_o, data_t)
    return data_o, data_t, rows


def compare_eval(ours, theirs, batch: dict) -> List[Row]:
    ours.eval(), theirs.eval()
    with torch.no_grad():
        out_o, out_t, rows = run_both(ours, theirs, batch, '')
        preds_o, recall_o = ours.post_processing(out_o)
        preds_t, recall_t = theirs.post_processing(out_t)
    rows += nested_rows('pred_dicts.', preds_o, preds_t)
    rows += nested_rows('recall_dict.', recall_o, recall_t)
    return rows


def biases_before_batchnorm(model: torch.nn.Module) -> set:
    """Names of conv / linear biases that feed a BatchNorm directly (in an nn.Sequential): with batch statistics
    their gradient is 0 (the BN subtracts the batch mean), so both sides hold rounding noise only."""
    names = set()
    for prefix, module in model.named_modules():
        if isinstance(module, torch.nn.Sequential):
            for k in range(len(module) - 1):
                layer, after = module[k], module[k + 1]
                is_bn = [isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in (layer, after)]
                if getattr(layer, 'bias', None) is not None and is_bn[1] and not is_bn[0]:
                    names.add(f'{prefix}.{k}.bias' if prefix else f'{k}.bias')
    return names


def grad_rows(ours, theirs, label: str) -> List[Row]:
    """One row per parameter gradient (the worst one, then the failures). Biases before a BatchNorm (gradient 0)
    pass when both sides are below ZERO_GRAD times the largest gradient norm of the model."""
    theirs_params = dict(theirs.named_parameters())
    zero_grad = biases_before_batchnorm(ours) if ours.training else set()
    grads = {}
    for name, p in ours.named_parameters():
        g_o, g_t = p.grad, theirs_params[name].grad
        grads[name] = (g_o if g_o is not None else torch.zeros_like(p), g_t if g_t is not None else torch.zeros_like(p))
    scale = max([float(g_t.norm()) for _, g_t in grads.values()] + [1e-30])
    rows, noise = [], []
    for name, (g_o, g_t) in grads.items():
        if name in zero_grad:
            worst = max(float(g_o.norm()), float(g_t.norm())) / scale
            noise.append((f'{label}grad {name} (bias before BN: |g| / max |g|)', worst, worst <= ZERO_GRAD))
        else:
            rows.append(tensor_row(f'{label}grad {name}', g_o, g_t))
    worst = max(rows, key=lambda r: (not r[2], r[1] if r[1] == r[1] else float('inf')))
    summary_rows = [(f'{label}{len(rows)} param grads, worst: {worst[0]}', worst[1], all(r[2] for r in rows))]
    if noise:
        worst_noise = max(noise, key=lambda r: r[1])
        summary_rows.append((f'{label}{len(noise)} biases before BN, largest |g| / max |g|: {worst_noise[0]}',
                             worst_noise[1], all(r[2] for r in noise)))
    return summary_rows + [r for r in rows + noise if not r[2]]


def heads_snapshot(model) -> Dict[str, object]:
    """The heads' forward_ret_dicts with their containers copied (OpenPCDet's CenterHead.get_loss replaces
    pred_dicts[i]['hm'] by its sigmoid in place)."""
    def copy_containers(node):
        if isinstance(node, dict):
            return {k: copy_containers(v) for k, v in node.items()}
        if isinstance(node, (list, tuple)):
            return type(node)(copy_containers(v) for v in node)
        return node
    return {head: copy_containers(getattr(model, head).forward_ret_dict)
            for head in ('dense_head', 'point_head', 'roi_head') if getattr(model, head, None) is not None}


class PoolCapture:
    """Records the inputs and the output gradient of our VoxelRCNNHead's pooling layers during a training step,
    for `pool_referee`."""

    def __init__(self, model):
        self.calls: Dict[int, dict] = {}
        self.handles = []
        layers = getattr(getattr(model, 'roi_head', None), 'roi_grid_pool_layers', None) or []
        for k, layer in enumerate(layers):
            self.handles.append(layer.register_forward_hook(self._hook(k), with_kwargs=True))

    def _hook(self, k: int):
        def hook(module, args, kwargs, output):
            record = {'kwargs': {n: (v.detach().clone() if torch.is_tensor(v) else v) for n, v in kwargs.items()}}
            self.calls[k] = record
            if output.requires_grad:
                output.register_hook(lambda grad: record.__setitem__('grad', grad.detach().clone()))
        return hook

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


def _layer_grads(layer: torch.nn.Module, record: dict, dtype: torch.dtype) -> Dict[str, torch.Tensor]:
    """Parameter gradients of a copy of `layer` (train mode) in `dtype` on the recorded inputs and output gradient."""
    copy_ = copy.deepcopy(layer).to(dtype).train()
    kwargs = {n: (v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v)
              for n, v in record['kwargs'].items()}
    (copy_(**kwargs) * record['grad'].to(dtype)).sum().backward()
    return {n: p.grad.double() for n, p in copy_.named_parameters()}


def pool_referee(ours, theirs, capture: PoolCapture, label: str) -> Dict[str, Row]:
    """For each parameter of each pooling layer: how far our layer's and OpenPCDet's layer's float32 gradients are
    from the float64 gradient of our layer, all three on the inputs and output gradient recorded in our run.
    {parameter name: row (relative L2 of ours, ok = ours at least as close as OpenPCDet's or within REL_TOL / 10)}."""
    rows = {}
    for k, record in sorted(capture.calls.items()):
        if 'grad' not in record:
            continue
        exact = _layer_grads(ours.roi_head.roi_grid_pool_layers[k], record, torch.float64)
        ours32 = _layer_grads(ours.roi_head.roi_grid_pool_layers[k], record, torch.float32)
        theirs32 = _layer_grads(theirs.roi_head.roi_grid_pool_layers[k], record, torch.float32)
        for name, g64 in exact.items():
            scale = g64.norm().clamp_min(1e-30)
            err_o, err_t = float((ours32[name] - g64).norm() / scale), float((theirs32[name] - g64).norm() / scale)
            full = f'roi_head.roi_grid_pool_layers.{k}.{name}'
            rows[full] = (f'{label}float64 referee {full}: ours {err_o:.1e}, OpenPCDet {err_t:.1e} from float64',
                          err_o, err_o <= err_t or err_o <= REL_TOL / 10)
    return rows


def compare_train(ours, theirs, batch: dict, seed: int, label: str) -> List[Row]:
    """A seeded training step of both models. A pooling-layer gradient beyond the tolerance passes when the float64
    referee (`pool_referee`) finds ours at least as close to the float64 value as OpenPCDet's: its weight
    gradients sum ~10^6 (centre, neighbour) rows with strong cancellation, where float32 rounding differs."""
    ours.train(), theirs.train()
    for model in (ours, theirs):
        model.zero_grad(set_to_none=True)
    capture = PoolCapture(ours)
    try:
        _, _, rows = run_both(ours, theirs, batch, label, seed=seed)
        rets_o, rets_t = heads_snapshot(ours), heads_snapshot(theirs)
        loss_o, tb_o, _ = ours.get_training_loss()
        loss_t, tb_t, _ = theirs.get_training_loss()
        loss_o.backward()
        loss_t.backward()
    finally:
        capture.remove()
    for head, ret_t in rets_t.items():
        rows += nested_rows(f'{label}{head}.forward_ret_dict.', rets_o[head], ret_t)
    rows += [tensor_row(f'{label}tb_dict.{k}', torch.tensor(float(tb_o.get(k, float('nan')))),
                        torch.tensor(float(tb_t[k]))) for k in tb_t]
    rows.append(tensor_row(f'{label}loss', loss_o, loss_t))
    grads = grad_rows(ours, theirs, label)
    failing = [r for r in grads[1:] if not r[2] and 'roi_grid_pool_layers' in r[0]]
    if not failing:
        return rows + grads
    referee = pool_referee(ours, theirs, capture, label)
    settled = []
    for row in failing:
        name = row[0].split('grad ', 1)[1].split(' ')[0]
        if name in referee:
            rows.append(referee[name])
            if referee[name][2]:
                settled.append(row)
    remaining = [r for r in grads[1:] if not r[2] and r not in settled]
    head = grads[0]
    if not remaining and not head[2]:  # every failure is float32 rounding where ours is the closer one
        head = (head[0] + f' ({len(settled)} settled by the float64 referee)', head[1], True)
    return rows + [head] + [r for r in grads[1:] if r not in settled]


def compare_all(openpcdet_dir: Path, cfg: EasyDict, frames: int, num_points: int, seed: int,
                modes=('eval', 'train', 'train_rois')) -> List[Row]:
    detectors = install_openpcdet(openpcdet_dir)
    ours, theirs = build_pair(cfg, detectors, seed)
    rows: List[Row] = []
    if 'eval' in modes:
        rows += [(f'eval  {n}', r, ok) for n, r, ok in compare_eval(ours, theirs, make_batch(
            cfg, frames, num_points, seed, mode='test'))]
    train_batch = make_batch(cfg, frames, num_points, seed, mode='train')
    if 'train' in modes:
        rows += [(f'train {n}', r, ok) for n, r, ok in compare_train(ours, theirs, train_batch, seed, '')]
    if 'train_rois' in modes and cfg.MODEL.DENSE_HEAD.NAME != 'CenterHead':
        rows += [(f'train {n}', r, ok) for n, r, ok in compare_train(
            ours, theirs, given_rois(train_batch, 64, seed), seed, '[given rois] ')]
    return rows


def summary(rows: List[Row]) -> Tuple[bool, float, str]:
    """(all equal, the largest float relative L2, its row)."""
    floats = [r for r in rows if r[1] == r[1] and 'exact' not in r[0] and 'sites' not in r[0]]
    worst = max(floats, key=lambda r: r[1]) if floats else ('-', 0.0, True)
    return all(bool(r[2]) for r in rows), worst[1], worst[0]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--openpcdet', type=Path, default=os.environ.get('OPENPCDET_ROOT'),
                        help='OpenPCDet checkout (folder holding pcdet/); default $OPENPCDET_ROOT')
    parser.add_argument('--cfg_file', nargs='+', default=CFG_FILES,
                        help='cfg paths, or names under cfgs/ (default: the three OpenPCDet cfgs)')
    parser.add_argument('--frames', type=int, default=2)
    parser.add_argument('--points', type=int, default=20000, help='points per frame')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--modes', nargs='+', default=['eval', 'train', 'train_rois'])
    parser.add_argument('--verbose', action='store_true', help='print every row, not only failures + summary')
    args = parser.parse_args()
    if args.openpcdet is None:
        parser.error('--openpcdet (or OPENPCDET_ROOT) is required')
    torch.set_num_threads(1)  # spconv's CPU rulebook is racy with several threads
    import spconv.pytorch  # noqa: F401  (before the snapshots: its extension cannot be imported twice)
    all_ok = True
    for cfg_file in args.cfg_file:
        saved = snapshot()
        try:
            rows = compare_all(args.openpcdet.resolve(), load_cfg(cfg_file, args.openpcdet), args.frames,
                               args.points, args.seed, args.modes)
        except FileNotFoundError as error:
            parser.error(str(error))
        finally:
            uninstall_openpcdet(saved)
        ok, worst, where = summary(rows)
        all_ok &= ok
        print(f'\n== {cfg_file}: {args.frames} frames x {args.points} points, modes {" ".join(args.modes)}; '
              f'torch {torch.__version__}; tolerance relative L2 <= {REL_TOL:g} (floats), exact (integers/bools)')
        for name, rel, row_ok in rows:
            if args.verbose or not row_ok or any(word in name for word in ('pred_dicts', 'loss', 'param grads',
                                                                            'referee')):
                print(f'{name[:110]:110s} {rel:10.2e}  {"yes" if row_ok else "NO"}')
        print(f'{len(rows)} comparisons; {"ALL EQUAL" if ok else "MISMATCH"}; '
              f'max relative L2 {worst:.2e} ({where[:90]})')
    return 0 if all_ok else 1


if __name__ == '__main__':
    sys.exit(main())
