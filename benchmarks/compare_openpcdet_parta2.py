"""Compare pcdet-trail's Part-A2 (PartA2Net, and PartA2_free's PointRCNN) with OpenPCDet's own model code.

    python benchmarks/compare_openpcdet_parta2.py --openpcdet /path/to/OpenPCDet [--cfg_file F] [--frames 2]
                                                  [--points 20000] [--modes eval train train_rois]

OpenPCDet's Part-A2 (`pcdet/models/detectors/PartA2_net.py`, `point_rcnn.py` for PartA2_free, plus
`detector3d_template.py`, `backbones_3d/vfe/mean_vfe.py`, `backbones_3d/spconv_unet.py`,
`backbones_2d/map_to_bev/height_compression.py`, `backbones_2d/base_bev_backbone.py`,
`dense_heads/anchor_head_single.py`, `dense_heads/point_intra_part_head.py`, `roi_heads/partA2_head.py`,
`roi_head_template.py`, `target_assigner/proposal_target_layer.py`, `model_utils/model_nms_utils.py` and its
`utils/`) is imported from the checkout as compare_openpcdet_pvrcnn.py does: bare packages, every
`pcdet.ops.*` module pointed at `pcdet_trail.ops` (RoI-aware pooling, points-in-boxes and NMS are shared; the
model code is what is compared), the real `spconv.pytorch` (2.3.8 CPU build) for its sparse convs (the U-Net
and the RoI head's part-aggregation convs), ours on `pcdet_trail.ops.spconv`. Both models are built from the
cfg (default: OpenPCDet's kitti_models/PartA2.yaml, ours being a byte copy), our random weights and BN
statistics are copied into OpenPCDet's with `load_state_dict(strict=True)`, and both get the same voxelized
KITTI-size frames.

The U-Net's point features are in input-voxel order on both sides (its first and last convs are submanifold);
only the BEV tensor `encoded_spconv_tensor` may list its sites in another order, so it is permuted into ours
(same sites checked first) before it is compared; HeightCompression densifies it anyway.

* eval: every batch_dict tensor after every module, then the pred_dicts and recall counters;
* train (numpy and torch seeded alike before each module of each model, so RoI sampling and dropout draw the
  same): every batch_dict tensor after every module, the heads' forward_ret_dicts, every tb_dict loss, the
  total loss and the gradient of every parameter;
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
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from easydict import EasyDict

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_second import kitti_like_points, patch_spconv_cpu_backward, voxelize  # noqa: E402
from compare_openpcdet_pointrcnn import (  # noqa: E402  (shared comparison helpers)
    OPS, PACKAGES, _shim_bce_targets, clone_batch, dict_rows, given_rois, randomize_, snapshot, tensor_row,
    uninstall_openpcdet)
from compare_openpcdet_pvrcnn import align_sparse, dataset_stub, voxel_params  # noqa: E402
from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402

OUR_CFG = REPO_ROOT / 'cfgs' / 'kitti_models' / 'PartA2.yaml'
REL_TOL = 1e-4
Row = Tuple[str, float, bool]
REGISTRIES = {  # OpenPCDet registry package -> [(module file, class)]
    'pcdet.models.backbones_3d.vfe': [('pcdet.models.backbones_3d.vfe.mean_vfe', 'MeanVFE')],
    'pcdet.models.backbones_3d': [('pcdet.models.backbones_3d.spconv_unet', 'UNetV2')],
    'pcdet.models.backbones_2d.map_to_bev': [('pcdet.models.backbones_2d.map_to_bev.height_compression',
                                              'HeightCompression')],
    'pcdet.models.backbones_2d': [('pcdet.models.backbones_2d.base_bev_backbone', 'BaseBEVBackbone')],
    'pcdet.models.dense_heads': [('pcdet.models.dense_heads.anchor_head_single', 'AnchorHeadSingle'),
                                 ('pcdet.models.dense_heads.point_intra_part_head', 'PointIntraPartOffsetHead')],
    'pcdet.models.roi_heads': [('pcdet.models.roi_heads.partA2_head', 'PartA2FCHead')],
}
DETECTORS = {'PartA2Net': 'pcdet.models.detectors.PartA2_net', 'PointRCNN': 'pcdet.models.detectors.point_rcnn'}
HEADS = ('dense_head', 'point_head', 'roi_head')


# ------------------------------------------------------------------------------------- OpenPCDet import
def install_openpcdet(openpcdet_dir: Path) -> Dict[str, type]:
    """Import OpenPCDet's Part-A2 model code on our ops and the real spconv; returns {MODEL.NAME: class} for
    PartA2Net and PointRCNN. Undo with `uninstall_openpcdet(saved)` where `saved = snapshot()` was taken before."""
    root = Path(openpcdet_dir) / 'pcdet'
    if not (root / 'models' / 'roi_heads' / 'partA2_head.py').is_file():
        raise FileNotFoundError(f"{openpcdet_dir}: not an OpenPCDet checkout (pcdet/models/roi_heads/partA2_head.py "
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
    _shim_bce_targets(sys.modules['pcdet.models.roi_heads.roi_head_template'])
    return {name: getattr(importlib.import_module(module), name) for name, module in DETECTORS.items()}


# ---------------------------------------------------------------------------------------------- models
def load_cfg(path: Optional[Path] = None) -> EasyDict:
    return cfg_from_yaml_file(str(path or OUR_CFG), EasyDict())


def build_pair(cfg: EasyDict, detector_classes: Dict[str, type], seed: int):
    """(ours, OpenPCDet's) from cfg.MODEL, OpenPCDet's holding our random weights (strict load)."""
    from pcdet_trail.models import build_network
    dataset = dataset_stub(cfg)
    ours = build_network(copy.deepcopy(cfg.MODEL), len(cfg.CLASS_NAMES), dataset)
    theirs = detector_classes[cfg.MODEL.NAME](model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES),
                                              dataset=dataset)
    randomize_(ours, seed)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    return ours, theirs


def make_batch(cfg: EasyDict, frames: int, num_points: int, seed: int, mode: str = 'test') -> dict:
    """frames simulated frames (`bench_second.kitti_like_points`: ground rings, car surfaces, clutter; front
    view for KITTI ranges, 360 degrees for Waymo's) with the cfg's point features, as the dataloader +
    load_data_to_gpu give them: points [bs, x, y, z, ...], voxels / voxel_coords [bs, z, y, x] /
    voxel_num_points, gt_boxes (B, 15, 8) of class 1."""
    proc, pcr, voxel_size, _ = voxel_params(cfg)
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    points, voxels, coords, counts, boxes = [], [], [], [], []
    for b in range(frames):
        pts, bxs = kitti_like_points(num_points, pcr, num_features, seed=seed + b)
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


# ------------------------------------------------------------------------------------------ comparison
SKIP = ('encoded_spconv_tensor', 'points', 'gt_boxes', 'frame_id', 'voxels', 'voxel_coords', 'voxel_num_points')


def encoded_tensor_rows(name: str, data_o: dict, data_t: dict) -> List[Row]:
    """Sites and features of the BEV sparse tensor, OpenPCDet's permuted into our site order."""
    if 'encoded_spconv_tensor' not in data_t:
        return []
    ours = data_o.get('encoded_spconv_tensor')
    aligned = align_sparse(data_t['encoded_spconv_tensor'], ours) if ours is not None else None
    if aligned is None:
        return [(f'{name}encoded_spconv_tensor sites differ', float('nan'), False)]
    return [(f'{name}encoded_spconv_tensor sites ({ours.indices.shape[0]})', 0.0, True),
            tensor_row(f'{name}encoded_spconv_tensor.features', ours.features, aligned.features)]


def run_both(ours, theirs, batch: dict, label: str, seed: Optional[int] = None) -> Tuple[dict, dict, List[Row]]:
    """Module by module, ours then theirs on copies of the same input (seeded alike per module when `seed`);
    rows compare every batch_dict entry after every module."""
    rows: List[Row] = []
    data_o, data_t = clone_batch(batch), clone_batch(batch)
    state = (np.random.get_state(), torch.get_rng_state())
    for k, (mod_o, mod_t) in enumerate(zip(ours.module_list, theirs.module_list)):
        if seed is not None:
            np.random.seed(seed + k), torch.manual_seed(seed + k)
        data_o = mod_o(data_o)
        if seed is not None:
            np.random.seed(seed + k), torch.manual_seed(seed + k)
        data_t = mod_t(data_t)
        name = f'{label}{type(mod_t).__name__}: '
        if type(mod_o).__name__ != type(mod_t).__name__:
            rows.append((f'{name}ours is {type(mod_o).__name__}', float('nan'), False))
        rows += encoded_tensor_rows(name, data_o, data_t)
        rows += dict_rows(name, data_o, data_t, skip=SKIP)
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


def grad_rows(ours, theirs, label: str) -> List[Row]:
    """One summary row (the worst parameter gradient) plus a row for each gradient that differs."""
    theirs_params = dict(theirs.named_parameters())
    rows = []
    for name, p in ours.named_parameters():
        g_t = theirs_params[name].grad
        rows.append(tensor_row(f'{label}grad {name}', p.grad if p.grad is not None else torch.zeros_like(p),
                               g_t if g_t is not None else torch.zeros_like(p)))
    worst = max(rows, key=lambda r: (not r[2], r[1] if r[1] == r[1] else float('inf')))
    return [(f'{label}{len(rows)} param grads, worst: {worst[0]}', worst[1], all(r[2] for r in rows))] + \
        [r for r in rows if not r[2]]


def compare_train(ours, theirs, batch: dict, seed: int, label: str) -> List[Row]:
    ours.train(), theirs.train()
    for model in (ours, theirs):
        model.zero_grad(set_to_none=True)
    _, _, rows = run_both(ours, theirs, batch, label, seed=seed)
    loss_o, tb_o, _ = ours.get_training_loss()
    loss_t, tb_t, _ = theirs.get_training_loss()
    loss_o.backward()
    loss_t.backward()
    for head in HEADS:
        if getattr(theirs, head, None) is not None:
            rows += dict_rows(f'{label}{head}.forward_ret_dict.', getattr(ours, head).forward_ret_dict,
                              getattr(theirs, head).forward_ret_dict, skip=())
    rows += [tensor_row(f'{label}tb_dict.{k}', torch.tensor(float(tb_o.get(k, float('nan')))),
                        torch.tensor(float(tb_t[k]))) for k in tb_t]
    rows.append(tensor_row(f'{label}loss', loss_o, loss_t))
    return rows + grad_rows(ours, theirs, label)


def compare_all(openpcdet_dir: Path, frames: int, num_points: int, seed: int, cfg: Optional[EasyDict] = None,
                modes=('eval', 'train', 'train_rois')) -> List[Row]:
    cfg = cfg or load_cfg()
    detector_classes = install_openpcdet(openpcdet_dir)
    ours, theirs = build_pair(cfg, detector_classes, seed)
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


def summary(rows: List[Row]) -> Tuple[float, int]:
    """(max relative L2 over the float rows, number of failed rows)."""
    finite = [r for _, r, _ in rows if r == r]
    return (max(finite) if finite else 0.0), sum(not ok for _, _, ok in rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--openpcdet', type=Path, default=os.environ.get('OPENPCDET_ROOT'),
                        help='OpenPCDet checkout (folder holding pcdet/); default $OPENPCDET_ROOT')
    parser.add_argument('--cfg_file', type=Path, default=None,
                        help='default: cfgs/kitti_models/PartA2.yaml (a byte copy of OpenPCDet\'s)')
    parser.add_argument('--frames', type=int, default=2)
    parser.add_argument('--points', type=int, default=20000, help='points per frame')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--modes', nargs='+', default=['eval', 'train', 'train_rois'])
    parser.add_argument('--set', dest='set_cfgs', nargs=argparse.REMAINDER, default=None,
                        help='cfg overrides KEY VALUE ... (as scripts/train.py --set)')
    parser.add_argument('--verbose', action='store_true', help='print every row, not only the failing ones + summary')
    args = parser.parse_args()
    if args.openpcdet is None:
        parser.error('--openpcdet (or OPENPCDET_ROOT) is required')
    cfg = load_cfg(args.cfg_file)
    if args.set_cfgs:
        from pcdet_trail.config import cfg_from_list
        cfg_from_list(args.set_cfgs, cfg)
    torch.set_num_threads(1)  # spconv's CPU rulebook is racy with several threads
    saved = snapshot()
    try:
        rows = compare_all(args.openpcdet.resolve(), args.frames, args.points, args.seed, cfg, args.modes)
    except FileNotFoundError as error:
        parser.error(str(error))
    finally:
        uninstall_openpcdet(saved)
    print(f'{cfg.MODEL.NAME} from {args.cfg_file or OUR_CFG}; tolerance: relative L2 <= {REL_TOL:g} (floats), '
          f'exact (integers/bools); {args.frames} frames x {args.points} points; torch {torch.__version__}')
    print(f"{'comparison':110s} {'rel L2':>10s}  ok")
    for name, rel, ok in rows:
        if args.verbose or not ok or 'pred_dicts' in name or 'loss' in name or 'param grads' in name:
            print(f'{name[:110]:110s} {rel:10.2e}  {"yes" if ok else "NO"}')
    worst, failed = summary(rows)
    print(f'\n{len(rows)} comparisons, max relative L2 {worst:.2e}; ' + ('ALL EQUAL' if not failed else
                                                                          f'MISMATCH ({failed} rows)'))
    return 0 if not failed else 1


if __name__ == '__main__':
    sys.exit(main())
