"""Compare pcdet-trail's PV-RCNN with OpenPCDet's own model code, module by module.

    python benchmarks/compare_openpcdet_pvrcnn.py --openpcdet /path/to/OpenPCDet [--frames 2] [--points 20000]

OpenPCDet's PV-RCNN (`pcdet/models/detectors/pv_rcnn.py` + `detector3d_template.py`, `backbones_3d/vfe/mean_vfe.py`,
`backbones_3d/spconv_backbone.py`, `backbones_2d/map_to_bev/height_compression.py`,
`backbones_3d/pfe/voxel_set_abstraction.py`, `backbones_2d/base_bev_backbone.py`,
`dense_heads/anchor_head_single.py`, `dense_heads/point_head_simple.py`, `roi_heads/pvrcnn_head.py`,
`roi_head_template.py`, `target_assigner/proposal_target_layer.py`, `model_utils/model_nms_utils.py` and its
`utils/`) is imported from the checkout with its package `__init__` files replaced by bare packages and every
`pcdet.ops.*` module pointed at `pcdet_trail.ops` (the ops are shared; the model code is what is compared).
Its sparse backbone runs on the real `spconv.pytorch` (2.3.8 CPU build), ours on `pcdet_trail.ops.spconv`.
Both models are built from OpenPCDet's own `kitti_models/pv_rcnn.yaml` (as shipped in /work/shared/reference,
else ours); our random weights and BN statistics are copied into OpenPCDet's with `load_state_dict(strict=True)`
and both get the same voxelized KITTI-size frames.

spconv and our sparse convolution may list the same output sites in a different order; the ball queries of the
set abstraction keep the first NSAMPLE neighbours in storage order, so after the 3D backbone OpenPCDet's sparse
tensors are permuted into our site order (same sites and the same values checked first, the permutation is
differentiable). Nothing else is shared between the two runs.

* eval: every batch_dict tensor after every module, then the pred_dicts and recall counters;
* train (numpy and torch seeded alike before each model, so RoI sampling and dropout draw the same): every
  batch_dict tensor after every module, the heads' forward_ret_dicts, every tb_dict loss, the total loss and
  the gradient of every parameter;
* train with given RoIs (jittered gt boxes + random boxes): the same, so that foreground RoIs, the box
  regression and the corner loss are exercised although random weights propose nothing near a car.

Pass: relative L2 ||ours - theirs|| / ||theirs|| <= 1e-4 for float tensors, equality for integer/bool ones.
spconv's CPU rulebook is racy with several threads, so everything runs at 1 thread. Exit status 1 on a mismatch.
"""
from __future__ import annotations

import argparse
import copy
import importlib
import os
import sys
import types
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import torch
from easydict import EasyDict

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_second import kitti_like_points, patch_spconv_cpu_backward, voxelize  # noqa: E402
from compare_openpcdet_pointrcnn import (  # noqa: E402  (shared comparison helpers)
    OPS, PACKAGES, clone_batch, dict_rows, given_rois, randomize_, snapshot, tensor_row, uninstall_openpcdet)
from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402

REFERENCE_CFG = Path('/work/shared/reference/openpcdet_cfgs/kitti_models/pv_rcnn.yaml')
OUR_CFG = REPO_ROOT / 'cfgs' / 'kitti_models' / 'pv_rcnn.yaml'
REL_TOL = 1e-4
Row = Tuple[str, float, bool]
REGISTRIES = {  # OpenPCDet registry package -> (module file, class)
    'pcdet.models.backbones_3d.vfe': [('pcdet.models.backbones_3d.vfe.mean_vfe', 'MeanVFE')],
    'pcdet.models.backbones_3d': [('pcdet.models.backbones_3d.spconv_backbone', 'VoxelBackBone8x')],
    'pcdet.models.backbones_2d.map_to_bev': [('pcdet.models.backbones_2d.map_to_bev.height_compression',
                                              'HeightCompression')],
    'pcdet.models.backbones_3d.pfe': [('pcdet.models.backbones_3d.pfe.voxel_set_abstraction', 'VoxelSetAbstraction')],
    'pcdet.models.backbones_2d': [('pcdet.models.backbones_2d.base_bev_backbone', 'BaseBEVBackbone')],
    'pcdet.models.dense_heads': [('pcdet.models.dense_heads.anchor_head_single', 'AnchorHeadSingle'),
                                 ('pcdet.models.dense_heads.point_head_simple', 'PointHeadSimple')],
    'pcdet.models.roi_heads': [('pcdet.models.roi_heads.pvrcnn_head', 'PVRCNNHead')],
}


