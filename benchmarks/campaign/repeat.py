"""Is a run repeatable on one machine? The same short fine-tuning twice at each thread count, weights compared.

    python -m benchmarks.campaign.repeat --protocol v2 --steps 40 --threads 1 2

Each repeat is the protocol's scratch run (subset 0, nuisance 0) cut to `--steps` optimiser steps, trained into
its own folder; the table gives the largest weight difference between the two repeats and whether they are
bit-identical. The sparse convolutions accumulate in a fixed order at one thread; at two, torch's parallel
reductions may add in another order, and a rounding difference grows through training.
"""
from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from benchmarks.campaign.plan import RunSpec
from benchmarks.campaign.protocols import DEFAULT_PROTOCOL, PROTOCOLS, get_protocol
from benchmarks.campaign.runner import Runner
from benchmarks.campaign.store import ResultStore


def max_weight_difference(a: Path, b: Path) -> float:
    from pcdet_trail.utils.checkpoint import load_checkpoint

    sa, sb = load_checkpoint(a)["model_state"], load_checkpoint(b)["model_state"]
    if set(sa) != set(sb):
        raise SystemExit(f"repeat: error: {a} and {b} hold different keys")
    return max(float((sa[k].double() - sb[k].double()).abs().max()) if sa[k].numel() else 0.0 for k in sa)


def repeat(protocol_name: str, work: Path, steps: int, threads: Sequence[int]) -> List[Dict]:
    protocol = get_protocol(protocol_name)
    spec = RunSpec(protocol.name, "scratch", 0.2, 0, 0)
    epochs = max(1, math.ceil(steps / math.ceil(protocol.labelled_frames(0.2) / protocol.batch)))
    rows = []
    for t in threads:
        ckpts = []
        for i in (1, 2):
            runner = Runner(protocol, work, ResultStore(work / "unused"), threads=t)
            out = Path(work).resolve() / "repeat" / f"threads{t}_run{i}"
            shutil.rmtree(out, ignore_errors=True)
            data = runner.data_for(protocol.sim_seed, protocol.kitti_frames)
            args = runner.train_args(spec, data, None)
            args[args.index("--output_dir") + 1] = str(out)
            args[args.index("--epochs") + 1] = str(epochs)
            args[args.index("--ckpt_save_interval") + 1] = str(epochs)
            runner.seeded_train(spec.nuisance_seed, args, out / "run.log")
            ckpts.append(out / "ckpt" / f"checkpoint_epoch_{epochs}.pth")
        diff = max_weight_difference(*ckpts)
        rows.append({"threads": t, "steps": epochs * math.ceil(protocol.labelled_frames(0.2) / protocol.batch),
                     "max_abs_weight_difference": diff, "bit_identical": diff == 0.0})
    return rows


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.campaign.repeat", description=__doc__.split("\n\n")[0])
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, choices=sorted(PROTOCOLS))
    p.add_argument("--work", default="output/campaign")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = p.parse_args(argv)
    rows = repeat(args.protocol, Path(args.work), args.steps, args.threads)
    print("| threads | steps | max abs weight difference between two repeats | bit-identical |")
    print("|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['threads']} | {r['steps']} | {r['max_abs_weight_difference']:.3g} | "
              f"{'yes' if r['bit_identical'] else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
