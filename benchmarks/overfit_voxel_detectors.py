"""Overfit check of the voxel detectors on simulated data (issue point 4).

    python benchmarks/overfit_voxel_detectors.py [--only second|centerpoint] [--work_dir DIR] [--epochs N]

For each detector: simulate 4 frames (`python -m pcdet_trail.datasets.synthetic`), create the infos with
the dataset's own command, build the dataloader with `build_dataloader` from the tiny cfg
(cfgs/kitti_models/second_tiny.yaml, cfgs/waymo_models/centerpoint_tiny.yaml; augmentation off, the
evaluation split = the same 4 frames), train with a plain Adam loop, then evaluate those frames with
`dataset.evaluation` and print the loss curve and the metric:
* SECOND on KITTI-format frames: Car 3D AP, R40, moderate (`Car_3d/moderate_R40`), goal >= 90;
* CenterPoint on Waymo-format frames: Vehicle LEVEL_1 AP (`OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/AP`),
  goal >= 0.90 (the Waymo metric is a fraction).
Two details matter on 4 frames:
* BatchNorm running statistics (momentum 0.01, OpenPCDet's) lag far behind after ~100 steps, so before
  evaluation they are re-estimated over the 4 frames (a forward pass in train mode with cumulative
  averaging, no gradient step): `recalibrate_batchnorm`.
* OpenPCDet's KITTI metric cannot reach 100 with fewer than ~40 gt boxes: `get_thresholds` yields one
  threshold per recalled gt, and AP_R40 sums the first 40 of them, so even the ground truth itself scores
  about N/40 when N < 40 (the 4 simulated frames hold ~13 moderate cars). The metric is therefore also
  computed with the frames listed `--kitti_repeat` times (same frames, same detections, the PR curve
  sampled as on a real split); both numbers are printed, with the ground-truth-as-detections bound
  of the raw one, and the goal applies to the repeated one.
Exit status 1 when a goal is missed. About 10 minutes on 2 idle CPU threads (SECOND 100 steps ~1.5 min,
CenterPoint 300 steps ~7 min, plus simulation and evaluation); several times that on a shared machine.
"""
import argparse
import copy
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Tuple

import numpy as np
import torch
from easydict import EasyDict

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402
from pcdet_trail.datasets import build_dataloader  # noqa: E402
from pcdet_trail.models import build_network, load_data_to_device  # noqa: E402
from pcdet_trail.utils import common_utils  # noqa: E402

DETECTORS = {
    'second': dict(cfg='cfgs/kitti_models/second_tiny.yaml', format='kitti', metric='Car_3d/moderate_R40', goal=90.0,
                   epochs=50, lr=3e-3,
                   infos=['-m', 'pcdet_trail.datasets.kitti.kitti_dataset', 'create_kitti_infos',
                          'cfgs/dataset_configs/kitti_dataset.yaml']),
    'centerpoint': dict(cfg='cfgs/waymo_models/centerpoint_tiny.yaml', format='waymo',
                        metric='OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/AP', goal=0.90, epochs=150, lr=5e-3,
                        infos=['-m', 'pcdet_trail.datasets.waymo.waymo_dataset', 'create_waymo_infos',
                               'cfgs/dataset_configs/waymo_dataset.yaml']),
}


def run(cmd: List[str]) -> None:
    result = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"command failed ({result.returncode}): {' '.join(cmd)}\n{result.stderr[-2000:]}")


def prepare_data(spec: dict, data_dir: Path, frames: int, seed: int) -> None:
    """Simulated frames + infos, with the project's own commands."""
    run([sys.executable, '-m', 'pcdet_trail.datasets.synthetic', '--out', str(data_dir), '--format', spec['format'],
         '--frames', str(frames), '--seed', str(seed)])
    run([sys.executable, *spec['infos'], '--data_path', str(data_dir)])


