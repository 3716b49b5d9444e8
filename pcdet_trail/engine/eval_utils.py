"""Evaluation (OpenPCDet's `tools/eval_utils/eval_utils.py` and the checkpoint loops of `tools/test.py`).

In a distributed run every rank runs the model on its shard of the test set (no DDP wrapper is needed for
inference); rank 0 gathers the per-frame annotations back in dataset order and the recall counters, then
runs the dataset's evaluator, so the numbers equal a single-process evaluation.

`args.use_amp` (test.py `--use_amp`, cfg OPTIMIZATION.USE_AMP) evaluates under the mixed-precision policy of
pcdet_trail/engine/amp.py; `args.fuse` (test.py `--fuse`) folds Conv+BN first (`model.fuse_for_inference()`).
"""
from __future__ import annotations

import contextlib
import logging
import re
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import torch
import tqdm

from pcdet_trail.config import cfg as global_cfg
from pcdet_trail.engine import dist as dist_utils
from pcdet_trail.engine.amp import AmpContext, log_once
from pcdet_trail.datasets.dataset import undo_shift_coor
from pcdet_trail.engine.tb_logger import create_summary_writer
from pcdet_trail.models import load_data_to_device
from pcdet_trail.utils.checkpoint import check_checkpoint_matches
from pcdet_trail.utils.common_utils import AverageMeter, atomic_pickle_dump, atomic_write_bytes

PathLike = Union[str, Path]


def _recall_thresholds(cfg: Any) -> List[float]:
    return list(cfg.MODEL.POST_PROCESSING.get("RECALL_THRESH_LIST", [0.3, 0.5, 0.7]))


def new_recall_metric(cfg: Any) -> Dict[str, float]:
    metric: Dict[str, float] = {"gt_num": 0}
    for thresh in _recall_thresholds(cfg):
        metric[f"recall_roi_{thresh}"] = 0
        metric[f"recall_rcnn_{thresh}"] = 0
    return metric


def statistics_info(cfg: Any, ret_dict: Dict[str, Any], metric: Dict[str, float], disp_dict: Dict[str, Any]) -> None:
    """Accumulate a batch's recall counters into `metric`; show the lowest threshold in `disp_dict`."""
    thresholds = _recall_thresholds(cfg)
    for thresh in thresholds:
        metric[f"recall_roi_{thresh}"] += float(ret_dict.get(f"roi_{thresh}", 0))
        metric[f"recall_rcnn_{thresh}"] += float(ret_dict.get(f"rcnn_{thresh}", 0))
    metric["gt_num"] += float(ret_dict.get("gt", 0))
    if thresholds:
        low = thresholds[0]
        disp_dict[f"recall_{low}"] = (f"({metric[f'recall_roi_{low}']:.0f}, {metric[f'recall_rcnn_{low}']:.0f}) / "
                                      f"{metric['gt_num']:.0f}")


def _model_device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


def _infer_batches(cfg: Any, model: torch.nn.Module, dataloader: Any, rank: int, save_dir: Optional[Path],
                   infer_time: bool, logger: logging.Logger,
                   amp: Optional[AmpContext] = None) -> Tuple[List[dict], Dict[str, float]]:
    """Run the model over this rank's batches (under `amp`'s autocast when given); (det_annos, recall metric)."""
    dataset = dataloader.dataset
    device = _model_device(model)
    metric = new_recall_metric(cfg)
    det_annos: List[dict] = []
    timer, warmup = AverageMeter(), int(len(dataloader) * 0.1)
    pbar = tqdm.tqdm(total=len(dataloader), leave=True, desc="eval", dynamic_ncols=True) if rank == 0 else None
    for i, batch_dict in enumerate(dataloader):
        if batch_dict.get("batch_size", 1) == 0:  # every frame of the batch was unusable (skipped)
            if pbar is not None:
                pbar.update()
            continue
        load_data_to_device(batch_dict, device)
        start = time.time()
        with torch.no_grad(), (amp.autocast(model) if amp is not None else contextlib.nullcontext()):
            pred_dicts, ret_dict = model(batch_dict)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if infer_time and i >= warmup:
            timer.update((time.time() - start) * 1000.0)
        disp_dict: Dict[str, Any] = {}
        statistics_info(cfg, ret_dict, metric, disp_dict)
        pred_dicts = undo_shift_coor(pred_dicts, getattr(dataset, "shift_coor", None))  # DATA_CONFIG.SHIFT_COOR
        det_annos += dataset.generate_prediction_dicts(batch_dict, pred_dicts, dataset.class_names,
                                                       output_path=save_dir)
        if infer_time:
            disp_dict["infer_time"] = f"{timer.val:.2f}({timer.avg:.2f}) ms"
        if pbar is not None:
            pbar.set_postfix(disp_dict)
            pbar.update()
    if pbar is not None:
        pbar.close()
    if infer_time and timer.count:
        logger.info(f"Inference time per batch (after {warmup} warm-up batches): {timer.avg:.2f} ms")
    return det_annos, metric


