"""Compare pcdet-trail's PointRCNN with OpenPCDet's own model code, module by module.

    python benchmarks/compare_openpcdet_pointrcnn.py --openpcdet /path/to/OpenPCDet [--frames 2] [--points 16384]

OpenPCDet's PointRCNN (`pcdet/models/detectors/point_rcnn.py` + `detector3d_template.py`,
`backbones_3d/pointnet2_backbone.py`, `dense_heads/point_head_box.py`, `roi_heads/pointrcnn_head.py`,
`roi_head_template.py`, `target_assigner/proposal_target_layer.py`, `model_utils/model_nms_utils.py` and its
`utils/`) is imported from the checkout with its package `__init__` files replaced by bare packages and every
`pcdet.ops.*` module pointed at `pcdet_trail.ops` (the ops are shared; the model code is what is compared).
Both models are built from the cfg (default: OpenPCDet's own `kitti_models/pointrcnn.yaml` as shipped in
`/work/shared/reference`, else ours), our random weights and BN statistics are copied into OpenPCDet's with
`load_state_dict(strict=True)` and both get the same simulated KITTI-size frames (`--points` per frame).

* eval: every batch_dict tensor after every module, then the pred_dicts and recall counters;
* train (numpy and torch seeded alike before each model, so the RoI sampling draws the same): every
  batch_dict tensor after every module, the heads' forward_ret_dicts (targets, predictions), every tb_dict
  loss, the total loss and the gradient of every parameter;
* train with given RoIs (jittered gt boxes + random boxes): the same, so that foreground RoIs, the box
  regression and the corner loss are exercised even though random weights propose nothing near a car.

One shim on OpenPCDet's side: its RoI classification loss passes the ignore label -1 as a BCE target, which
torch >= 2 rejects on the CPU; its module gets a BCE that clamps targets to [0, 1] (masked entries only).

Pass: relative L2 ||ours - theirs|| / ||theirs|| <= 1e-4 for float tensors, equality for integer/bool ones.
Exit status 1 when a comparison fails.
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

from bench_second import kitti_like_points  # noqa: E402
from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402

REFERENCE_CFG = Path('/work/shared/reference/openpcdet_cfgs/kitti_models/pointrcnn.yaml')
OUR_CFG = REPO_ROOT / 'cfgs' / 'kitti_models' / 'pointrcnn.yaml'
REL_TOL = 1e-4
PACKAGES = ['', 'utils', 'models', 'models.backbones_3d', 'models.backbones_3d.pfe', 'models.backbones_3d.vfe',
            'models.backbones_2d', 'models.backbones_2d.map_to_bev', 'models.dense_heads',
            'models.dense_heads.target_assigner', 'models.roi_heads', 'models.roi_heads.target_assigner',
            'models.model_utils', 'models.detectors']
OPS = ['', '.pointnet2', '.pointnet2.pointnet2_batch', '.pointnet2.pointnet2_batch.pointnet2_utils',
       '.pointnet2.pointnet2_batch.pointnet2_modules', '.pointnet2.pointnet2_stack',
       '.pointnet2.pointnet2_stack.pointnet2_utils', '.pointnet2.pointnet2_stack.pointnet2_modules',
       '.iou3d_nms', '.iou3d_nms.iou3d_nms_utils', '.roiaware_pool3d', '.roiaware_pool3d.roiaware_pool3d_utils',
       '.roipoint_pool3d', '.roipoint_pool3d.roipoint_pool3d_utils']
Row = Tuple[str, float, bool]


# ------------------------------------------------------------------------------------- OpenPCDet import
def install_openpcdet(openpcdet_dir: Path) -> types.ModuleType:
    """Import OpenPCDet's PointRCNN model code on our ops; returns its `point_rcnn` module.

    Leaves `pcdet.*` entries in sys.modules and `torch.Tensor.cuda` patched on a CPU-only torch; undo with
    `uninstall_openpcdet(saved)` where `saved = snapshot()` was taken before."""
    root = Path(openpcdet_dir) / 'pcdet'
    if not (root / 'models' / 'roi_heads' / 'pointrcnn_head.py').is_file():
        raise FileNotFoundError(f"{openpcdet_dir}: not an OpenPCDet checkout (pcdet/models/roi_heads/pointrcnn_head.py "
                                f"missing)")
    for sub in PACKAGES:  # bare packages: OpenPCDet's __init__ files import the CUDA extensions
        name = 'pcdet' + ('.' + sub if sub else '')
        package = types.ModuleType(name)
        package.__path__ = [str(root.joinpath(*sub.split('.')))] if sub else [str(root)]
        package.__all__ = {}
        sys.modules[name] = package
    for name in OPS:
        sys.modules['pcdet.ops' + name] = importlib.import_module('pcdet_trail.ops' + name)
    spconv_utils = types.ModuleType('pcdet.utils.spconv_utils')
    spconv_utils.find_all_spconv_keys = lambda model, prefix='': set()  # PointRCNN has no sparse convs
    sys.modules[spconv_utils.__name__] = spconv_utils
    sys.modules.setdefault('SharedArray', types.ModuleType('SharedArray'))
    if not torch.cuda.is_available():
        torch.Tensor.cuda = lambda self, *args, **kwargs: self  # OpenPCDet moves constants with .cuda()
    registries = {
        'pcdet.models.backbones_3d': ('pcdet.models.backbones_3d.pointnet2_backbone', 'PointNet2MSG'),
        'pcdet.models.dense_heads': ('pcdet.models.dense_heads.point_head_box', 'PointHeadBox'),
        'pcdet.models.roi_heads': ('pcdet.models.roi_heads.pointrcnn_head', 'PointRCNNHead'),
    }
    for package, (module, cls) in registries.items():
        sys.modules[package].__all__[cls] = getattr(importlib.import_module(module), cls)
    _shim_bce_targets(sys.modules['pcdet.models.roi_heads.roi_head_template'])
    return importlib.import_module('pcdet.models.detectors.point_rcnn')


def _shim_bce_targets(module: types.ModuleType) -> None:
    """OpenPCDet's RoI cls loss feeds label -1 (ignored, masked out afterwards) to F.binary_cross_entropy,
    which torch >= 2 rejects on the CPU; give that module an F whose BCE clamps targets to [0, 1] (the
    masked entries are multiplied by 0 either way, so loss and gradients are unchanged)."""
    import torch.nn.functional as functional
    shim = types.ModuleType('F_with_clamped_bce_targets')
    shim.__dict__.update(functional.__dict__)
    shim.binary_cross_entropy = lambda input, target, *a, **k: functional.binary_cross_entropy(
        input, target.clamp(0, 1), *a, **k)
    module.F = shim


def snapshot() -> Tuple[dict, object]:
    return dict(sys.modules), torch.Tensor.cuda


INSTALLED_TOP_LEVEL = ('pcdet', 'SharedArray', 'torch_scatter')  # what the install functions put in sys.modules


def uninstall_openpcdet(saved: Tuple[dict, object]) -> None:
    """Drop the `pcdet.*` (and stub) modules added since `saved = snapshot()`, restore the saved ones and
    `torch.Tensor.cuda`. Third-party modules imported meanwhile stay: numpy's, spconv's and numba's extension
    modules cannot be imported a second time in one process."""
    modules, cuda = saved
    for name in list(sys.modules):
        if name not in modules and name.split('.')[0] in INSTALLED_TOP_LEVEL:
            del sys.modules[name]
    sys.modules.update(modules)
    torch.Tensor.cuda = cuda


# ---------------------------------------------------------------------------------------------- inputs
def load_cfg(path: Optional[Path] = None) -> EasyDict:
    path = path or (REFERENCE_CFG if REFERENCE_CFG.is_file() else OUR_CFG)
    return cfg_from_yaml_file(str(path), EasyDict())


def dataset_stub(cfg: EasyDict) -> types.SimpleNamespace:
    """What Detector3DTemplate.build_networks reads from a dataset (PointRCNN: no voxel grid)."""
    return types.SimpleNamespace(
        class_names=cfg.CLASS_NAMES, grid_size=None, voxel_size=None, depth_downsample_factor=None,
        point_cloud_range=np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32),
        point_feature_encoder=types.SimpleNamespace(
            num_point_features=len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)))


def make_batch(cfg: EasyDict, frames: int, num_points: int, seed: int) -> dict:
    """frames x num_points KITTI-like points [bs_idx, x, y, z, intensity] and their car boxes (B, 15, 8)."""
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    points, boxes = [], []
    for b in range(frames):
        pts, bxs = kitti_like_points(int(num_points * 1.3) + 64, pcr, 4, seed=seed + b)
        points.append(np.pad(pts[:num_points], ((0, 0), (1, 0)), constant_values=b))
        boxes.append(np.pad(bxs, ((0, 0), (0, 1)), constant_values=1.0))  # class 1 = Car
    return {'batch_size': frames, 'points': torch.from_numpy(np.concatenate(points)),
            'gt_boxes': torch.from_numpy(np.stack(boxes)), 'frame_id': np.arange(frames)}


def given_rois(batch: dict, num_random: int, seed: int) -> dict:
    """Batch plus rois/roi_scores/roi_labels: each gt box jittered twice, then random car-sized boxes."""
    gen = torch.Generator().manual_seed(seed)
    gt = batch['gt_boxes'][..., 0:7]  # (B, M, 7)
    jitter = [gt + torch.randn(gt.shape, generator=gen) * torch.tensor([0.3, 0.3, 0.1, 0.2, 0.1, 0.1, 0.2])
              for _ in range(2)]
    b, m = gt.shape[0], num_random
    rand = torch.cat([torch.rand(b, m, 1, generator=gen) * 60 + 5, torch.rand(b, m, 1, generator=gen) * 60 - 30,
                      torch.full((b, m, 1), -0.95), torch.tensor([3.9, 1.6, 1.56]).expand(b, m, 3),
                      torch.rand(b, m, 1, generator=gen) * 6 - 3], dim=2)
    rois = torch.cat(jitter + [rand], dim=1)
    return dict(batch, rois=rois, roi_scores=torch.rand(rois.shape[:2], generator=gen),
                roi_labels=torch.ones(rois.shape[:2], dtype=torch.long))


def clone_batch(batch: dict) -> dict:
    return {k: (v.clone() if torch.is_tensor(v) else copy.deepcopy(v)) for k, v in batch.items()}


# ---------------------------------------------------------------------------------------------- models
def randomize_(model: torch.nn.Module, seed: int) -> None:
    """Random weights (fan-in scaled) and BN statistics, so eval mode exercises every parameter."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in model.state_dict().items():
            if tensor.dtype != torch.float32:
                continue
            if name.endswith('running_var'):
                tensor.copy_(torch.rand(tensor.shape, generator=gen) + 0.5)
            elif name.endswith('running_mean') or name.endswith('bias'):
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * 0.1)
            elif tensor.dim() == 1:  # BN gamma
                tensor.copy_(torch.rand(tensor.shape, generator=gen) + 0.5)
            else:
                fan_in = tensor[0].numel()
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * (2.0 / fan_in) ** 0.5)