# ------------------------------------------------------------------------------------- OpenPCDet import
def install_openpcdet(openpcdet_dir: Path) -> types.ModuleType:
    """Import OpenPCDet's PV-RCNN model code on our ops and the real spconv; returns its `pv_rcnn` module.
    Undo with `uninstall_openpcdet(saved)` where `saved = snapshot()` was taken before."""
    root = Path(openpcdet_dir) / 'pcdet'
    if not (root / 'models' / 'roi_heads' / 'pvrcnn_head.py').is_file():
        raise FileNotFoundError(f"{openpcdet_dir}: not an OpenPCDet checkout (pcdet/models/roi_heads/pvrcnn_head.py "
                                f"missing)")
    import spconv.pytorch  # noqa: F401  (OpenPCDet's spconv_utils needs the real package)
    patch_spconv_cpu_backward()
    for sub in PACKAGES:  # bare packages: OpenPCDet's __init__ files import the CUDA extensions
        name = 'pcdet' + ('.' + sub if sub else '')
        package = types.ModuleType(name)
        package.__path__ = [str(root.joinpath(*sub.split('.')))] if sub else [str(root)]
        package.__all__ = {}
        sys.modules[name] = package
    for name in OPS:
        sys.modules['pcdet.ops' + name] = importlib.import_module('pcdet_trail.ops' + name)
    sys.modules.setdefault('SharedArray', types.ModuleType('SharedArray'))
    if not torch.cuda.is_available():
        torch.Tensor.cuda = lambda self, *args, **kwargs: self  # OpenPCDet moves constants with .cuda()
    for package, entries in REGISTRIES.items():
        for module, cls in entries:
            sys.modules[package].__all__[cls] = getattr(importlib.import_module(module), cls)
    return importlib.import_module('pcdet.models.detectors.pv_rcnn')


# ---------------------------------------------------------------------------------------------- inputs
def load_cfg(path: Optional[Path] = None) -> EasyDict:
    path = path or (REFERENCE_CFG if REFERENCE_CFG.is_file() else OUR_CFG)
    return cfg_from_yaml_file(str(path), EasyDict())


def voxel_params(cfg: EasyDict):
    proc = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == 'transform_points_to_voxels'][0]
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel_size = np.asarray(proc.VOXEL_SIZE, dtype=np.float32)
    return proc, pcr, voxel_size, np.round((pcr[3:6] - pcr[0:3]) / voxel_size).astype(np.int64)


def dataset_stub(cfg: EasyDict) -> types.SimpleNamespace:
    """What Detector3DTemplate.build_networks reads from a dataset."""
    _, pcr, voxel_size, grid = voxel_params(cfg)
    return types.SimpleNamespace(
        class_names=cfg.CLASS_NAMES, grid_size=grid, voxel_size=voxel_size.tolist(), depth_downsample_factor=None,
        point_cloud_range=pcr, point_feature_encoder=types.SimpleNamespace(
            num_point_features=len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)))


def make_batch(cfg: EasyDict, frames: int, num_points: int, seed: int, mode: str = 'test') -> dict:
    """frames KITTI-like frames as the dataloader + load_data_to_gpu give them: points [bs, x, y, z, i],
    voxels / voxel_coords [bs, z, y, x] / voxel_num_points, gt_boxes (B, 15, 8) of class 1 (Car)."""
    proc, pcr, voxel_size, _ = voxel_params(cfg)
    points, voxels, coords, counts, boxes = [], [], [], [], []
    for b in range(frames):
        pts, bxs = kitti_like_points(num_points, pcr, 4, seed=seed + b)
        v, c, n = voxelize(pts, pcr, voxel_size, proc.MAX_POINTS_PER_VOXEL, proc.MAX_NUMBER_OF_VOXELS[mode])
        points.append(np.pad(pts, ((0, 0), (1, 0)), constant_values=b))
        voxels.append(v)
        coords.append(np.pad(c, ((0, 0), (1, 0)), constant_values=b))
        counts.append(n)
        boxes.append(np.pad(bxs, ((0, 0), (0, 1)), constant_values=1.0))
    arrays = {'points': np.concatenate(points), 'voxels': np.concatenate(voxels),
              'voxel_coords': np.concatenate(coords), 'voxel_num_points': np.concatenate(counts),
              'gt_boxes': np.stack(boxes)}
    batch = {k: torch.from_numpy(np.ascontiguousarray(v)).float() for k, v in arrays.items()}
    batch.update(batch_size=frames, frame_id=np.arange(frames))
    return batch


