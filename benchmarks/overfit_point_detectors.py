"""Overfit check of PointRCNN on simulated KITTI data (issue #11, the PointRCNN half).

    python benchmarks/overfit_point_detectors.py [--work_dir DIR] [--frames 4] [--epochs 120] [--lr 5e-3]
                                                 [--eval_every N] [--bn trained|recal] [--save F] [--init F]
                                                 [--set KEY VALUE ...]

Simulates `--frames` KITTI-format frames and their infos with the project's own commands, builds the
dataloader from cfgs/kitti_models/pointrcnn_tiny.yaml (4096 points per frame; augmentation off; the
evaluation split = the same frames), trains with Adam + one-cycle and gradient clipping at 10, then
evaluates those frames with the KITTI evaluator. Reported: the mean of every loss term (point_loss_cls,
point_loss_box, rcnn_loss_cls, rcnn_loss_reg, rcnn_loss_corner) over the first and the last tenth of the
epochs (the RoI box terms over the steps that had foreground RoIs: without any they are 0 / absent), and
Car 3D AP (R40, moderate) on the frames, raw and with the frames listed `--kitti_repeat` times (the KITTI
metric's 40 recall points cap the AP of even perfect detections below ~40 gt boxes; see
benchmarks/overfit_voxel_detectors.py, whose data preparation, BN re-estimation and metric helpers are reused),
each with the BN running statistics as trained and re-estimated on the frames (`--bn` picks the headline one),
after training and every `--eval_every` epochs (the AP curve), with the RoI / RCNN recall counters.
Goal: every loss term falls and the repeated-frame Car_3d/moderate_R40 >= 90. Exit status 1 otherwise.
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

import overfit_voxel_detectors as voxel  # noqa: E402
from pcdet_trail.config import cfg_from_list  # noqa: E402
from pcdet_trail.datasets import build_dataloader  # noqa: E402
from pcdet_trail.models import build_network, load_data_to_device  # noqa: E402
from pcdet_trail.utils import common_utils  # noqa: E402

SPEC = dict(voxel.DETECTORS['second'], cfg='cfgs/kitti_models/pointrcnn_tiny.yaml')
LOSS_TERMS = ['point_loss_cls', 'point_loss_box', 'rcnn_loss_cls', 'rcnn_loss_reg', 'rcnn_loss_corner']
GOAL = 90.0


def predict_with_recall(model: torch.nn.Module, dataset, loader, class_names: List[str]) -> tuple:
    """Eval-mode detections of every frame -> (det_annos, summed recall counters {'gt', 'roi_0.3', ...})."""
    model.eval()
    det_annos, recall = [], {}
    with torch.no_grad():
        for batch in loader:
            load_data_to_device(batch, 'cpu')
            pred_dicts, recall_dict = model(batch)
            det_annos += dataset.generate_prediction_dicts(batch, pred_dicts, class_names)
            for key, value in recall_dict.items():
                recall[key] = recall.get(key, 0) + value
    return det_annos, recall


def evaluate(model: torch.nn.Module, train_loader, test_set, test_loader, class_names: List[str], metric: str,
             repeat: int) -> Dict[str, object]:
    """`metric` raw and with the frames listed `repeat` times, twice: with the BN running statistics as
    trained ('bn_trained') and after re-estimating them on the frames (`voxel.recalibrate_batchnorm`; the
    trained statistics are put back afterwards, so training goes on unaffected) ('bn_recal'); plus the
    recall counters of each."""
    results: Dict[str, object] = {}
    bn_buffers = {k: v.clone() for k, v in model.state_dict().items()
                  if k.endswith(('running_mean', 'running_var', 'num_batches_tracked'))}
    for name in ('bn_trained', 'bn_recal'):
        if name == 'bn_recal':
            voxel.recalibrate_batchnorm(model, train_loader)
        det_annos, recall = predict_with_recall(model, test_set, test_loader, class_names)
        raw = voxel.kitti_metric(test_set, det_annos, class_names, metric, 1)
        repeated = voxel.kitti_metric(test_set, det_annos, class_names, metric, repeat)
        results[name] = dict(raw=raw, repeated=repeated, recall=recall,
                             detections=int(sum(len(d['name']) for d in det_annos)))
    model.load_state_dict(bn_buffers, strict=False)
    model.train()
    return results


def format_eval(results: Dict[str, object], repeat: int) -> str:
    parts = []
    for name, res in results.items():
        rec = res['recall']
        recall = ' '.join(f'{k} {rec[k]}/{rec["gt"]}' for k in sorted(rec) if k != 'gt')
        parts.append(f'{name}: raw {res["raw"]:.2f}, x{repeat} {res["repeated"]:.2f}, '
                     f'{res["detections"]} dets, recall [{recall}]')
    return ' | '.join(parts)


def train(model: torch.nn.Module, loader, epochs: int, lr: float, eval_every: int = 0, eval_fn=None,
          save: Path = None) -> Dict[str, List[List[float]]]:
    """Adam + one-cycle (15% warm-up), clip 10; returns per-epoch lists of each loss term (and 'loss').
    Every `eval_every` epochs (0: never) `eval_fn()` is printed (the AP curve) and the model saved to `save`."""
    history: Dict[str, List[List[float]]] = {k: [] for k in LOSS_TERMS + ['loss']}
    if epochs == 0:  # evaluate an --init model only
        return history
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
            for key in LOSS_TERMS:
                if key in tb_dict and (key != 'rcnn_loss_reg' or 'rcnn_loss_corner' in tb_dict):
                    history[key][-1].append(float(tb_dict[key]))  # box terms: only steps with fg RoIs
        if (epoch + 1) % 5 == 0 or epoch == 0 or epoch + 1 == epochs:
            terms = '  '.join(f'{k} {np.mean(history[k][-1]):.3f}' for k in LOSS_TERMS if history[k][-1])
            print(f'  epoch {epoch + 1:3d}/{epochs}  loss {np.mean(history["loss"][-1]):.4f}  {terms}  '
                  f'({time.time() - start:.0f} s, {time.process_time():.0f} CPU s)', flush=True)
        if eval_every and (epoch + 1) % eval_every == 0 and epoch + 1 < epochs:
            if save:
                torch.save({'model_state': model.state_dict(), 'epoch': epoch + 1}, save)
            print(f'  eval after epoch {epoch + 1}: {eval_fn()}', flush=True)
    return history


def first_last(values: List[List[float]], span: int) -> tuple:
    """Mean over the first / last `span` epochs that logged the term (nan when it never appeared)."""
    logged = [v for v in values if v]
    if not logged:
        return float('nan'), float('nan')
    return float(np.mean(sum(logged[:span], []))), float(np.mean(sum(logged[-span:], [])))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--work_dir', type=Path, default=None,
                        help='where to simulate (default: a temp dir); frames already there are reused')
    parser.add_argument('--frames', type=int, default=4)
    parser.add_argument('--epochs', type=int, default=120, help='0: only evaluate (the --init model)')
    parser.add_argument('--batch_size', type=int, default=2)
    parser.add_argument('--lr', type=float, default=5e-3, help='peak Adam lr')
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--kitti_repeat', type=int, default=10, help='KITTI frames listed this many times')
    parser.add_argument('--save', type=Path, default=None, help='write the trained model_state here')
    parser.add_argument('--init', type=Path, default=None, help='start from this model_state (e.g. an earlier --save)')
    parser.add_argument('--bn', choices=['trained', 'recal'], default='recal',
                        help="BN statistics of the headline AP: re-estimated on the frames (default, as "
                             "overfit_voxel_detectors.py) or the running ones as trained; both are printed")
    parser.add_argument('--eval_every', type=int, default=0, help='also evaluate every N epochs (the AP curve)')
    parser.add_argument('--set', dest='set_cfgs', nargs=argparse.REMAINDER, default=None,
                        help='cfg overrides KEY VALUE ... (as scripts/train.py --set)')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix='overfit_point_') as tmp:
        data_dir = (args.work_dir or Path(tmp)) / 'kitti'
        print(f'== PointRCNN: simulating {args.frames} kitti frames in {data_dir}', flush=True)
        if not (args.work_dir and (data_dir / 'kitti_infos_train.pkl').is_file()):  # reuse a --work_dir's frames
            voxel.prepare_data(SPEC, data_dir, args.frames, args.seed)
        cfg = voxel.overfit_cfg(SPEC, data_dir)
        if args.set_cfgs:
            cfg_from_list(args.set_cfgs, cfg)
        common_utils.set_random_seed(args.seed)
        logger = common_utils.create_logger(log_level=30)
        _, train_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size,
                                              dist=False, workers=0, seed=args.seed, logger=logger, training=True)
        test_set, test_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=args.batch_size,
                                                    dist=False, workers=0, logger=logger, training=False)
        model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_loader.dataset)
        if args.init:
            model.load_state_dict(torch.load(args.init, map_location='cpu')['model_state'])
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
        raw, repeated = results[headline]['raw'], results[headline]['repeated']
        bound = voxel.kitti_metric(test_set, voxel.kitti_gt_as_detections(test_set), cfg.CLASS_NAMES,
                                   SPEC['metric'], 1)
    span = max(1, args.epochs // 10)
    print(f'\n| loss term | first {span} epochs | last {span} epochs | falls |\n|---|---|---|---|')
    all_fall = True
    for key in LOSS_TERMS + ['loss']:
        first, last = first_last(history[key], span)
        falls = last < first
        all_fall &= falls
        print(f'| {key} | {first:.4f} | {last:.4f} | {"yes" if falls else "NO"} |')
    print(f'\nBN statistics {args.bn} (the other way, {other}: raw {results[other]["raw"]:.2f}, '
          f'x{args.kitti_repeat} {results[other]["repeated"]:.2f})')
    print(f'{SPEC["metric"]} on the {len(test_set)} frames = {raw:.2f} (ground truth as detections: {bound:.2f})')
    print(f'{SPEC["metric"]} on the frames listed {args.kitti_repeat} times = {repeated:.2f} (goal >= {GOAL})')
    ok = all_fall and repeated >= GOAL
    print('PASS' if ok else 'FAIL')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
