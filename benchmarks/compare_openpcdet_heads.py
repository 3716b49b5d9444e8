"""Compare pcdet-trail's dense heads and post-processing with OpenPCDet's own, output by output.

    python benchmarks/compare_openpcdet_heads.py --openpcdet /path/to/OpenPCDet [--seed 0]

For kitti_models/second.yaml and waymo_models/second.yaml (AnchorHeadSingle) and
waymo_models/centerpoint.yaml (CenterHead) it builds the dense head twice, ours and OpenPCDet's module
files from the given checkout, copies our random weights into OpenPCDet's with `load_state_dict(strict=True)`
and feeds both the same full-size `spatial_features_2d` and padded `gt_boxes`:
* eval mode: anchors, `batch_cls_preds`, `batch_box_preds` (AnchorHeadSingle); the raw head outputs and
  `final_box_dicts` after top-k / range / score filter / NMS (CenterHead); for the anchor heads also
  `model_nms_utils.class_agnostic_nms` on the sigmoid scores with the cfg's POST_PROCESSING (what
  `Detector3DTemplate.post_processing` runs for these cfgs);
* train mode: the targets (`box_cls_labels` / `box_reg_targets` / `reg_weights`, or heatmaps / target
  boxes / inds / masks), every tb_dict loss and the gradient of every head parameter.

Only OpenPCDet's leaf module files run: its package `__init__` files are replaced by empty packages
pointing at the checkout's folders, and the compiled extensions are stubbed in `sys.modules` here
(`iou3d_nms_cuda.nms_gpu` by a shapely rotated-IoU greedy NMS, an independent reference for our numba one;
`roiaware_pool3d_cuda` and `SharedArray` by empty modules, never called). OpenPCDet calls `.cuda()` on
anchors and constants; on a CPU-only torch `Tensor.cuda` is made the identity inside this script.
Exit status 1 when a comparison exceeds the tolerance.
"""
import argparse
import copy
import importlib
import sys
import types
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from easydict import EasyDict  # noqa: E402

from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402

PACKAGES = ['pcdet', 'pcdet.utils', 'pcdet.ops', 'pcdet.ops.iou3d_nms', 'pcdet.ops.roiaware_pool3d', 'pcdet.models',
            'pcdet.models.dense_heads', 'pcdet.models.dense_heads.target_assigner', 'pcdet.models.model_utils']
REL_TOL = 1e-5  # max |ours - theirs| / max |theirs|: the same float32 arithmetic, up to summation order
Row = Tuple[str, float, float, bool]


# ------------------------------------------------------------------------------------- OpenPCDet import
def _bev_polygons(boxes: np.ndarray):
    import shapely
    corners = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]])
    local = corners[None] * boxes[:, None, 3:5]  # (N, 4, 2)
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    xy = np.stack([local[..., 0] * c - local[..., 1] * s, local[..., 0] * s + local[..., 1] * c], -1)
    return shapely.polygons(xy + boxes[:, None, 0:2])


def shapely_nms_gpu(boxes: torch.Tensor, keep: torch.Tensor, thresh: float) -> int:
    """Stand-in for `iou3d_nms_cuda.nms_gpu`: greedy rotated BEV NMS on score-sorted boxes (IoU > thresh
    suppresses), written into `keep`; returns the number kept."""
    import shapely
    b = boxes.detach().double().numpy()
    polys = _bev_polygons(b)
    areas = b[:, 3] * b[:, 4]
    radius = 0.5 * np.hypot(b[:, 3], b[:, 4])
    suppressed = np.zeros(len(b), dtype=bool)
    kept = []
    for i in range(len(b)):
        if suppressed[i]:
            continue
        kept.append(i)
        cand = np.nonzero(~suppressed[i + 1:])[0] + i + 1
        cand = cand[np.hypot(b[cand, 0] - b[i, 0], b[cand, 1] - b[i, 1]) < radius[cand] + radius[i]]
        if len(cand) == 0:
            continue
        inter = shapely.area(shapely.intersection(polys[i], polys[cand]))
        iou = inter / np.maximum(areas[i] + areas[cand] - inter, 1e-6)
        suppressed[cand[iou > thresh]] = True
    keep[:len(kept)] = torch.tensor(kept, dtype=keep.dtype)
    return len(kept)