def overfit_cfg(spec: dict, data_dir: Path) -> EasyDict:
    """The tiny cfg on `data_dir`, no augmentation, evaluated on its own training frames."""
    cfg = cfg_from_yaml_file(str(REPO_ROOT / spec['cfg']), EasyDict())
    data_cfg = cfg.DATA_CONFIG
    data_cfg.DATA_PATH = str(data_dir)
    data_cfg.DATA_AUGMENTOR.DISABLE_AUG_LIST = [aug.NAME for aug in data_cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST]
    if spec['format'] == 'kitti':  # the simulator splits frames into train/val: use all for both
        both = ['kitti_infos_train.pkl', 'kitti_infos_val.pkl']
        data_cfg.INFO_PATH = EasyDict(train=both, test=both)
    else:
        data_cfg.DATA_SPLIT = EasyDict(train='train', test='train')
        data_cfg.SAMPLED_INTERVAL = EasyDict(train=1, test=1)
    return cfg


def train(model: torch.nn.Module, loader, epochs: int, lr: float, log_every: int) -> List[float]:
    """Adam with a short warm-up and cosine decay, gradient clipping at 10 (GRAD_NORM_CLIP)."""
    total = epochs * len(loader)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=0.0)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=lr, total_steps=total, pct_start=0.15)
    model.train()
    losses, step, start = [], 0, time.time()
    for epoch in range(epochs):
        for batch in loader:
            load_data_to_device(batch, 'cpu')
            optimizer.zero_grad()
            ret, tb_dict, _ = model(batch)
            ret['loss'].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
            optimizer.step()
            schedule.step()
            model.update_global_step()
            losses.append(ret['loss'].item())
            step += 1
            if step % log_every == 0 or step == total:
                print(f'  step {step:4d}/{total}  loss {np.mean(losses[-log_every:]):.4f}  '
                      f'({time.time() - start:.0f} s)', flush=True)
    return losses


def recalibrate_batchnorm(model: torch.nn.Module, loader) -> None:
    """Replace every BN's running mean/var by the average over one pass of `loader` (train-mode forward)."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [bn.momentum for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative moving average
    model.train()
    with torch.no_grad():
        for batch in loader:
            load_data_to_device(batch, 'cpu')
            model(batch)
    for bn, momentum in zip(bns, momenta):
        bn.momentum = momentum


def predict(model: torch.nn.Module, dataset, loader, class_names: List[str]) -> List[dict]:
    model.eval()
    det_annos = []
    with torch.no_grad():
        for batch in loader:
            load_data_to_device(batch, 'cpu')
            pred_dicts, _ = model(batch)
            det_annos += dataset.generate_prediction_dicts(batch, pred_dicts, class_names)
    return det_annos


def kitti_gt_as_detections(dataset) -> List[dict]:
    """The infos' own annotations as KITTI det annos (distinct scores): the best any detector can score."""
    det_annos = []
    for info in dataset.kitti_infos:
        annos = info['annos']
        keep = annos['name'] != 'DontCare'
        det = {k: np.asarray(annos[k])[keep] for k in ('name', 'truncated', 'occluded', 'alpha', 'bbox',
                                                         'dimensions', 'location', 'rotation_y')}
        det.update(score=1.0 - 1e-3 * np.arange(int(keep.sum())), boxes_lidar=annos['gt_boxes_lidar'],
                   frame_id=info['point_cloud']['lidar_idx'])
        det_annos.append(det)
    return det_annos


def kitti_metric(dataset, det_annos: List[dict], class_names: List[str], key: str, repeat: int) -> float:
    """`key` of dataset.evaluation with the frames listed `repeat` times (det annos are matched by frame_id)."""
    infos = dataset.kitti_infos
    dataset.kitti_infos = infos * repeat
    try:
        return float(dataset.evaluation(det_annos, class_names)[1][key])
    finally:
        dataset.kitti_infos = infos


