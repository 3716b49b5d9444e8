"""Evaluations added to finished runs whose folders are on this machine: the final and EMA weights with precise
BatchNorm statistics (`final_pbn`, `ema_pbn`), the mean of the last K checkpoints' evaluations (`last<K>`), the val-
frame bootstrap of each evaluation, the val-frame bootstrap of each paired difference to scratch (both runs scored
on the same resampled frames, `bootstrap_vs_scratch`), and (always) the training loss at the end
(`train_loss_end`), each evaluation's AP per class at every IoU threshold (`ap_by_iou`, `endpoints.py`) and where
its Car boxes go wrong (`car_errors`). Each rewrites the run's result file (the record gains keys; nothing it held
changes).

    python -m benchmarks.campaign posthoc --protocol v2 --precise_bn --last_k 3 --bootstrap 50 [--commit]
    python -m benchmarks.campaign posthoc --protocol v2_s800 --paired_bootstrap 100 [--commit]
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Dict, List, Optional

from benchmarks.campaign import stats
from benchmarks.campaign.plan import RunSpec
from benchmarks.campaign.runner import Runner, moderate_maps, run_logged


def last_k_epochs(runner: Runner, spec: RunSpec, k: int) -> List[int]:
    p = runner.protocol
    last, step = p.epochs(spec.ratio), p.checkpoint_interval(spec.ratio)
    return [e for e in range(last - (k - 1) * step, last + 1, step) if e > 0]


def add_last_k(runner: Runner, spec: RunSpec, record: Dict, k: int) -> bool:
    """metrics['last<k>']: the mean of the evaluations of the last k kept checkpoints (the final one is train.py's
    own evaluation, not redone). False when the run's checkpoints are not here."""
    key = f"last{k}"
    if key in record["metrics"]:
        return False
    run_dir = runner.run_dir(spec)
    epochs = last_k_epochs(runner, spec, k)
    ckpts = [run_dir / "ckpt" / f"checkpoint_epoch_{e}.pth" for e in epochs]
    if not all(c.is_file() for c in ckpts):
        return False
    eval_root = run_dir / "eval" / "eval_all_default" / key
    eval_root.mkdir(parents=True, exist_ok=True)
    (eval_root / "eval_list_val.txt").write_text(f"{epochs[-1]}\n")  # the final epoch: train.py evaluated it
    data = runner.data_for(runner.protocol.sim_seed, runner.protocol.kitti_frames)
    sets = runner.finetune_sets(spec, data)
    run_logged([sys.executable, "scripts/test.py", "--cfg_file", runner.protocol.detector_cfg, "--eval_all",
                "--ckpt_dir", run_dir / "ckpt", "--output_dir", run_dir, "--eval_tag", key, "--start_epoch",
                epochs[0], "--max_waiting_mins", 0, "--batch_size", runner.protocol.batch, "--workers", 0,
                "--set", *sets], run_dir / "posthoc.log", runner.threads)
    results = [eval_root / f"epoch_{e}" / "val" / "result.txt" for e in epochs[:-1]]
    results.append(runner.eval_dir(spec, "final") / "result.txt")
    maps = [moderate_maps(r.read_text())["mAP_3d_R40"] for r in results]
    record["metrics"][key] = {"mAP_3d_R40": stats.mean(maps), "epochs": epochs, "per_epoch": maps}
    return True


def add_precise_bn(runner: Runner, spec: RunSpec, record: Dict) -> bool:
    """metrics['final_pbn'] / ['ema_pbn']: those weights with their BatchNorm statistics recomputed."""
    changed = False
    for weights in ("final", "ema"):
        if weights in record["metrics"] and f"{weights}_pbn" not in record["metrics"]:
            metrics = runner.precise_bn(spec, weights)
            if metrics is not None:
                record["metrics"][f"{weights}_pbn"] = metrics
                changed = True
    return changed