def _log_recall(cfg: Any, metric: Dict[str, float], logger: logging.Logger) -> Dict[str, float]:
    ret_dict: Dict[str, float] = {}
    gt_num = metric["gt_num"]
    for thresh in _recall_thresholds(cfg):
        roi = metric[f"recall_roi_{thresh}"] / max(gt_num, 1)
        rcnn = metric[f"recall_rcnn_{thresh}"] / max(gt_num, 1)
        logger.info(f"recall_roi_{thresh}: {roi:f}")
        logger.info(f"recall_rcnn_{thresh}: {rcnn:f}")
        ret_dict[f"recall/roi_{thresh}"] = roi
        ret_dict[f"recall/rcnn_{thresh}"] = rcnn
    return ret_dict


def eval_one_epoch(cfg: Any, args: Any, model: torch.nn.Module, dataloader: Any, epoch_id: Any,
                   logger: logging.Logger, dist_test: bool = False, result_dir: Optional[PathLike] = None) -> dict:
    """Evaluate `model` on `dataloader`; rank 0 returns `{recall/..., <dataset metrics>, 'result_str'}`, other
    ranks `{}`. Writes `result.pkl` (and KITTI label files with `args.save_to_file`) under `result_dir`."""
    if result_dir is None:
        raise ValueError("eval_one_epoch needs result_dir (where result.pkl is written)")
    result_dir = Path(result_dir)
    result_dir.mkdir(parents=True, exist_ok=True)
    save_to_file = bool(getattr(args, "save_to_file", False))
    final_output_dir = result_dir / "final_result" / "data"
    if save_to_file:
        final_output_dir.mkdir(parents=True, exist_ok=True)
    rank, _ = dist_utils.get_dist_info()
    dataset = dataloader.dataset
    logger.info(f"*************** EPOCH {epoch_id} EVALUATION *****************")
    model.eval()
    if getattr(args, "fuse", False) and hasattr(model, "fuse_for_inference"):
        model.fuse_for_inference()
    amp_modules = (getattr(cfg, "OPTIMIZATION", None) or {}).get("AMP_MODULES") or None  # as in training
    amp = AmpContext(_model_device(model), bool(getattr(args, "use_amp", False)), modules=amp_modules)
    log_once(logger, amp.policy)
    start = time.time()
    det_annos, metric = _infer_batches(cfg, model, dataloader, rank, final_output_dir if save_to_file else None,
                                       bool(getattr(args, "infer_time", False)), logger, amp)
    if dist_test:
        det_annos = dist_utils.merge_results_dist(det_annos, len(dataset), key="frame_id")
        metric = dist_utils.sum_dicts_dist(metric)
    logger.info(f"*************** Performance of EPOCH {epoch_id} *****************")
    sec_per_example = (time.time() - start) / max(len(dataset), 1)
    logger.info(f"Generate label finished(sec_per_example: {sec_per_example:.4f} second).")
    if rank != 0:
        return {}
    return _evaluate_on_rank0(cfg, dataset, det_annos, metric, result_dir, final_output_dir, logger)


def _evaluate_on_rank0(cfg: Any, dataset: Any, det_annos: List[dict], metric: Dict[str, float], result_dir: Path,
                       final_output_dir: Path, logger: logging.Logger) -> dict:
    """Recall lines, result.pkl, the dataset's evaluator (result.txt and, for KITTI, the moderate mAP line)."""
    ret_dict = _log_recall(cfg, metric, logger)
    total_pred = sum(len(anno["name"]) for anno in det_annos)
    logger.info(f"Average predicted number of objects({len(det_annos)} samples): "
                f"{total_pred / max(1, len(det_annos)):.3f}")
    atomic_pickle_dump(det_annos, result_dir / "result.pkl")
    result_str, result_dict = dataset.evaluation(det_annos, dataset.class_names,
                                                 eval_metric=cfg.MODEL.POST_PROCESSING.get("EVAL_METRIC", "kitti"),
                                                 output_path=final_output_dir)
    logger.info(result_str)
    if result_str:
        atomic_write_bytes(result_dir / "result.txt", str(result_str).encode("utf-8"))
        summary = kitti_summary_line(str(result_str), dataset.class_names)
        if summary:
            logger.info(summary)
    ret_dict.update(result_dict)
    ret_dict["result_str"] = result_str
    logger.info(f"Result is saved to {result_dir}")
    logger.info("****************Evaluation done.*****************")
    return ret_dict