def overfit_one(name: str, work_dir: Path, args) -> Tuple[float, bool]:
    spec = DETECTORS[name]
    data_dir = work_dir / spec['format']
    print(f'\n== {name}: simulating {args.frames} {spec["format"]} frames in {data_dir}', flush=True)
    prepare_data(spec, data_dir, args.frames, args.seed)
    cfg = overfit_cfg(spec, data_dir)
    common_utils.set_random_seed(args.seed)
    logger = common_utils.create_logger(log_level=30)
    _, train_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size, dist=False,
                                          workers=0, seed=args.seed, logger=logger, training=True)
    test_set, test_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size,
                                                dist=False, workers=0, logger=logger, training=False)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_loader.dataset)
    epochs, lr = args.epochs or spec['epochs'], args.lr or spec['lr']
    print(f'   {cfg.MODEL.NAME} ({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M params), '
          f'{len(train_loader.dataset)} frames, {epochs} epochs, batch {args.batch_size}, lr {lr}', flush=True)
    losses = train(model, train_loader, epochs, lr, log_every=max(1, len(train_loader) * 5))
    recalibrate_batchnorm(model, train_loader)
    det_annos = predict(model, test_set, test_loader, cfg.CLASS_NAMES)
    result_str, ret_dict = test_set.evaluation(det_annos, cfg.CLASS_NAMES,
                                               eval_metric=cfg.MODEL.POST_PROCESSING.get('EVAL_METRIC', 'kitti'))
    value = float(ret_dict[spec['metric']])
    print(result_str if args.verbose else '')
    first, last = np.mean(losses[:len(train_loader)]), np.mean(losses[-len(train_loader):])
    print(f'   loss first epoch {first:.4f} -> last epoch {last:.4f}')
    print(f'   {spec["metric"]} on the {len(test_set)} frames = {value:.4f}')
    if spec['format'] == 'kitti':
        bound = kitti_metric(test_set, kitti_gt_as_detections(test_set), cfg.CLASS_NAMES, spec['metric'], 1)
        value = kitti_metric(test_set, det_annos, cfg.CLASS_NAMES, spec['metric'], args.kitti_repeat)
        print(f'   (ground truth as detections scores {bound:.4f} there: fewer than 40 gt boxes)')
        print(f'   {spec["metric"]} on the frames listed {args.kitti_repeat} times = {value:.4f}')
    ok = value >= spec['goal'] and last < first
    print(f'   goal {spec["metric"]} >= {spec["goal"]} -> {"PASS" if ok else "FAIL"}', flush=True)
    return value, ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--only', choices=sorted(DETECTORS), default=None)
    parser.add_argument('--work_dir', type=Path, default=None, help='where to simulate (default: a temp dir)')
    parser.add_argument('--frames', type=int, default=4)
    parser.add_argument('--epochs', type=int, default=None, help='default: 50 (second), 150 (centerpoint)')
    parser.add_argument('--batch_size', type=int, default=2)
    parser.add_argument('--lr', type=float, default=None, help='peak Adam lr; default: 3e-3 (second), 5e-3 (centerpoint)')
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--kitti_repeat', type=int, default=10, help='KITTI frames listed this many times')
    parser.add_argument('--verbose', action='store_true', help='print the full evaluation report')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    names = [args.only] if args.only else ['second', 'centerpoint']
    with tempfile.TemporaryDirectory(prefix='overfit_') as tmp:
        work_dir = args.work_dir or Path(tmp)
        results = {name: overfit_one(name, work_dir, copy.copy(args)) for name in names}
    print('\n| detector | metric | value | goal | result |\n|---|---|---|---|---|')
    for name, (value, ok) in results.items():
        spec = DETECTORS[name]
        print(f'| {name} | {spec["metric"]} | {value:.4f} | >= {spec["goal"]} | {"PASS" if ok else "FAIL"} |')
    return 0 if all(ok for _, ok in results.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