def add_bootstrap(runner: Runner, spec: RunSpec, record: Dict, replicates: int) -> bool:
    changed = False
    data = runner.data_for(runner.protocol.sim_seed, runner.protocol.kitti_frames)
    for weights in ("final", "ema", "final_pbn", "ema_pbn"):
        pkl = runner.eval_dir(spec, weights) / "result.pkl"
        metrics: Optional[Dict] = record["metrics"].get(weights)
        if metrics is None or "bootstrap" in metrics or not pkl.is_file():
            continue
        metrics["bootstrap"] = stats.val_bootstrap(pkl, data, replicates)
        changed = True
    return changed


def add_paired_bootstrap(runner: Runner, spec: RunSpec, record: Dict, replicates: int) -> bool:
    """metrics[w]['bootstrap_vs_scratch'] of a non-scratch run: the val-frame bootstrap of (this run - scratch at
    the same seeds), when scratch's record is of the same machine and both evaluations' predictions are here."""
    from benchmarks.campaign.report import machine

    if spec.init == "scratch":
        return False
    partner = RunSpec(spec.protocol, "scratch", spec.ratio, spec.subset_seed, spec.nuisance_seed)
    partner_record = runner.store.load(partner)
    if partner_record is None or machine(partner_record) != machine(record):
        return False
    changed = False
    data = runner.data_for(runner.protocol.sim_seed, runner.protocol.kitti_frames)
    for weights in ("final", "ema", "final_pbn", "ema_pbn"):
        metrics: Optional[Dict] = record["metrics"].get(weights)
        pkl, partner_pkl = (runner.eval_dir(s, weights) / "result.pkl" for s in (spec, partner))
        if metrics is None or "bootstrap_vs_scratch" in metrics or not (pkl.is_file() and partner_pkl.is_file()):
            continue
        metrics["bootstrap_vs_scratch"] = stats.paired_val_bootstrap(pkl, partner_pkl, data, replicates)
        changed = True
    return changed


def add_train_loss_end(runner: Runner, spec: RunSpec, record: Dict) -> bool:
    """record['train_loss_end'] (`Runner.train_loss_end`) for a record written before the key existed."""
    if "train_loss_end" in record:
        return False
    fit = runner.train_loss_end(spec)
    if fit is None:
        return False
    record["train_loss_end"] = fit
    return True


def posthoc(runner: Runner, specs: List[RunSpec], last_k: int, bootstrap: int, on_change=None,
            precise_bn: bool = False, paired_bootstrap: int = 0) -> int:
    """Add what is asked to every finished run of `specs` found here; returns how many records changed."""
    changed = 0
    for spec in specs:
        record = runner.store.load(spec)
        if record is None or not Path(runner.run_dir(spec)).is_dir():
            continue
        did = add_train_loss_end(runner, spec, record)
        did = runner.add_ap_by_iou(spec, record["metrics"]) or did
        did = runner.add_car_errors(spec, record["metrics"]) or did
        did = (add_precise_bn(runner, spec, record) if precise_bn else False) or did
        did = (add_last_k(runner, spec, record, last_k) if last_k > 1 else False) or did
        did = (add_bootstrap(runner, spec, record, bootstrap) if bootstrap else False) or did
        did = (add_paired_bootstrap(runner, spec, record, paired_bootstrap) if paired_bootstrap else False) or did
        if did:
            runner.store.write(spec, record)
            changed += 1
            if on_change is not None:
                on_change(spec, record)
            print(f"[campaign] {spec.run_id}: " + ", ".join(
                f"{w} {m['mAP_3d_R40']:.2f}" + (f" (bootstrap std {m['bootstrap']['std']:.2f})" if "bootstrap" in m
                                                else "")
                + (f" (vs scratch: bootstrap std {m['bootstrap_vs_scratch']['std']:.2f})"
                   if "bootstrap_vs_scratch" in m else "") for w, m in record["metrics"].items()), flush=True)
    return changed