# ---------------------------------------------------------------------------------------------------------
# checkpoint loops of test.py
# ---------------------------------------------------------------------------------------------------------
def epoch_id_from_ckpt(ckpt: Optional[PathLike]) -> str:
    """The last integer in the checkpoint path, else 'no_number' (OpenPCDet's rule)."""
    numbers = re.findall(r"\d+", str(ckpt)) if ckpt is not None else []
    return numbers[-1] if numbers else "no_number"


def get_no_evaluated_ckpt(ckpt_dir: PathLike, ckpt_record_file: PathLike,
                          start_epoch: int) -> Tuple[Any, Optional[Path]]:
    """Oldest `*checkpoint_epoch_*.pth` not yet listed in the record file with epoch >= start_epoch."""
    ckpt_list = sorted(Path(ckpt_dir).glob("*checkpoint_epoch_*.pth"), key=lambda p: (p.stat().st_mtime_ns, p.name))
    record = Path(ckpt_record_file)
    evaluated = {float(x) for x in record.read_text().split()} if record.is_file() else set()
    for ckpt in ckpt_list:
        found = re.findall(r"checkpoint_epoch_(.*)\.pth", ckpt.name)
        if not found or "optim" in found[-1]:
            continue
        epoch_id = found[-1]
        try:
            epoch_value = float(epoch_id)
        except ValueError:
            continue
        if epoch_value not in evaluated and int(epoch_value) >= start_epoch:
            return epoch_id, ckpt
    return -1, None


def _test_split(cfg: Any) -> str:
    return str(cfg.DATA_CONFIG.DATA_SPLIT["test"])


def _write_tb(tb_log: Any, ret_dict: dict, step: Any) -> None:
    for key, val in ret_dict.items():
        if isinstance(val, (int, float)) and not isinstance(val, bool):
            tb_log.add_scalar(key, val, int(float(step)))


def _numpy_kwargs(args: Any) -> Dict[str, bool]:
    return {"allow_numpy_scalars": True} if getattr(args, "allow_numpy_scalars", False) else {}


def eval_single_ckpt(model: torch.nn.Module, test_loader: Any, args: Any, eval_output_dir: PathLike,
                     logger: logging.Logger, epoch_id: Any, dist_test: bool = False, cfg: Any = None) -> dict:
    """Load `args.ckpt` (+ `args.pretrained_model` merged over it) and evaluate once."""
    cfg = cfg if cfg is not None else _global_cfg()
    pretrained = getattr(args, "pretrained_model", None)
    check_checkpoint_matches(model, args.ckpt, what="--ckpt", extra_paths=[pretrained],
                             allow_numpy_scalars=bool(getattr(args, "allow_numpy_scalars", False)))
    model.load_params_from_file(filename=args.ckpt, logger=logger, to_cpu=dist_test, pre_trained_path=pretrained,
                                **_numpy_kwargs(args))
    return eval_one_epoch(cfg, args, model, test_loader, epoch_id, logger, dist_test=dist_test,
                          result_dir=eval_output_dir)


