"""Overfit check of Voxel R-CNN and the CenterHead-RPN two-stage models on simulated data (issue #37, point 4).

    python benchmarks/overfit_voxel_rcnn.py [--only voxel_rcnn|pv_rcnn_centerhead|voxel_rcnn_dyn] [--work_dir DIR]
                                            [--frames 4] [--epochs N] [--lr LR] [--threads 2]

For each model: simulate `--frames` frames (`python -m pcdet_trail.datasets.synthetic`), create the infos with the
dataset's own command, build the dataloader from the tiny cfg (augmentation off, the evaluation split = the same
frames; `overfit_voxel_detectors.overfit_cfg`), train with Adam + one-cycle lr + grad clip 10
(`overfit_voxel_detectors.train`), re-estimate the BatchNorm statistics on the frames
(`overfit_voxel_detectors.recalibrate_batchnorm`), then evaluate them with `dataset.evaluation`:
* `voxel_rcnn`: cfgs/kitti_models/voxel_rcnn_car_tiny.yaml on KITTI-format frames, Car 3D AP R40 moderate
  (`Car_3d/moderate_R40`) on the frames listed `--kitti_repeat` times (OpenPCDet's KITTI metric cannot reach 100
  with fewer than 40 gt boxes; see overfit_voxel_detectors.py), goal >= 90;
* `pv_rcnn_centerhead`: cfgs/waymo_models/pv_rcnn_with_centerhead_rpn_tiny.yaml on Waymo-format frames, Vehicle
  LEVEL_1 AP (`OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/AP`, a fraction), goal >= 0.90;
* `voxel_rcnn_dyn`: cfgs/waymo_models/voxel_rcnn_with_centerhead_dyn_voxel_tiny.yaml (DynMeanVFE), the same metric.
Also printed: the mean loss of the first and last epoch, and the RoI recall counters of the evaluation (how many gt
boxes a first-stage RoI / a refined box overlaps at IoU 0.3 / 0.5 / 0.7). Exit status 1 when a goal is missed or
the loss did not fall. Each model runs a few hundred training steps: minutes on 2 idle CPU threads, several times
that on a shared machine.
"""
import argparse
import copy
import sys
import tempfile
from pathlib import Path
from typing import Tuple

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import overfit_voxel_detectors as voxel  # noqa: E402  (data preparation, training loop, metrics)
from overfit_point_detectors import predict_with_recall  # noqa: E402
from pcdet_trail.datasets import build_dataloader  # noqa: E402
from pcdet_trail.models import build_network  # noqa: E402
from pcdet_trail.utils import common_utils  # noqa: E402

KITTI_INFOS = ['-m', 'pcdet_trail.datasets.kitti.kitti_dataset', 'create_kitti_infos',
               'cfgs/dataset_configs/kitti_dataset.yaml']
WAYMO_INFOS = ['-m', 'pcdet_trail.datasets.waymo.waymo_dataset', 'create_waymo_infos',
               'cfgs/dataset_configs/waymo_dataset.yaml']
WAYMO_METRIC = 'OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/AP'
MODELS = {
    'voxel_rcnn': dict(cfg='cfgs/kitti_models/voxel_rcnn_car_tiny.yaml', format='kitti', metric='Car_3d/moderate_R40',
                       goal=90.0, epochs=60, lr=3e-3, infos=KITTI_INFOS),
    'pv_rcnn_centerhead': dict(cfg='cfgs/waymo_models/pv_rcnn_with_centerhead_rpn_tiny.yaml', format='waymo',
                               metric=WAYMO_METRIC, goal=0.90, epochs=100, lr=5e-3, infos=WAYMO_INFOS),
    'voxel_rcnn_dyn': dict(cfg='cfgs/waymo_models/voxel_rcnn_with_centerhead_dyn_voxel_tiny.yaml', format='waymo',
                           metric=WAYMO_METRIC, goal=0.90, epochs=100, lr=5e-3, infos=WAYMO_INFOS),
}