def build_pair(cfg: EasyDict, point_rcnn_module: types.ModuleType, seed: int):
    from pcdet_trail.models import build_network
    dataset = dataset_stub(cfg)
    ours = build_network(copy.deepcopy(cfg.MODEL), len(cfg.CLASS_NAMES), dataset)
    theirs = point_rcnn_module.PointRCNN(model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES),
                                         dataset=dataset)
    randomize_(ours, seed)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    return ours, theirs


# ------------------------------------------------------------------------------------------ comparison
def tensor_row(name: str, ours, theirs) -> Row:
    if not torch.is_tensor(theirs):
        same = (ours == theirs) if not isinstance(theirs, np.ndarray) else np.array_equal(ours, theirs)
        return f'{name} = {theirs!r}'[:90], 0.0, bool(same)
    if not torch.is_tensor(ours) or ours.shape != theirs.shape:
        shape = tuple(ours.shape) if torch.is_tensor(ours) else type(ours).__name__
        return f'{name} shape {shape} vs {tuple(theirs.shape)}', float('nan'), False
    if not theirs.is_floating_point():
        differ = int((ours != theirs).sum())
        return f'{name} {tuple(theirs.shape)} exact ({differ} differ)', float(differ), differ == 0
    a, b = ours.detach().double(), theirs.detach().double()
    rel = ((a - b).norm() / b.norm().clamp_min(1e-30)).item() if b.numel() else 0.0
    if b.numel() and b.norm() == 0:
        rel = a.norm().item()
    return f'{name} {tuple(theirs.shape)}', rel, rel <= REL_TOL


