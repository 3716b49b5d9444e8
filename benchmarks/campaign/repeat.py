"""Is a run repeatable on one machine, and does loading an init change anything but the weights?

    python -m benchmarks.campaign.repeat --protocol v2 --steps 40 --threads 1 2
    python -m benchmarks.campaign.repeat --protocol v2_s800 --steps 40 --own_init --seeds 0 2

Each repeat is the protocol's scratch run (subset k, nuisance k) cut to `--steps` optimiser steps, trained into
its own folder; the table gives the largest weight difference between the two and whether they are bit-identical.
The sparse convolutions accumulate in a fixed order at one thread; at two, torch's parallel reductions may add in
another order, and a rounding difference grows through training.

`--own_init` trains the scratch run once as it is and once with its *own* initial backbone (the same seeded build)
loaded through `--pretrained_model`, as every pre-trained init and the negative control are. Bit-identical weights
after `--steps` say the loading path changes nothing but the weights, so a gap between a loaded init and scratch
is the weights' doing.

`--divergence` trains scratch's own initial backbone and the chaos control's (the same backbone nudged by 1e-6,
`inits.jittered`), both loaded through `--pretrained_model`, and gives after every epoch the two backbones'
distance relative to their norm: how fast training amplifies a rounding-size difference, and when it stops
growing (the chaos control's end points differ by as much as two random backbones': BENCHMARKS.md).

    python -m benchmarks.campaign.repeat --protocol v2_s800 --divergence --steps 200 --seeds 2
"""
from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from benchmarks.campaign.inits import JITTER_OFFSET, jittered, random_backbone_state, write_backbone
from benchmarks.campaign.plan import RunSpec
from benchmarks.campaign.protocols import DEFAULT_PROTOCOL, PROTOCOLS, Protocol, get_protocol
from benchmarks.campaign.runner import Runner
from benchmarks.campaign.store import ResultStore


def max_weight_difference(a: Path, b: Path) -> float:
    from pcdet_trail.utils.checkpoint import load_checkpoint

    sa, sb = load_checkpoint(a)["model_state"], load_checkpoint(b)["model_state"]
    if set(sa) != set(sb):
        raise SystemExit(f"repeat: error: {a} and {b} hold different keys")
    return max(float((sa[k].double() - sb[k].double()).abs().max()) if sa[k].numel() else 0.0 for k in sa)


def short_epochs(protocol: Protocol, steps: int) -> int:
    """Epochs of the 20 % run that cover `steps` optimiser steps (at least one)."""
    return max(1, math.ceil(steps / math.ceil(protocol.labelled_frames(0.2) / protocol.batch)))


def short_run(runner: Runner, spec: RunSpec, out: Path, epochs: int, init: Optional[Path] = None) -> Path:
    """`spec` trained for `epochs` into `out` (cleared first); the last checkpoint's path."""
    shutil.rmtree(out, ignore_errors=True)
    data = runner.data_for(runner.protocol.sim_seed, runner.protocol.kitti_frames)
    args = runner.train_args(spec, data, init)
    args[args.index("--output_dir") + 1] = str(out)
    args[args.index("--epochs") + 1] = str(epochs)
    args[args.index("--ckpt_save_interval") + 1] = str(epochs)
    runner.seeded_train(spec.nuisance_seed, args, out / "run.log")
    return out / "ckpt" / f"checkpoint_epoch_{epochs}.pth"


def row(kind: str, seed: int, threads: int, steps: int, a: Path, b: Path) -> Dict:
    diff = max_weight_difference(a, b)
    return {"check": kind, "seed": seed, "threads": threads, "steps": steps, "max_abs_weight_difference": diff,
            "bit_identical": diff == 0.0}


def repeat(protocol_name: str, work: Path, steps: int, threads: Sequence[int], seed: int = 0) -> List[Dict]:
    """The same scratch run twice at each thread count."""
    protocol = get_protocol(protocol_name)
    spec, epochs = RunSpec(protocol.name, "scratch", 0.2, seed, seed), short_epochs(protocol, steps)
    done = epochs * math.ceil(protocol.labelled_frames(0.2) / protocol.batch)
    rows = []
    for t in threads:
        runner = Runner(protocol, work, ResultStore(work / "unused"), threads=t)
        base = Path(work).resolve() / "repeat" / f"seed{seed}_threads{t}"
        ckpts = [short_run(runner, spec, base / f"run{i}", epochs) for i in (1, 2)]
        rows.append(row("repeat", seed, t, done, *ckpts))
    return rows