def evaluate(model: torch.nn.Module, spec: dict, cfg, test_set, test_loader, repeat: int) -> Tuple[float, dict]:
    """(the goal metric, the recall counters) of the frames."""
    det_annos, recall = predict_with_recall(model, test_set, test_loader, cfg.CLASS_NAMES)
    if spec['format'] == 'kitti':
        bound = voxel.kitti_metric(test_set, voxel.kitti_gt_as_detections(test_set), cfg.CLASS_NAMES, spec['metric'], 1)
        raw = voxel.kitti_metric(test_set, det_annos, cfg.CLASS_NAMES, spec['metric'], 1)
        print(f'   {spec["metric"]} raw {raw:.2f} (ground truth as detections: {bound:.2f}, < 40 gt boxes)')
        return voxel.kitti_metric(test_set, det_annos, cfg.CLASS_NAMES, spec['metric'], repeat), recall
    _, ret_dict = test_set.evaluation(det_annos, cfg.CLASS_NAMES, eval_metric='waymo')
    return float(ret_dict[spec['metric']]), recall


def overfit_one(name: str, work_dir: Path, args) -> Tuple[float, bool]:
    spec = MODELS[name]
    data_dir = work_dir / spec['format']
    if not data_dir.is_dir():
        print(f'\n== simulating {args.frames} {spec["format"]} frames in {data_dir}', flush=True)
        voxel.prepare_data(spec, data_dir, args.frames, args.seed)
    cfg = voxel.overfit_cfg(spec, data_dir)
    common_utils.set_random_seed(args.seed)
    logger = common_utils.create_logger(log_level=30)
    _, train_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size, dist=False,
                                          workers=0, seed=args.seed, logger=logger, training=True)
    test_set, test_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size,
                                                dist=False, workers=0, logger=logger, training=False)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_loader.dataset)
    epochs, lr = args.epochs or spec['epochs'], args.lr or spec['lr']
    print(f'\n== {name}: {cfg.MODEL.NAME} ({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M params, '
          f'{[type(m).__name__ for m in model.module_list]}), {len(train_loader.dataset)} frames, {epochs} epochs, '
          f'batch {args.batch_size}, lr {lr}', flush=True)
    losses = voxel.train(model, train_loader, epochs, lr, log_every=max(1, len(train_loader) * 5))
    voxel.recalibrate_batchnorm(model, train_loader)
    value, recall = evaluate(model, spec, cfg, test_set, test_loader, args.kitti_repeat)
    first, last = np.mean(losses[:len(train_loader)]), np.mean(losses[-len(train_loader):])
    print(f'   loss first epoch {first:.4f} -> last epoch {last:.4f}')
    print('   recall ' + ' '.join(f'{k} {recall[k]}/{recall["gt"]}' for k in sorted(recall) if k != 'gt'))
    ok = value >= spec['goal'] and last < first
    print(f'   {spec["metric"]} = {value:.4f}; goal >= {spec["goal"]} -> {"PASS" if ok else "FAIL"}', flush=True)
    return value, ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--only', choices=sorted(MODELS), nargs='+', default=None)
    parser.add_argument('--work_dir', type=Path, default=None,
                        help='where to simulate (default: a temp dir); a kitti/ or waymo/ folder there is reused')
    parser.add_argument('--frames', type=int, default=4)
    parser.add_argument('--epochs', type=int, default=None, help='default: 60 (voxel_rcnn), 100 (the Waymo models)')
    parser.add_argument('--batch_size', type=int, default=2)
    parser.add_argument('--lr', type=float, default=None, help='peak Adam lr; default 3e-3 (KITTI), 5e-3 (Waymo)')
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--kitti_repeat', type=int, default=10, help='KITTI frames listed this many times')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    names = args.only or list(MODELS)
    with tempfile.TemporaryDirectory(prefix='overfit_') as tmp:
        work_dir = args.work_dir or Path(tmp)
        results = {name: overfit_one(name, work_dir, copy.copy(args)) for name in names}
    print('\n| model | metric | value | goal | result |\n|---|---|---|---|---|')
    for name, (value, ok) in results.items():
        spec = MODELS[name]
        print(f'| {name} | {spec["metric"]} | {value:.4f} | >= {spec["goal"]} | {"PASS" if ok else "FAIL"} |')
    return 0 if all(ok for _, ok in results.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