def repeat_eval_ckpt(model: torch.nn.Module, test_loader: Any, args: Any, eval_output_dir: PathLike,
                     logger: logging.Logger, ckpt_dir: PathLike, dist_test: bool = False, cfg: Any = None,
                     wait_seconds: float = 30.0, tb_log: Any = None) -> Dict[str, dict]:
    """Evaluate every not-yet-evaluated epoch checkpoint of `ckpt_dir` (>= args.start_epoch), waiting up to
    `args.max_waiting_mins` for new ones; returns {epoch_id: result dict (empty on ranks > 0)}.

    Unlike OpenPCDet, `max_waiting_mins == 0` returns as soon as nothing is left (no final 30 s sleep).
    """
    cfg = cfg if cfg is not None else _global_cfg()
    eval_output_dir = Path(eval_output_dir)
    eval_output_dir.mkdir(parents=True, exist_ok=True)
    record_file = eval_output_dir / f"eval_list_{_test_split(cfg)}.txt"
    record_file.touch(exist_ok=True)
    rank, _ = dist_utils.get_dist_info()
    if tb_log is None and rank == 0:
        tb_log = create_summary_writer(eval_output_dir / f"tensorboard_{_test_split(cfg)}")
    evaluated: Dict[str, dict] = {}
    waited, max_wait = 0.0, float(getattr(args, "max_waiting_mins", 0)) * 60.0
    while True:
        epoch_id, ckpt = get_no_evaluated_ckpt(ckpt_dir, record_file, int(getattr(args, "start_epoch", 0)))
        if dist_test:  # every rank must pick the same checkpoint
            epoch_id, ckpt = dist_utils.all_gather_object((epoch_id, ckpt))[0]
        if ckpt is None:
            if waited >= max_wait:
                break
            if rank == 0:
                print(f"Wait {wait_seconds:.0f} seconds for next check (progress: {waited / 60:.1f} / "
                      f"{max_wait / 60:.0f} minutes): {ckpt_dir} \r", end="", flush=True)
            time.sleep(wait_seconds)
            waited += wait_seconds
            continue
        waited = 0.0
        check_checkpoint_matches(model, ckpt, what="checkpoint",
                                 allow_numpy_scalars=bool(getattr(args, "allow_numpy_scalars", False)))
        model.load_params_from_file(filename=str(ckpt), logger=logger, to_cpu=dist_test, **_numpy_kwargs(args))
        result_dir = eval_output_dir / f"epoch_{epoch_id}" / _test_split(cfg)
        ret_dict = eval_one_epoch(cfg, args, model, test_loader, epoch_id, logger, dist_test=dist_test,
                                  result_dir=result_dir)
        if rank == 0:
            if tb_log is not None:
                _write_tb(tb_log, ret_dict, epoch_id)
                tb_log.flush()
            with open(record_file, "a") as f:
                print(f"{epoch_id}", file=f)
        dist_utils.barrier()
        evaluated[str(epoch_id)] = ret_dict
        logger.info(f"Epoch {epoch_id} has been evaluated")
    if not evaluated:
        logger.warning(f"no checkpoint_epoch_*.pth with epoch >= {getattr(args, 'start_epoch', 0)} in {ckpt_dir}; "
                       f"nothing evaluated")
    if tb_log is not None and hasattr(tb_log, "close"):
        tb_log.close()
    return evaluated


def _global_cfg() -> Any:
    return global_cfg


# ---------------------------------------------------------------------------------------------------------
# KITTI summary (the README's headline number)
# ---------------------------------------------------------------------------------------------------------
_AP_HEADER = re.compile(r"^(\S+) AP(_R40)?@([\d.]+), ([\d.]+), ([\d.]+):\s*$")
_AP_LINE = re.compile(r"^(bbox|bev|3d|aos)\s+AP:\s*([-\d.nan]+),\s*([-\d.nan]+),\s*([-\d.nan]+)")


def parse_kitti_result_str(result_str: str) -> Dict[Tuple[str, str, str], List[float]]:
    """{(class, 'R11'|'R40', metric): [easy, moderate, hard]} for the strict overlap set of each class."""
    table: Dict[Tuple[str, str, str], List[float]] = {}
    current: Optional[Tuple[str, str]] = None
    seen_headers: set = set()
    for line in result_str.splitlines():
        header = _AP_HEADER.match(line.strip())
        if header:
            key = (header.group(1), "R40" if header.group(2) else "R11")
            current = key if key not in seen_headers else None  # first (strict) set only
            seen_headers.add(key)
            continue
        row = _AP_LINE.match(line.strip())
        if row and current is not None:
            table[(current[0], current[1], row.group(1))] = [float(row.group(i)) for i in (2, 3, 4)]
    return table


def moderate_map(result_str: str, metric: str = "3d", recall: str = "R11",
                 class_names: Optional[Sequence[str]] = None) -> Optional[float]:
    """Mean over classes of the moderate AP (`metric` 3d/bev/bbox, `recall` R11/R40); None if absent."""
    table = parse_kitti_result_str(result_str or "")
    values = [v[1] for (cls, rec, met), v in table.items()
              if rec == recall and met == metric and (class_names is None or cls in class_names)]
    return sum(values) / len(values) if values else None


def kitti_summary_line(result_str: str, class_names: Optional[Sequence[str]] = None) -> Optional[str]:
    """'moderate mAP (3D, R11 / R40) over <classes>: a / b' for a KITTI result string, else None."""
    r11 = moderate_map(result_str, "3d", "R11", class_names)
    r40 = moderate_map(result_str, "3d", "R40", class_names)
    if r11 is None and r40 is None:
        return None
    names = [c for c in (class_names or []) if any(k[0] == c for k in parse_kitti_result_str(result_str))]
    r11_text, r40_text = ("n/a" if v is None else f"{v:.2f}" for v in (r11, r40))
    return f"moderate mAP (3D, R11 / R40) over {', '.join(names) or 'all classes'}: {r11_text} / {r40_text}"