def dict_rows(prefix: str, ours: dict, theirs: dict, skip=('points', 'gt_boxes', 'frame_id')) -> List[Row]:
    rows = []
    for key in sorted(set(ours) | set(theirs)):
        if key in skip:
            continue
        if key not in ours or key not in theirs:
            rows.append((f'{prefix}{key} only in {"ours" if key in ours else "OpenPCDet"}', float('nan'), False))
            continue
        rows.append(tensor_row(prefix + key, ours[key], theirs[key]))
    return rows


def run_modules(model: torch.nn.Module, batch: dict, label: str) -> Tuple[dict, List[dict]]:
    """batch_dict after each module (shallow copies; tensors are not modified in place afterwards)."""
    snapshots = []
    for module in model.module_list:
        batch = module(batch)
        snapshots.append(dict(batch))
    return batch, snapshots


def compare_eval(ours, theirs, batch: dict) -> List[Row]:
    rows = []
    ours.eval(), theirs.eval()
    with torch.no_grad():
        out_a, snaps_a = run_modules(ours, clone_batch(batch), 'ours')
        out_b, snaps_b = run_modules(theirs, clone_batch(batch), 'theirs')
        for module, a, b in zip(theirs.module_list, snaps_a, snaps_b):
            rows += dict_rows(f'{type(module).__name__}: ', a, b)
        preds_a, recall_a = ours.post_processing(out_a)
        preds_b, recall_b = theirs.post_processing(out_b)
    for i, (pa, pb) in enumerate(zip(preds_a, preds_b)):
        rows += dict_rows(f'pred_dicts[{i}].', pa, pb)
    rows += dict_rows('recall_dict.', recall_a, recall_b)
    return rows


