"""The cheap screen of a pre-training setting, before any fine-tuning run is spent on it (issue 34's order).

    python benchmarks/pretext_screen.py --settings slots rank point tokens [--steps 200] [--commit]
    python benchmarks/pretext_screen.py --report

For each named setting (`SETTINGS`: `--set` overrides of the shipped pre-training cfg,
`cfgs/trail_models/second_tiny_kitti.yaml`, after `SCREEN_BASE`, the keys that cfg had when the screen began): pre-
train through `scripts/train.py` on the campaign's pre-training frames (simulator seed 7, 200 frames, the 100 train
frames, labels never read; one scene of two views per step), with the shortcut measure every `--interval` steps;
then

* health: `python -m pcdet_trail.tools.pretext_health` on its log (the descriptor used: intact − geometry-permuted
  IPD accuracy; the pretext not solved in the first 10 % of the steps);
* probe: `python -m pcdet_trail.tools.probe` of its frozen BEV features on simulator seed 21 (30 train / 30 val
  frames, the frames of `../shared/reference/pretraining_probe_facts.md`), beside one random init probed in the
  same invocation of this script (the reference).

One JSON per setting lands in `benchmarks/results/pretext_screen/<name>.json` (`--commit` commits each); a setting
whose file exists is skipped, so an interrupted screen resumes. `--report` prints the table from the files alone.
Work folders: `--work` (default output/pretext_screen).
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

PRETRAIN_CFG = "cfgs/trail_models/second_tiny_kitti.yaml"
DETECTOR_CFG = "cfgs/kitti_models/second_tiny.yaml"
RESULTS = REPO / "benchmarks" / "results" / "pretext_screen"
PRETRAIN_DATA = (7, 200)  # simulator seed, frames (the campaign's pre-training set: benchmarks/campaign/inits.py)
PROBE_DATA = (21, 60)
# the campaign's positive control (benchmarks/campaign/inits.py: SECOND-tiny trained with labels on PRETRAIN_DATA)
SUPERVISED = REPO / "output" / "campaign" / "inits" / "supervised_s7_200_i400" / "backbone.pth"
def _views(flip: bool, rot: float, scale: str) -> List[str]:
    """--set of the per-view augmentation (explicit keys: a cfg's own VIEW_AUG keys would override a PRESET)."""
    key = "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG."
    return [key + "FLIP_X", str(flip), key + "FLIP_Y", str(flip), key + "ROT_RANGE", f"{-rot:.8f},{rot:.8f}",
            key + "SCALE_RANGE", scale, key + "TRANSLATE_STD", "0,0,0"]


PAPER_VIEWS = _views(True, 3.14159265, "0.5,1.5")  # TraIL-Det §4.1
PC_VIEWS = _views(True, 3.14159265, "0.8,1.25")  # ProposalContrast's released per-view augmentation
MILD_VIEWS = _views(False, 0.78539816, "0.8,1.25")  # no flips, +-pi/4
# Every TraIL setting starts from PRETRAIN_CFG as it was when the screen began (2026-12-24 morning: the shift-only
# `translate` views, the TraIL in view metres, unstandardised), so a setting means the same after the shipped cfg
# moves on (it took pc_scene_bn's keys that afternoon, mild_scene_bn's that evening)
_VIEW = "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG."
SCREEN_BASE = [_VIEW + "FLIP_X", "False", _VIEW + "FLIP_Y", "False", _VIEW + "ROT_RANGE", "0,0", _VIEW + "SCALE_RANGE",
               "1,1", _VIEW + "TRANSLATE_STD", "2.0,2.0,0.2", "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "view",
               "MODEL.TRAIL.DESCRIPTOR.EMBED", "none"]
# name -> --set overrides of SCREEN_BASE (views: the shift-only `translate` unless the name says otherwise)
SETTINGS: Dict[str, List[str]] = {
    "slots": ["MODEL.TRAIL.DESCRIPTOR.POINTS", "slots"],  # the TraIL of 2026-12: over the 16 random slots
    "rank": ["MODEL.TRAIL.DESCRIPTOR.ROWS", "rank"],  # over the whole ball, rows appended to the slots by rank
    "point": ["MODEL.TRAIL.DESCRIPTOR.ROWS", "point"],  # each slot point with its own PDD row in the ball
    "tokens": ["MODEL.TRAIL.DESCRIPTOR.ROWS", "tokens"],  # the resized rows are the neighbours
    "no_trail": ["MODEL.TRAIL.DESCRIPTOR.ENABLED", "False"],  # backbone features only (the control)
    "paper_rank": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.ROWS", "rank"],
    "paper_rank_norm": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.ROWS", "rank", "MODEL.TRAIL.DESCRIPTOR.NORMALIZE",
                        "proposal_max"],  # the views differ by a scale of 0.5-1.5: a scale-invariant TraIL
    "paper_point": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.ROWS", "point"],
    "paper_slots": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.POINTS", "slots"],
    "pc_views_rank": [*PC_VIEWS, "MODEL.TRAIL.DESCRIPTOR.ROWS", "rank"],
    "mild_rank": [*MILD_VIEWS, "MODEL.TRAIL.DESCRIPTOR.ROWS", "rank"],
    "mild_point": [*MILD_VIEWS, "MODEL.TRAIL.DESCRIPTOR.ROWS", "point"],
    "mild_no_trail": [*MILD_VIEWS, "MODEL.TRAIL.DESCRIPTOR.ENABLED", "False"],
    # the ball in the un-scaled scene's metres (benchmarks/trail_correspondence.py: raw partner match 6 -> 30 % with
    # the paper's views, 22 -> 100 % with ProposalContrast's, which drop nothing); POINT_SET shared: 100 % for all
    "paper_scene": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene"],
    "mild_scene": [*MILD_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene"],
    "pc_scene": [*PC_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene"],
    "paper_scene_shared": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene",
                           "MODEL.TRAIL.DESCRIPTOR.POINT_SET", "shared"],
    # the raw rows are ignored even when they identify every proposal (paper_scene_shared): standardised / embedded
    "paper_scene_bn": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene", "MODEL.TRAIL.DESCRIPTOR.EMBED", "bn"],
    "paper_scene_mlp": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene", "MODEL.TRAIL.DESCRIPTOR.EMBED",
                        "mlp"],
    "paper_scene_shared_bn": [*PAPER_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene",
                              "MODEL.TRAIL.DESCRIPTOR.POINT_SET", "shared", "MODEL.TRAIL.DESCRIPTOR.EMBED", "bn"],
    "pc_scene_bn": [*PC_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene", "MODEL.TRAIL.DESCRIPTOR.EMBED", "bn"],
    # the same descriptor with views that keep heading (pc_scene_bn's any yaw + flips erased the box axis: probe
    # axis R² -0.38 at 400 steps, BENCHMARKS.md)
    "mild_scene_bn": [*MILD_VIEWS, "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "scene", "MODEL.TRAIL.DESCRIPTOR.EMBED", "bn"],
}
# the peer methods (issue 35), each its own shipped cfg as the campaign's init uses it (no TraIL health: the probe only)
PEER_CFGS = {"pointcontrast": "cfgs/peer_models/second_tiny_pointcontrast_kitti.yaml",
             "depthcontrast": "cfgs/peer_models/second_tiny_depthcontrast_kitti.yaml",
             "occupancy_mae": "cfgs/peer_models/second_tiny_occupancy_mae_kitti.yaml"}
SETTINGS.update({name: [] for name in PEER_CFGS})
# a peer method with --set overrides of its cfg: name -> (method, overrides). Occupancy-MAE as released predicted
# "empty" everywhere within 200 steps (recall 0: 0.08 % of the grid is occupied), so the positive weight and the
# coarser target are tried before the method is judged on this protocol
PEER_VARIANTS = {"occupancy_mae_pw100": ("occupancy_mae", ["MODEL.OCCUPANCY_MAE.POS_WEIGHT", "100"]),
                 "occupancy_mae_s2_pw30": ("occupancy_mae", ["MODEL.OCCUPANCY_MAE.TARGET_STRIDE", "2",
                                                             "MODEL.OCCUPANCY_MAE.POS_WEIGHT", "30"])}
SETTINGS.update({name: sets for name, (_, sets) in PEER_VARIANTS.items()})


def peer_of(name: str) -> Optional[str]:
    """The peer method a setting runs (None: a TraIL-Det setting)."""
    return name if name in PEER_CFGS else PEER_VARIANTS[name][0] if name in PEER_VARIANTS else None


def cfg_of(name: str) -> str:
    peer = peer_of(name)
    return PEER_CFGS[peer] if peer is not None else PRETRAIN_CFG


def run_logged(cmd: Sequence, log: Path) -> float:
    """One step of the screen at one thread (the campaign's runner: output to `log`, a clear error on failure)."""
    from benchmarks.campaign.runner import run_logged as campaign_run_logged

    return campaign_run_logged(cmd, log, 1)


DATA_ROOT = REPO / "output" / "campaign" / "data"  # shared with the campaign (`--data`)


def simulated(work: Path, seed: int, frames: int) -> Path:
    root = DATA_ROOT / f"sim_kitti_s{seed}_{frames}"
    if not (root / "kitti_dbinfos_train.pkl").is_file():
        run_logged([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", root, "--format", "kitti",
                    "--frames", frames, "--seed", seed, "--create_infos", "--workers", 1],
                   work / "logs" / f"simulate_{root.name}.log")
    return root


def pretrain(work: Path, name: str, steps: int, interval: int) -> Dict:
    out = work / "runs" / f"{name}_i{steps}"
    epochs = max(1, math.ceil(steps / (PRETRAIN_DATA[1] // 2)))
    ckpt = out / "ckpt" / f"checkpoint_epoch_{epochs}.pth"
    health_sets = [] if peer_of(name) else ["MODEL.TRAIL.HEALTH.INTERVAL", interval, *SCREEN_BASE]
    args = ["--cfg_file", cfg_of(name), "--output_dir", out, "--epochs", epochs, "--batch_size",
            1, "--workers", 0, "--max_ckpt_save_num", 1, "--logger_iter_interval", interval, "--seed", 0,
            "--set", "DATA_CONFIG.DATA_PATH", simulated(work, *PRETRAIN_DATA), *health_sets, *SETTINGS[name]]
    wall = 0.0
    if not ckpt.is_file():
        wall = run_logged([sys.executable, "scripts/train.py", *args], out / "run.log")
    from benchmarks.campaign.runner import cfg_sha256

    return {"ckpt": ckpt, "out": out, "wall_s": round(wall, 1), "epochs": epochs,
            "cfg_sha256": cfg_sha256([str(a) for a in args]),
            "command": "python scripts/train.py " + " ".join(str(a) for a in args).replace(str(work), "<work>")}


def health(run: Dict, name: str) -> Dict:
    """The TraIL-Det health check of the run's log (a peer method has none: verdict None)."""
    from pcdet_trail.tools.pretext_health import last_step, shortcut_records
    from pcdet_trail.trail.health import pretext_health

    if peer_of(name):
        return {"verdict": None, "measures": []}
    log = run["out"] / "tensorboard"
    records = shortcut_records(log)
    return {"verdict": pretext_health(records, last_step(log)), "measures": records}


def probe(work: Path, ckpts: Dict[str, Path], random_inits: int) -> Dict[str, Dict[str, float]]:
    out = work / "probe" / "_".join(sorted(ckpts)) if ckpts else work / "probe" / "random"
    cmd = [sys.executable, "-m", "pcdet_trail.tools.probe", "--cfg_file", DETECTOR_CFG,
           "--data_path", simulated(work, *PROBE_DATA), "--random_inits", random_inits, "--out", out]
    if ckpts:
        cmd += ["--ckpt", *ckpts.values(), "--names", *ckpts.keys()]
    run_logged(cmd, out / "probe.log")
    return json.loads((out / "probe.json").read_text())["results"]


def commit(path: Path) -> None:
    subprocess.run(["git", "add", "-f", str(path)], cwd=str(REPO), check=True)
    subprocess.run(["git", "commit", "-q", "-m", f"pretext screen: {path.stem}", "--", str(path)], cwd=str(REPO),
                   check=False)


def screen(args) -> None:
    work = Path(args.work).resolve()
    RESULTS.mkdir(parents=True, exist_ok=True)
    todo = [n for n in args.settings if not (RESULTS / f"{n}_i{args.steps}.json").is_file()]
    print(f"[screen] {len(todo)} settings to go: {' '.join(todo)}", flush=True)
    reference, supervised = {}, {}
    if todo:  # the references, probed in this invocation: a random init and the positive control's backbone
        control = {"supervised": SUPERVISED} if SUPERVISED.is_file() else {}
        probed = probe(work, control, 1)
        reference, supervised = probed["random init, seed 0"], probed.get("supervised", {})
    for name in todo:
        run = pretrain(work, name, args.steps, args.interval)
        checked = health(run, name)
        probed = probe(work, {name: run["ckpt"]}, 0)[name]
        record = {"setting": name, "overrides": SETTINGS[name], "steps": args.steps, "interval": args.interval,
                  "command": run["command"], "cfg_sha256": run["cfg_sha256"], "wall_s": run["wall_s"], "health": checked,
                  "probe": probed, "probe_random_init": reference, "probe_supervised": supervised,
                  "pretrain_cfg": cfg_of(name),
                  "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        path = RESULTS / f"{name}_i{args.steps}.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(record, indent=1) + "\n")
        tmp.replace(path)
        print(f"[screen] {name}: {_verdict_line(checked['verdict'])}; probe Car AP "
              f"{probed.get('Car_ap', float('nan')):.3f} (random {reference.get('Car_ap', float('nan')):.3f})",
              flush=True)
        if args.commit:
            commit(path)


def _verdict_line(v: Optional[Dict]) -> str:
    if v is None:
        return "no TraIL health check (a peer method)"
    return (f"ipd_acc {v['final_ipd_acc']:.1f}, geometry gap {v['geometry_gap']:.1f}, features gap "
            f"{v['features_gap']:.1f}, health {'passed' if v['passed'] else 'FAILED'}")


def _health_cells(v: Optional[Dict]) -> str:
    if v is None:
        return "— | — | — | — | — |"
    return (f"{v['final_ipd_acc']:.1f} | {v['geometry_gap']:.1f} | {v['features_gap']:.1f} | "
            f"{v['early_max_ipd_acc']:.1f} | {'passed' if v['passed'] else 'failed'} |")


def report(results: Path = RESULTS) -> str:
    from pcdet_trail.trail.health import pretext_health

    lines = ["| setting | steps | ipd_acc (end) | − geometry permuted | − features permuted | max ipd_acc, first 10 % "
             "| health | probe Car AP | Ped AP | heading R² | offset R² | random init Car AP | supervised Car AP "
             "| pre-train min |",
             "|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for path in sorted(results.glob("*.json")):
        r = json.loads(path.read_text())
        v, p, ref, sup = r["health"]["verdict"], r["probe"], r["probe_random_init"] or {}, r.get("probe_supervised") or {}
        if v is not None and r["health"].get("measures"):  # today's criteria (health.pretext_health) on the log
            v = pretext_health(r["health"]["measures"], r["steps"])
        lines.append(f"| {r['setting']} | {r['steps']} | {_health_cells(v)} "
                     f"{p.get('Car_ap', float('nan')):.3f} | {p.get('Pedestrian_ap', float('nan')):.3f} | "
                     f"{p.get('heading_r2', float('nan')):.3f} | {p.get('offset_r2', float('nan')):.3f} | "
                     f"{ref.get('Car_ap', float('nan')):.3f} | {sup.get('Car_ap', float('nan')):.3f} | "
                     f"{r['wall_s'] / 60:.1f} |")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    global DATA_ROOT
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--interval", type=int, default=20, help="steps between two shortcut measures")
    p.add_argument("--work", default="output/pretext_screen")
    p.add_argument("--data", default=str(DATA_ROOT), help="folder of the simulated sets (made when missing)")
    p.add_argument("--commit", action="store_true")
    p.add_argument("--report", action="store_true", help="print the table from the result files and stop")
    args = p.parse_args(argv)
    DATA_ROOT = Path(args.data).resolve()
    if not args.report:
        screen(args)
    print(report())
    return 0


if __name__ == "__main__":
    sys.exit(main())
