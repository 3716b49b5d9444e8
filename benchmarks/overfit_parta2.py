"""Overfit check of Part-A2 on simulated KITTI frames (issue 37, point 4).

    python benchmarks/overfit_parta2.py [--only parta2|parta2_free] [--work_dir DIR] [--frames 4] [--epochs N]
                                        [--lr LR] [--eval_every N] [--bn trained|recal] [--save F]
                                        [--set KEY VALUE ...]

Simulates `--frames` KITTI-format frames (`python -m pcdet_trail.datasets.synthetic`) and their infos with the
project's own commands, builds the dataloader from cfgs/kitti_models/PartA2_tiny.yaml (anchor-based PartA2Net)
or cfgs/kitti_models/PartA2_free_tiny.yaml (anchor-free, OpenPCDet's PointRCNN detector with the Part-A2 heads),
augmentation off and the evaluation split = the same frames (benchmarks/overfit_voxel_detectors.py's data
preparation), trains with Adam + one-cycle lr + gradient clipping at 10, recording every tb_dict loss term
(rpn_loss_cls/loc/dir, point_loss_cls/part/box, rcnn_loss_cls/reg/corner; the RoI box terms over the steps
with foreground RoIs only), then evaluates the frames with `dataset.evaluation`, with the BN running statistics
as trained and re-estimated on the frames (benchmarks/overfit_point_detectors.py's `evaluate`; `--bn` picks the
headline): Car 3D AP, R40, moderate (`Car_3d/moderate_R40`), raw and on the frames listed `--kitti_repeat`
times (OpenPCDet's KITTI metric cannot reach 100 with fewer than 40 gt boxes; see overfit_voxel_detectors.py).
`--eval_every N` prints the AP curve. Goal: every loss term falls and the repeated-frame AP >= 90.
Exit status 1 when a goal is missed.
"""
import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Sequence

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

INFOS = ['-m', 'pcdet_trail.datasets.kitti.kitti_dataset', 'create_kitti_infos',
         'cfgs/dataset_configs/kitti_dataset.yaml']
DETECTORS = {
    'parta2': dict(cfg='cfgs/kitti_models/PartA2_tiny.yaml', format='kitti', metric='Car_3d/moderate_R40', goal=90.0,
                   infos=INFOS, epochs=60, lr=3e-3,
                   terms=('rpn_loss_cls', 'rpn_loss_loc', 'rpn_loss_dir', 'point_loss_cls', 'point_loss_part',
                          'rcnn_loss_cls', 'rcnn_loss_reg', 'rcnn_loss_corner')),
    'parta2_free': dict(cfg='cfgs/kitti_models/PartA2_free_tiny.yaml', format='kitti', metric='Car_3d/moderate_R40',
                        goal=90.0, infos=INFOS, epochs=200, lr=5e-3,
                        terms=('point_loss_cls', 'point_loss_part', 'point_loss_box', 'rcnn_loss_cls',
                               'rcnn_loss_reg', 'rcnn_loss_corner')),
}


def train(model: torch.nn.Module, loader, epochs: int, lr: float, terms: Sequence[str], eval_every: int = 0,
          eval_fn=None) -> Dict[str, List[List[float]]]:
    """Adam + one-cycle (15% warm-up) + clip 10; returns {term: per-epoch lists of values}, 'loss' included.
    The RoI box terms are recorded only on steps with foreground RoIs (rcnn_loss_corner present)."""
    history: Dict[str, List[List[float]]] = {k: [] for k in ('loss',) + tuple(terms)}
    total = epochs * len(loader)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=0.0)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=lr, total_steps=total, pct_start=0.15)
    model.train()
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
            history['loss'][-1].append(ret['loss'].item())
            for key in terms:
                if key in tb_dict and (key != 'rcnn_loss_reg' or 'rcnn_loss_corner' in tb_dict):
                    history[key][-1].append(float(tb_dict[key]))
        if (epoch + 1) % 5 == 0 or epoch == 0 or epoch + 1 == epochs:
            logged = '  '.join(f'{k} {np.mean(v[-1]):.3f}' for k, v in history.items() if v[-1])
            print(f'  epoch {epoch + 1:3d}/{epochs}  {logged}  ({time.time() - start:.0f} s, '
                  f'{time.process_time():.0f} CPU s)', flush=True)
        if eval_every and (epoch + 1) % eval_every == 0 and epoch + 1 < epochs:
            print(f'  eval after epoch {epoch + 1}: {eval_fn()}', flush=True)
    return history