def own_init(protocol_name: str, work: Path, steps: int, seed: int) -> Dict:
    """Scratch against scratch with its own initial backbone loaded through --pretrained_model (one thread)."""
    protocol = get_protocol(protocol_name)
    spec, epochs = RunSpec(protocol.name, "scratch", 0.2, seed, seed), short_epochs(protocol, steps)
    runner = Runner(protocol, work, ResultStore(work / "unused"), threads=1)
    base = Path(work).resolve() / "repeat" / f"own_init_seed{seed}"
    data = runner.data_for(protocol.sim_seed, protocol.kitti_frames)
    init = write_backbone(random_backbone_state(protocol.detector_cfg, data, seed), base / "own_backbone.pth",
                          {"epoch": 0, "it": 0})
    plain = short_run(runner, spec, base / "scratch", epochs)
    loaded = short_run(runner, spec, base / "own_init_loaded", epochs, init)
    return row("own init loaded", seed, 1, epochs * math.ceil(protocol.labelled_frames(0.2) / protocol.batch),
               plain, loaded)


def backbone_distance(a: Dict, b: Dict) -> float:
    """||a - b|| / ||a|| over the floating parameters of backbone_3d and backbone_2d (BN statistics left out)."""
    keys = [k for k in a if k.startswith(("backbone_3d.", "backbone_2d.")) and a[k].is_floating_point()
            and "running_" not in k]
    num = math.sqrt(sum(float((a[k].double() - b[k].double()).pow(2).sum()) for k in keys))
    den = math.sqrt(sum(float(a[k].double().pow(2).sum()) for k in keys))
    return num / den if den else 0.0


def divergence(protocol_name: str, work: Path, steps: int, seed: int) -> List[Dict]:
    """Scratch's own init and its 1e-6 nudge, both loaded, trained `steps`; their distance after every epoch."""
    from pcdet_trail.utils.checkpoint import load_checkpoint

    protocol = get_protocol(protocol_name)
    spec, epochs = RunSpec(protocol.name, "scratch", 0.2, seed, seed), short_epochs(protocol, steps)
    per_epoch = math.ceil(protocol.labelled_frames(0.2) / protocol.batch)
    runner = Runner(protocol, work, ResultStore(work / "unused"), threads=1)
    base = Path(work).resolve() / "repeat" / f"divergence_seed{seed}"
    data = runner.data_for(protocol.sim_seed, protocol.kitti_frames)
    state = random_backbone_state(protocol.detector_cfg, data, seed)
    inits = [write_backbone(state, base / "own_backbone.pth", {"epoch": 0, "it": 0}),
             write_backbone(jittered(state, JITTER_OFFSET + seed), base / "nudged_backbone.pth", {"epoch": 0, "it": 0})]
    folders = [base / "own", base / "nudged"]
    for folder, init in zip(folders, inits):
        shutil.rmtree(folder, ignore_errors=True)
        args = runner.train_args(spec, data, init)
        for flag, val in (("--output_dir", folder), ("--epochs", epochs), ("--ckpt_save_interval", 1),
                          ("--max_ckpt_save_num", epochs)):
            args[args.index(flag) + 1] = str(val)
        runner.seeded_train(spec.nuisance_seed, args, folder / "run.log")
    rows = [{"check": "divergence", "seed": seed, "steps": 0,
             "relative_backbone_distance": backbone_distance(load_checkpoint(inits[0])["model_state"],
                                                             load_checkpoint(inits[1])["model_state"])}]
    for epoch in range(1, epochs + 1):
        a, b = (load_checkpoint(f / "ckpt" / f"checkpoint_epoch_{epoch}.pth")["model_state"] for f in folders)
        rows.append({"check": "divergence", "seed": seed, "steps": epoch * per_epoch,
                     "relative_backbone_distance": backbone_distance(a, b)})
    return rows


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.campaign.repeat", description=__doc__.split("\n\n")[0])
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, choices=sorted(PROTOCOLS))
    p.add_argument("--work", default="output/campaign")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="subset = nuisance seed of each check")
    p.add_argument("--own_init", action="store_true",
                   help="scratch against its own initial backbone loaded with --pretrained_model (one thread)")
    p.add_argument("--divergence", action="store_true",
                   help="scratch's own init against its 1e-6 nudge: their distance after every epoch (one thread)")
    args = p.parse_args(argv)
    work = Path(args.work)
    if args.divergence:
        rows = [r for s in args.seeds for r in divergence(args.protocol, work, args.steps, s)]
        print("| seeds | steps | backbone distance / norm |")
        print("|---|---:|---:|")
        for r in rows:
            print(f"| ({r['seed']}, {r['seed']}) | {r['steps']} | {r['relative_backbone_distance']:.3g} |")
        return 0
    if args.own_init:
        rows = [own_init(args.protocol, work, args.steps, s) for s in args.seeds]
    else:
        rows = [r for s in args.seeds for r in repeat(args.protocol, work, args.steps, args.threads, s)]
    print("| check | seeds | threads | steps | max abs weight difference | bit-identical |")
    print("|---|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['check']} | ({r['seed']}, {r['seed']}) | {r['threads']} | {r['steps']} | "
              f"{r['max_abs_weight_difference']:.3g} | {'yes' if r['bit_identical'] else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