def seeded_train_forward(model: torch.nn.Module, batch: dict, seed: int):
    model.train()
    np.random.seed(seed)
    torch.manual_seed(seed)
    out, snaps = run_modules(model, batch, '')
    loss, tb_dict, _ = model.get_training_loss()
    loss.backward()
    return snaps, loss, tb_dict


def compare_train(ours, theirs, batch: dict, seed: int, label: str) -> List[Row]:
    for model in (ours, theirs):
        model.zero_grad(set_to_none=True)
    snaps_a, loss_a, tb_a = seeded_train_forward(ours, clone_batch(batch), seed)
    snaps_b, loss_b, tb_b = seeded_train_forward(theirs, clone_batch(batch), seed)
    rows = []
    for module, a, b in zip(theirs.module_list, snaps_a, snaps_b):
        rows += dict_rows(f'{label}{type(module).__name__}: ', a, b)
    for head in ('point_head', 'roi_head'):
        rows += dict_rows(f'{label}{head}.forward_ret_dict.', getattr(ours, head).forward_ret_dict,
                          getattr(theirs, head).forward_ret_dict)
    rows += [tensor_row(f'{label}tb_dict.{k}', torch.tensor(float(tb_a.get(k, float('nan')))),
                        torch.tensor(float(tb_b[k]))) for k in tb_b]
    rows.append(tensor_row(f'{label}loss', loss_a, loss_b))
    theirs_params = dict(theirs.named_parameters())
    grad_rows = [tensor_row(f'{label}grad {name}', p.grad if p.grad is not None else torch.zeros_like(p),
                            theirs_params[name].grad if theirs_params[name].grad is not None
                            else torch.zeros_like(p)) for name, p in ours.named_parameters()]
    worst = max(grad_rows, key=lambda r: (not r[2], r[1] if r[1] == r[1] else float('inf')))
    rows.append((f'{label}{len(grad_rows)} param grads, worst: {worst[0]}', worst[1],
                 all(r[2] for r in grad_rows)))
    return rows


def compare_all(openpcdet_dir: Path, frames: int, num_points: int, seed: int,
                cfg: Optional[EasyDict] = None, modes=('eval', 'train', 'train_rois')) -> List[Row]:
    cfg = cfg or load_cfg()
    point_rcnn = install_openpcdet(openpcdet_dir)
    ours, theirs = build_pair(cfg, point_rcnn, seed)
    batch = make_batch(cfg, frames, num_points, seed)
    rows = []
    if 'eval' in modes:
        rows += [(f'eval  {n}', r, ok) for n, r, ok in compare_eval(ours, theirs, batch)]
    if 'train' in modes:
        rows += [(f'train {n}', r, ok) for n, r, ok in compare_train(ours, theirs, batch, seed, '')]
    if 'train_rois' in modes:
        rows += [(f'train {n}', r, ok) for n, r, ok in compare_train(
            ours, theirs, given_rois(batch, 32, seed), seed, '[given rois] ')]
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--openpcdet', type=Path, default=os.environ.get('OPENPCDET_ROOT'),
                        help='OpenPCDet checkout (folder holding pcdet/); default $OPENPCDET_ROOT')
    parser.add_argument('--cfg_file', type=Path, default=None, help='default: OpenPCDet\'s pointrcnn.yaml')
    parser.add_argument('--frames', type=int, default=2)
    parser.add_argument('--points', type=int, default=16384, help='points per frame')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--modes', nargs='+', default=['eval', 'train', 'train_rois'])
    args = parser.parse_args()
    if args.openpcdet is None:
        parser.error('--openpcdet (or OPENPCDET_ROOT) is required')
    torch.set_num_threads(args.threads)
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
    print(f"{'comparison':100s} {'rel L2':>10s}  ok")
    all_ok = True
    for name, rel, ok in rows:
        all_ok &= bool(ok)
        print(f'{name:100s} {rel:10.2e}  {"yes" if ok else "NO"}')
    print('\nALL EQUAL' if all_ok else '\nMISMATCH')
    return 0 if all_ok else 1


if __name__ == '__main__':
    sys.exit(main())