def overfit_one(name: str, work_dir: Path, args) -> bool:
    spec = DETECTORS[name]
    data_dir = work_dir / 'kitti'
    if not (data_dir / 'kitti_infos_train.pkl').is_file():
        print(f'== simulating {args.frames} KITTI frames in {data_dir}', flush=True)
        prepare_data(spec, data_dir, args.frames, args.seed)
    cfg = overfit_cfg(spec, data_dir)
    if args.set_cfgs:
        cfg_from_list(args.set_cfgs, cfg)
    common_utils.set_random_seed(args.seed)
    logger = common_utils.create_logger(log_level=30)
    _, train_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size, dist=False,
                                          workers=0, seed=args.seed, logger=logger, training=True)
    test_set, test_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size,
                                                dist=False, workers=0, logger=logger, training=False)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_loader.dataset)
    epochs, lr = args.epochs or spec['epochs'], args.lr or spec['lr']
    print(f'== {name}: {cfg.MODEL.NAME} from {spec["cfg"]} ({sum(p.numel() for p in model.parameters()) / 1e6:.2f} '
          f'M params), {len(train_loader.dataset)} frames, {epochs} epochs, batch {args.batch_size}, lr {lr}',
          flush=True)

    def eval_fn() -> str:
        return format_eval(evaluate(model, train_loader, test_set, test_loader, cfg.CLASS_NAMES, spec['metric'],
                                    args.kitti_repeat), args.kitti_repeat)

    history = train(model, train_loader, epochs, lr, spec['terms'], args.eval_every, eval_fn)
    if args.save:
        torch.save({'model_state': model.state_dict(), 'epoch': epochs}, args.save)
    results = evaluate(model, train_loader, test_set, test_loader, cfg.CLASS_NAMES, spec['metric'], args.kitti_repeat)
    print(f'final eval: {format_eval(results, args.kitti_repeat)}')
    headline = 'bn_recal' if args.bn == 'recal' else 'bn_trained'
    raw, value = results[headline]['raw'], results[headline]['repeated']
    bound = kitti_metric(test_set, kitti_gt_as_detections(test_set), cfg.CLASS_NAMES, spec['metric'], 1)
    span = max(1, epochs // 10)
    print(f'\n| loss term | first {span} epochs | last {span} epochs | fell |\n|---|---|---|---|')
    all_fell = True
    for key in history:
        first, last = first_last(history[key], span)
        fell = last < first
        all_fell &= fell
        print(f'| {key} | {first:.4f} | {last:.4f} | {"yes" if fell else "NO"} |')
    print(f'\n{spec["metric"]} (BN {args.bn}) on the {len(test_set)} frames = {raw:.4f} (ground truth as '
          f'detections scores {bound:.4f}: fewer than 40 gt boxes); listed {args.kitti_repeat} times = {value:.4f}')
    ok = value >= spec['goal'] and all_fell
    print(f'goal {spec["metric"]} >= {spec["goal"]} and every loss term falls -> {"PASS" if ok else "FAIL"}\n',
          flush=True)
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--only', choices=sorted(DETECTORS), default=None)
    parser.add_argument('--work_dir', type=Path, default=None, help='where to simulate (default: a temp dir)')
    parser.add_argument('--frames', type=int, default=4)
    parser.add_argument('--epochs', type=int, default=None, help='default: 60 (parta2), 200 (parta2_free)')
    parser.add_argument('--batch_size', type=int, default=2)
    parser.add_argument('--lr', type=float, default=None,
                        help='peak Adam lr; default: 3e-3 (parta2), 5e-3 (parta2_free)')
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--kitti_repeat', type=int, default=10, help='KITTI frames listed this many times')
    parser.add_argument('--bn', choices=['trained', 'recal'], default='recal',
                        help='BN statistics of the headline AP (both are printed)')
    parser.add_argument('--eval_every', type=int, default=0, help='also evaluate every N epochs (the AP curve)')
    parser.add_argument('--save', type=Path, default=None, help='write the trained model_state here')
    parser.add_argument('--set', dest='set_cfgs', nargs=argparse.REMAINDER, default=None,
                        help='cfg overrides KEY VALUE ... (as scripts/train.py --set)')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    names = [args.only] if args.only else sorted(DETECTORS)
    with tempfile.TemporaryDirectory(prefix='overfit_parta2_') as tmp:
        work_dir = args.work_dir or Path(tmp)
        results = {name: overfit_one(name, work_dir, copy.copy(args)) for name in names}
    print('| detector | result |\n|---|---|')
    for name, ok in results.items():
        print(f'| {name} | {"PASS" if ok else "FAIL"} |')
    return 0 if all(results.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