def build_pair(cfg: EasyDict, pv_rcnn_module: types.ModuleType, seed: int):
    from pcdet_trail.models import build_network
    dataset = dataset_stub(cfg)
    ours = build_network(copy.deepcopy(cfg.MODEL), len(cfg.CLASS_NAMES), dataset)
    theirs = pv_rcnn_module.PVRCNN(model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    randomize_(ours, seed)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    return ours, theirs


# ------------------------------------------------------------------------------------ sparse alignment
def site_keys(indices: torch.Tensor, spatial_shape) -> torch.Tensor:
    idx = indices.long()
    key = idx[:, 0]
    for axis, size in enumerate(spatial_shape):
        key = key * int(size) + idx[:, axis + 1]
    return key


def align_sparse(theirs, ours):
    """OpenPCDet's spconv tensor with its sites permuted into our order (None when the site sets differ)."""
    import spconv.pytorch as spconv
    key_t, key_o = site_keys(theirs.indices, theirs.spatial_shape), site_keys(ours.indices, ours.spatial_shape)
    if key_t.shape != key_o.shape or list(theirs.spatial_shape) != list(ours.spatial_shape):
        return None
    order_t, order_o = torch.argsort(key_t), torch.argsort(key_o)
    if not torch.equal(key_t[order_t], key_o[order_o]):
        return None
    perm = torch.empty_like(order_t)
    perm[order_o] = order_t  # row i of ours is row perm[i] of theirs
    return spconv.SparseConvTensor(theirs.features[perm], theirs.indices[perm], theirs.spatial_shape,
                                   theirs.batch_size)


def align_backbone_outputs(theirs: dict, ours: dict) -> List[Row]:
    """Permute OpenPCDet's x_conv1..4 and encoded_spconv_tensor into our site order; rows say whether the sites
    were equal (features are then compared by the generic rows, now row by row)."""
    rows = []
    pairs = [(theirs['multi_scale_3d_features'], ours['multi_scale_3d_features'], k)
             for k in theirs['multi_scale_3d_features']] + [(theirs, ours, 'encoded_spconv_tensor')]
    for container_t, container_o, key in pairs:
        aligned = align_sparse(container_t[key], container_o[key])
        rows.append((f'{key} sites ({container_o[key].indices.shape[0]})', 0.0 if aligned is not None else float('nan'),
                     aligned is not None))
        if aligned is not None:
            container_t[key] = aligned
    return rows


def sparse_rows(prefix: str, ours: dict, theirs: dict) -> List[Row]:
    rows = [tensor_row(f'{prefix}multi_scale_3d_features.{k}.features', ours['multi_scale_3d_features'][k].features,
                       theirs['multi_scale_3d_features'][k].features) for k in theirs['multi_scale_3d_features']]
    rows.append(tensor_row(f'{prefix}encoded_spconv_tensor.features', ours['encoded_spconv_tensor'].features,
                           theirs['encoded_spconv_tensor'].features))
    return rows


SPARSE_KEYS = ('multi_scale_3d_features', 'encoded_spconv_tensor', 'points', 'gt_boxes', 'frame_id',
               'voxels', 'voxel_coords', 'voxel_num_points')


def run_both(ours, theirs, batch: dict, label: str, seed: Optional[int] = None) -> Tuple[dict, dict, List[Row]]:
    """Module by module, ours then theirs on the same input; after the 3D backbone OpenPCDet's sites are
    aligned to ours. Rows compare every batch_dict entry after every module."""
    rows: List[Row] = []
    data_o, data_t = clone_batch(batch), clone_batch(batch)
    if seed is not None:  # same RNG streams before the first module of each model (dropout, RoI sampling)
        state = (np.random.get_state(), torch.get_rng_state())
    for k, (mod_o, mod_t) in enumerate(zip(ours.module_list, theirs.module_list)):
        if seed is not None:
            np.random.seed(seed + k), torch.manual_seed(seed + k)
        data_o = mod_o(data_o)
        if seed is not None:
            np.random.seed(seed + k), torch.manual_seed(seed + k)
        data_t = mod_t(data_t)
        name = f'{label}{type(mod_t).__name__}: '
        if 'encoded_spconv_tensor' in data_t and type(mod_t).__name__.startswith('VoxelBackBone'):
            rows += [(name + r[0], r[1], r[2]) for r in align_backbone_outputs(data_t, data_o)]
        rows += sparse_rows(name, data_o, data_t) if 'encoded_spconv_tensor' in data_t else []
        rows += dict_rows(name, data_o, data_t, skip=SPARSE_KEYS)
    if seed is not None:
        np.random.set_state(state[0]), torch.set_rng_state(state[1])
    return data_o, data_t, rows


def compare_eval(ours, theirs, batch: dict) -> List[Row]:
    ours.eval(), theirs.eval()
    with torch.no_grad():
        out_o, out_t, rows = run_both(ours, theirs, batch, '')
        preds_o, recall_o = ours.post_processing(out_o)
        preds_t, recall_t = theirs.post_processing(out_t)
    for i, (po, pt) in enumerate(zip(preds_o, preds_t)):
        rows += dict_rows(f'pred_dicts[{i}].', po, pt)
    rows += dict_rows('recall_dict.', recall_o, recall_t)
    return rows


def compare_train(ours, theirs, batch: dict, seed: int, label: str) -> List[Row]:
    ours.train(), theirs.train()
    for model in (ours, theirs):
        model.zero_grad(set_to_none=True)
    _, _, rows = run_both(ours, theirs, batch, label, seed=seed)
    loss_o, tb_o, _ = ours.get_training_loss()
    loss_t, tb_t, _ = theirs.get_training_loss()
    loss_o.backward()
    loss_t.backward()
    for head in ('dense_head', 'point_head', 'roi_head'):
        ret_o, ret_t = getattr(ours, head).forward_ret_dict, getattr(theirs, head).forward_ret_dict
        rows += dict_rows(f'{label}{head}.forward_ret_dict.', ret_o, ret_t, skip=())
    rows += [tensor_row(f'{label}tb_dict.{k}', torch.tensor(float(tb_o.get(k, float('nan')))),
                        torch.tensor(float(tb_t[k]))) for k in tb_t]
    rows.append(tensor_row(f'{label}loss', loss_o, loss_t))
    theirs_params = dict(theirs.named_parameters())
    grad_rows = []
    for name, p in ours.named_parameters():
        g_t = theirs_params[name].grad
        grad_rows.append(tensor_row(f'{label}grad {name}', p.grad if p.grad is not None else torch.zeros_like(p),
                                    g_t if g_t is not None else torch.zeros_like(p)))
    worst = max(grad_rows, key=lambda r: (not r[2], r[1] if r[1] == r[1] else float('inf')))
    rows.append((f'{label}{len(grad_rows)} param grads, worst: {worst[0]}', worst[1], all(r[2] for r in grad_rows)))
    rows += [r for r in grad_rows if not r[2]]
    return rows


def compare_all(openpcdet_dir: Path, frames: int, num_points: int, seed: int, cfg: Optional[EasyDict] = None,
                modes=('eval', 'train', 'train_rois')) -> List[Row]:
    cfg = cfg or load_cfg()
    pv_rcnn = install_openpcdet(openpcdet_dir)
    ours, theirs = build_pair(cfg, pv_rcnn, seed)
    rows: List[Row] = []
    if 'eval' in modes:
        batch = make_batch(cfg, frames, num_points, seed, mode='test')
        rows += [(f'eval  {n}', r, ok) for n, r, ok in compare_eval(ours, theirs, batch)]
    train_batch = make_batch(cfg, frames, num_points, seed, mode='train')
    if 'train' in modes:
        rows += [(f'train {n}', r, ok) for n, r, ok in compare_train(ours, theirs, train_batch, seed, '')]
    if 'train_rois' in modes:
        rows += [(f'train {n}', r, ok) for n, r, ok in compare_train(
            ours, theirs, given_rois(train_batch, 64, seed), seed, '[given rois] ')]
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--openpcdet', type=Path, default=os.environ.get('OPENPCDET_ROOT'),
                        help='OpenPCDet checkout (folder holding pcdet/); default $OPENPCDET_ROOT')
    parser.add_argument('--cfg_file', type=Path, default=None, help="default: OpenPCDet's kitti_models/pv_rcnn.yaml")
    parser.add_argument('--frames', type=int, default=2)
    parser.add_argument('--points', type=int, default=20000, help='points per frame')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--modes', nargs='+', default=['eval', 'train', 'train_rois'])
    parser.add_argument('--verbose', action='store_true', help='print every row, not only the failing ones + summary')
    args = parser.parse_args()
    if args.openpcdet is None:
        parser.error('--openpcdet (or OPENPCDET_ROOT) is required')
    torch.set_num_threads(1)  # spconv's CPU rulebook is racy with several threads
    saved = snapshot()
    try:
        rows = compare_all(args.openpcdet.resolve(), args.frames, args.points, args.seed,
                           load_cfg(args.cfg_file), args.modes)
    except FileNotFoundError as error:
        parser.error(str(error))
    finally:
        uninstall_openpcdet(saved)
    print(f'tolerance: relative L2 <= {REL_TOL:g} (floats), exact (integers/bools); '
          f'{args.frames} frames x {args.points} points; torch {torch.__version__}')
    print(f"{'comparison':110s} {'rel L2':>10s}  ok")
    all_ok = True
    for name, rel, ok in rows:
        all_ok &= bool(ok)
        if args.verbose or not ok or 'pred_dicts' in name or 'loss' in name or 'param grads' in name:
            print(f'{name[:110]:110s} {rel:10.2e}  {"yes" if ok else "NO"}')
    print(f'\n{len(rows)} comparisons; ' + ('ALL EQUAL' if all_ok else 'MISMATCH'))
    return 0 if all_ok else 1


if __name__ == '__main__':
    sys.exit(main())
