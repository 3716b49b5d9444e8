"""Overfit check of PV-RCNN on simulated KITTI frames (issue #11, point 5).

    python benchmarks/overfit_pv_rcnn.py [--work_dir DIR] [--frames 4] [--epochs 60] [--lr 3e-3]
                                         [--eval_every N] [--bn trained|recal] [--save F] [--set KEY VALUE ...]

Simulates `--frames` KITTI-format frames (`python -m pcdet_trail.datasets.synthetic`), creates the infos with
the dataset's own command, builds the dataloader from cfgs/kitti_models/pv_rcnn_tiny.yaml (augmentation off,
the evaluation split = the same frames), trains with a plain Adam loop (one-cycle lr, grad clip 10) and
records every tb_dict loss term (rpn_loss_cls/loc/dir, point_loss_cls, rcnn_loss_cls/reg/corner; the RoI
box terms over the steps with foreground RoIs only), then evaluates the frames with `dataset.evaluation`
(every `--eval_every` epochs too: the AP curve), once with the BN running statistics as trained and once
re-estimated on the frames (`overfit_point_detectors.evaluate`): Car 3D AP, R40, moderate
(`Car_3d/moderate_R40`), goal >= 90 on the frames listed `--kitti_repeat` times, for the BN mode `--bn`
(OpenPCDet's KITTI metric cannot reach 100 with fewer than 40 gt boxes; see overfit_voxel_detectors.py).
Prints the mean of every loss term over the first and last tenth of the epochs and whether each fell.
Exit status 1 when the goal is missed or a loss term did not fall.
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from overfit_point_detectors import evaluate, first_last, format_eval  # noqa: E402  (AP, both BN modes)
from overfit_voxel_detectors import (  # noqa: E402  (same data preparation and metric)
    kitti_gt_as_detections, kitti_metric, overfit_cfg, prepare_data)
from pcdet_trail.config import cfg_from_list  # noqa: E402
from pcdet_trail.datasets import build_dataloader  # noqa: E402
from pcdet_trail.models import build_network, load_data_to_device  # noqa: E402
from pcdet_trail.utils import common_utils  # noqa: E402

SPEC = dict(cfg='cfgs/kitti_models/pv_rcnn_tiny.yaml', format='kitti', metric='Car_3d/moderate_R40', goal=90.0,
            infos=['-m', 'pcdet_trail.datasets.kitti.kitti_dataset', 'create_kitti_infos',
                   'cfgs/dataset_configs/kitti_dataset.yaml'])
LOSS_TERMS = ('rpn_loss_cls', 'rpn_loss_loc', 'rpn_loss_dir', 'point_loss_cls', 'rcnn_loss_cls', 'rcnn_loss_reg',
              'rcnn_loss_corner')


def train(model: torch.nn.Module, loader, epochs: int, lr: float, eval_every: int = 0, eval_fn=None,
          save: Path = None) -> Dict[str, List[List[float]]]:
    """Adam + one-cycle lr + grad clip 10; returns {term: [per-epoch list of values]} incl. 'loss'.
    Every `eval_every` epochs (0: never) `eval_fn()` is printed (the AP curve) and the model saved to `save`."""
    total = epochs * len(loader)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=0.0)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=lr, total_steps=total, pct_start=0.15)
    model.train()
    history: Dict[str, List[List[float]]] = {}
    start = time.time()
    for epoch in range(epochs):
        for values in history.values():
            values.append([])
        for batch in loader:
            load_data_to_device(batch, 'cpu')
            optimizer.zero_grad()
            ret, tb_dict, _ = model(batch)
            ret['loss'].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
            optimizer.step()
            schedule.step()
            model.update_global_step()
            logged = [k for k in LOSS_TERMS if k in tb_dict and (k != 'rcnn_loss_reg' or 'rcnn_loss_corner' in tb_dict)]
            for key, value in [('loss', ret['loss'].item())] + [(k, tb_dict[k]) for k in logged]:  # box terms:
                # only steps with fg RoIs (rcnn_loss_reg is 0 without them, rcnn_loss_corner absent)
                if key not in history:
                    history[key] = [[] for _ in range(epoch + 1)]
                history[key][-1].append(float(value))
        terms = '  '.join(f'{k} {np.mean(v[-1]):.4f}' for k, v in history.items() if v[-1])
        print(f'  epoch {epoch + 1:3d}/{epochs}  {terms}  ({time.time() - start:.0f} s, '
              f'{time.process_time():.0f} CPU s)', flush=True)
        if eval_every and (epoch + 1) % eval_every == 0 and epoch + 1 < epochs:
            if save:
                torch.save({'model_state': model.state_dict(), 'epoch': epoch + 1}, save)
            print(f'  eval after epoch {epoch + 1}: {eval_fn()}', flush=True)
    return history


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--work_dir', type=Path, default=None, help='where to simulate (default: a temp dir)')
    parser.add_argument('--frames', type=int, default=4)
    parser.add_argument('--epochs', type=int, default=60)
    parser.add_argument('--batch_size', type=int, default=2)
    parser.add_argument('--lr', type=float, default=3e-3, help='peak Adam lr')
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--kitti_repeat', type=int, default=10, help='KITTI frames listed this many times')
    parser.add_argument('--bn', choices=['trained', 'recal'], default='recal',
                        help="BN statistics of the headline AP: re-estimated on the frames (default, as "
                             "overfit_voxel_detectors.py) or the running ones as trained; both are printed")
    parser.add_argument('--eval_every', type=int, default=0, help='also evaluate every N epochs (the AP curve)')
    parser.add_argument('--save', type=Path, default=None, help='write the trained model_state here')
    parser.add_argument('--set', dest='set_cfgs', nargs=argparse.REMAINDER, default=None,
                        help='cfg overrides KEY VALUE ... (as scripts/train.py --set), e.g. MODEL.PFE.NUM_KEYPOINTS 512')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix='overfit_pvrcnn_') as tmp:
        data_dir = (args.work_dir or Path(tmp)) / 'kitti'
        print(f'== PV-RCNN: simulating {args.frames} KITTI frames in {data_dir}', flush=True)
        prepare_data(SPEC, data_dir, args.frames, args.seed)
        cfg = overfit_cfg(SPEC, data_dir)
        if args.set_cfgs:
            cfg_from_list(args.set_cfgs, cfg)
        common_utils.set_random_seed(args.seed)
        logger = common_utils.create_logger(log_level=30)
        _, train_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size,
                                              dist=False, workers=0, seed=args.seed, logger=logger, training=True)
        test_set, test_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size,
                                                    dist=False, workers=0, logger=logger, training=False)
        model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_loader.dataset)
        print(f'   {cfg.MODEL.NAME} ({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M params), '
              f'{len(train_loader.dataset)} frames, {args.epochs} epochs, batch {args.batch_size}, lr {args.lr}',
              flush=True)
        def eval_fn() -> str:
            return format_eval(evaluate(model, train_loader, test_set, test_loader, cfg.CLASS_NAMES,
                                        SPEC['metric'], args.kitti_repeat), args.kitti_repeat)
        history = train(model, train_loader, args.epochs, args.lr, args.eval_every, eval_fn, args.save)
        if args.save:
            torch.save({'model_state': model.state_dict(), 'epoch': args.epochs}, args.save)
        results = evaluate(model, train_loader, test_set, test_loader, cfg.CLASS_NAMES, SPEC['metric'],
                           args.kitti_repeat)
        print(f'final eval: {format_eval(results, args.kitti_repeat)}')
        headline, other = ('bn_recal', 'bn_trained') if args.bn == 'recal' else ('bn_trained', 'bn_recal')
        raw, value = results[headline]['raw'], results[headline]['repeated']
        bound = kitti_metric(test_set, kitti_gt_as_detections(test_set), cfg.CLASS_NAMES, SPEC['metric'], 1)
    span = max(1, args.epochs // 10)
    print(f'\n| loss term | first {span} epochs | last {span} epochs | fell |\n|---|---|---|---|')
    all_fell = True
    for key in ('loss',) + LOSS_TERMS:
        first, last = first_last(history.get(key, []), span)
        fell = last < first
        all_fell &= fell
        print(f'| {key} | {first:.4f} | {last:.4f} | {"yes" if fell else "NO"} |')
    print(f'\nBN statistics {args.bn} (the other way, {other}: raw {results[other]["raw"]:.4f}, '
          f'x{args.kitti_repeat} {results[other]["repeated"]:.4f})')
    print(f'{SPEC["metric"]} on the {len(test_set)} frames = {raw:.4f} '
          f'(ground truth as detections scores {bound:.4f}: fewer than 40 gt boxes)')
    print(f'{SPEC["metric"]} on the frames listed {args.kitti_repeat} times = {value:.4f}')
    ok = value >= SPEC['goal'] and all_fell
    print(f'goal {SPEC["metric"]} >= {SPEC["goal"]} and every loss term falls -> {"PASS" if ok else "FAIL"}')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