def import_openpcdet_modules(openpcdet_dir: Path) -> Dict[str, types.ModuleType]:
    """OpenPCDet's head-side module files, without its package `__init__` files or compiled extensions."""
    if not (openpcdet_dir / 'pcdet' / 'models' / 'dense_heads' / 'anchor_head_single.py').is_file():
        raise FileNotFoundError(f"--openpcdet {openpcdet_dir}: not an OpenPCDet checkout "
                                f"(pcdet/models/dense_heads/anchor_head_single.py missing)")
    for name in PACKAGES:
        package = types.ModuleType(name)
        package.__path__ = [str(openpcdet_dir.joinpath(*name.split('.')))]
        sys.modules[name] = package
    iou3d_cuda = types.ModuleType('pcdet.ops.iou3d_nms.iou3d_nms_cuda')
    iou3d_cuda.nms_gpu = shapely_nms_gpu
    sys.modules[iou3d_cuda.__name__] = iou3d_cuda
    sys.modules['pcdet.ops.roiaware_pool3d.roiaware_pool3d_cuda'] = types.ModuleType('roiaware_pool3d_cuda')
    sys.modules.setdefault('SharedArray', types.ModuleType('SharedArray'))
    if not torch.cuda.is_available():
        torch.Tensor.cuda = lambda self, *args, **kwargs: self  # OpenPCDet moves constants with .cuda()
    return {name: importlib.import_module(f'pcdet.models.{name}') for name in (
        'dense_heads.anchor_head_single', 'dense_heads.center_head', 'model_utils.model_nms_utils')}


# ---------------------------------------------------------------------------------------------- helpers
def diff_row(name: str, ours: torch.Tensor, theirs: torch.Tensor, tol: float = REL_TOL) -> Row:
    ours, theirs = ours.detach().double(), theirs.detach().double()
    if ours.shape != theirs.shape:
        return f'{name} shape {tuple(ours.shape)} vs {tuple(theirs.shape)}', float('nan'), float('nan'), False
    max_abs = (ours - theirs).abs().max().item() if ours.numel() else 0.0
    rel = max_abs / max(theirs.abs().max().item() if theirs.numel() else 0.0, 1e-12)
    return f'{name} {tuple(ours.shape)}', max_abs, rel, rel <= tol


def equal_row(name: str, ours: torch.Tensor, theirs: torch.Tensor) -> Row:
    same = ours.shape == theirs.shape and torch.equal(ours.long(), theirs.long())
    mismatches = int((ours.long() != theirs.long()).sum()) if ours.shape == theirs.shape else -1
    return f'{name} {tuple(ours.shape)} (exact, {mismatches} differ)', float(mismatches), 0.0, same


def scalar_rows(prefix: str, ours: dict, theirs: dict) -> List[Row]:
    rows = []
    for key in theirs:
        a, b = torch.tensor(float(ours.get(key, float('nan')))), torch.tensor(float(theirs[key]))
        rows.append(diff_row(f'{prefix}{key}', a.view(1), b.view(1), tol=1e-5))
    return rows


def grad_rows(ours: torch.nn.Module, theirs: torch.nn.Module) -> List[Row]:
    theirs_params = dict(theirs.named_parameters())
    worst = None
    for name, p in ours.named_parameters():
        row = diff_row(name, p.grad, theirs_params[name].grad, tol=1e-4)
        if worst is None or not row[2] <= worst[2]:
            worst = row
    return [(f'worst param grad: {worst[0]}', worst[1], worst[2], worst[3])]


def randomize_(module: torch.nn.Module, seed: int, cls_std: float, cls_bias: float) -> None:
    """Random weights and BN statistics (spread classification logits so thousands of boxes pass SCORE_THRESH)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in module.state_dict().items():
            if tensor.dtype != torch.float32:
                continue
            if name.endswith('running_var') or (name.endswith('weight') and tensor.dim() == 1):
                tensor.copy_(torch.rand(tensor.shape, generator=gen) + 0.5)
            elif name.endswith('running_mean') or name.endswith('bias'):
                is_cls = name.startswith('conv_cls') or 'hm.1' in name
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * 0.1 + (cls_bias if is_cls else 0.0))
            else:
                fan_in = tensor[0].numel()
                std = cls_std if (name.startswith('conv_cls') or 'hm.1' in name) else (1.0 / fan_in) ** 0.5
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * std)


def random_gt_boxes(cfg: EasyDict, batch_size: int, seed: int) -> torch.Tensor:
    """(B, M, 8) gt boxes of every class inside the range, zero-padded like collate_batch."""
    gen = np.random.default_rng(seed)
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float64)
    sizes = {1: (4.2, 1.8, 1.6), 2: (0.8, 0.7, 1.75), 3: (1.8, 0.7, 1.75)}
    counts = [int(gen.integers(10, 30)) for _ in range(batch_size)]
    gt = np.zeros((batch_size, max(counts) + 3, 8), dtype=np.float32)
    for b, n in enumerate(counts):
        cls = gen.integers(1, 4, size=n)
        xy = gen.uniform(pcr[0:2] + 2, pcr[3:5] - 2, size=(n, 2))
        dims = np.array([sizes[c] for c in cls]) * gen.uniform(0.85, 1.15, size=(n, 3))
        z = gen.uniform(-1.2, -0.5, size=n) if pcr[2] < -2.5 else gen.uniform(0.5, 1.5, size=n)
        heading = gen.uniform(-np.pi, np.pi, size=n)
        gt[b, :n] = np.concatenate([xy, z[:, None], dims, heading[:, None], cls[:, None]], axis=1)
    return torch.from_numpy(gt)


def features_for(cfg: EasyDict, grid: np.ndarray, stride: int, batch_size: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    nx, ny = int(grid[0]) // stride, int(grid[1]) // stride
    return torch.relu(torch.randn(batch_size, 512, ny, nx, generator=gen))


def grid_size_of(cfg: EasyDict) -> Tuple[np.ndarray, np.ndarray, list]:
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == 'transform_points_to_voxels'][0].VOXEL_SIZE
    return np.round((pcr[3:6] - pcr[0:3]) / np.asarray(voxel)).astype(np.int64), pcr, voxel


# ------------------------------------------------------------------------------------------ comparisons
def compare_anchor_head(cfg_path: str, theirs_mods: Dict, seed: int) -> List[Row]:
    from pcdet_trail.models.dense_heads import anchor_head_single
    from pcdet_trail.models.model_utils import model_nms_utils
    cfg = cfg_from_yaml_file(str(REPO_ROOT / cfg_path), EasyDict())
    grid, pcr, _ = grid_size_of(cfg)
    kwargs = dict(model_cfg=cfg.MODEL.DENSE_HEAD, input_channels=512, num_class=len(cfg.CLASS_NAMES),
                  class_names=cfg.CLASS_NAMES, grid_size=grid, point_cloud_range=pcr, predict_boxes_when_training=False)
    ours = anchor_head_single.AnchorHeadSingle(**copy.deepcopy(kwargs))
    theirs = theirs_mods['dense_heads.anchor_head_single'].AnchorHeadSingle(**copy.deepcopy(kwargs))
    randomize_(ours, seed, cls_std=0.08, cls_bias=-4.5)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    features = features_for(cfg, grid, 8, 2, seed)
    gt = random_gt_boxes(cfg, 2, seed)

    rows = [diff_row('anchors', ours._flat_anchors(), torch.cat(theirs.anchors, dim=-3).view(-1, 7), tol=0.0)]
    ours.eval(), theirs.eval()
    with torch.no_grad():
        a = ours({'spatial_features_2d': features.clone(), 'batch_size': 2})
        b = theirs({'spatial_features_2d': features.clone(), 'batch_size': 2})
    rows += [diff_row(k, a[k], b[k]) for k in ('batch_cls_preds', 'batch_box_preds')]
    rows += compare_nms(cfg, a, b, model_nms_utils, theirs_mods['model_utils.model_nms_utils'])

    ours.train(), theirs.train()
    a = ours({'spatial_features_2d': features.clone().requires_grad_(), 'batch_size': 2, 'gt_boxes': gt.clone()})
    b = theirs({'spatial_features_2d': features.clone().requires_grad_(), 'batch_size': 2, 'gt_boxes': gt.clone()})
    rows.append(equal_row('box_cls_labels', ours.forward_ret_dict['box_cls_labels'],
                          theirs.forward_ret_dict['box_cls_labels']))
    rows += [diff_row(k, ours.forward_ret_dict[k], theirs.forward_ret_dict[k]) for k in ('box_reg_targets', 'reg_weights')]
    loss_a, tb_a = ours.get_loss()
    loss_b, tb_b = theirs.get_loss()
    rows += scalar_rows('tb.', tb_a, tb_b)
    loss_a.backward()
    loss_b.backward()
    rows += grad_rows(ours, theirs)
    num_pos = int((ours.forward_ret_dict['box_cls_labels'] > 0).sum())
    return [(f'[{num_pos} positive anchors] ' + rows[0][0],) + rows[0][1:]] + rows[1:]


def compare_nms(cfg: EasyDict, ours_out: dict, theirs_out: dict, ours_nms, theirs_nms) -> List[Row]:
    """class_agnostic_nms on the sigmoid max score, as post_processing runs it for MULTI_CLASSES_NMS False."""
    post = cfg.MODEL.POST_PROCESSING
    rows = []
    for index in range(ours_out['batch_cls_preds'].shape[0]):
        results = []
        for out, nms in ((ours_out, ours_nms), (theirs_out, theirs_nms)):
            scores, _ = torch.max(torch.sigmoid(out['batch_cls_preds'][index]), dim=-1)
            selected, selected_scores = nms.class_agnostic_nms(
                box_scores=scores, box_preds=out['batch_box_preds'][index], nms_config=post.NMS_CONFIG,
                score_thresh=post.SCORE_THRESH)
            results.append((torch.as_tensor(selected).long(), selected_scores, int((scores >= post.SCORE_THRESH).sum())))
        (sel_a, sc_a, n_in), (sel_b, sc_b, _) = results
        rows.append(equal_row(f'post_processing[{index}] selected of {n_in} scored', sel_a, sel_b))
        rows.append(diff_row(f'post_processing[{index}] scores', sc_a, sc_b))
    return rows


def compare_center_head(cfg_path: str, theirs_mods: Dict, seed: int) -> List[Row]:
    from pcdet_trail.models.dense_heads import center_head
    cfg = cfg_from_yaml_file(str(REPO_ROOT / cfg_path), EasyDict())
    grid, pcr, voxel = grid_size_of(cfg)
    kwargs = dict(model_cfg=cfg.MODEL.DENSE_HEAD, input_channels=512, num_class=len(cfg.CLASS_NAMES),
                  class_names=cfg.CLASS_NAMES, grid_size=grid, point_cloud_range=pcr, voxel_size=voxel,
                  predict_boxes_when_training=False)
    ours = center_head.CenterHead(**copy.deepcopy(kwargs))
    theirs = theirs_mods['dense_heads.center_head'].CenterHead(**copy.deepcopy(kwargs))
    randomize_(ours, seed, cls_std=0.02, cls_bias=-2.0)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    features = features_for(cfg, grid, 8, 2, seed)
    gt = random_gt_boxes(cfg, 2, seed)

    rows = []
    ours.eval(), theirs.eval()
    with torch.no_grad():
        a = ours({'spatial_features_2d': features.clone(), 'batch_size': 2})
        b = theirs({'spatial_features_2d': features.clone(), 'batch_size': 2})
    for name in ours.forward_ret_dict['pred_dicts'][0]:
        rows.append(diff_row(f'pred_dicts[0].{name}', ours.forward_ret_dict['pred_dicts'][0][name],
                             theirs.forward_ret_dict['pred_dicts'][0][name]))
    for k, (da, db) in enumerate(zip(a['final_box_dicts'], b['final_box_dicts'])):
        rows.append(equal_row(f'final_box_dicts[{k}].pred_labels', da['pred_labels'], db['pred_labels']))
        rows += [diff_row(f'final_box_dicts[{k}].{key}', da[key], db[key]) for key in ('pred_boxes', 'pred_scores')]

    ours.train(), theirs.train()
    ours({'spatial_features_2d': features.clone(), 'batch_size': 2, 'gt_boxes': gt.clone()})
    theirs({'spatial_features_2d': features.clone(), 'batch_size': 2, 'gt_boxes': gt.clone()})
    ta, tb = ours.forward_ret_dict['target_dicts'], theirs.forward_ret_dict['target_dicts']
    rows += [diff_row(f'targets.{k}[0]', ta[k][0], tb[k][0], tol=0.0 if k == 'heatmaps' else REL_TOL)
             for k in ('heatmaps', 'target_boxes', 'target_boxes_src')]
    rows += [equal_row(f'targets.{k}[0]', ta[k][0], tb[k][0]) for k in ('inds', 'masks')]
    loss_a, tb_a = ours.get_loss()
    loss_b, tb_b = theirs.get_loss()
    rows += scalar_rows('tb.', tb_a, tb_b)
    loss_a.backward()
    loss_b.backward()
    rows += grad_rows(ours, theirs)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--openpcdet', type=Path, required=True, help='path to an OpenPCDet checkout')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    theirs = import_openpcdet_modules(args.openpcdet.resolve())

    all_ok = True
    jobs = [('cfgs/kitti_models/second.yaml', compare_anchor_head), ('cfgs/waymo_models/second.yaml', compare_anchor_head),
            ('cfgs/waymo_models/centerpoint.yaml', compare_center_head)]
    for cfg_path, fn in jobs:
        rows = fn(cfg_path, theirs, args.seed)
        print(f'\n== {cfg_path} ({fn.__name__})')
        print(f'{"quantity":78s} {"max |diff|":>12s} {"rel":>10s}  ok')
        for name, max_abs, rel, ok in rows:
            print(f'{name:78s} {max_abs:12.3e} {rel:10.2e}  {"yes" if ok else "NO"}')
            all_ok &= bool(ok)
    print('\nALL MATCH' if all_ok else '\nMISMATCHES FOUND')
    return 0 if all_ok else 1


if __name__ == '__main__':
    sys.exit(main())
