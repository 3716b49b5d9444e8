"""How far fine-tuning moves a backbone from its init: per block, ||w_final - w_init|| / ||w_init|| and the cosine
between the two, for the campaign's finished runs whose init and last checkpoint are on this machine.

    python benchmarks/finetune_drift.py [--protocol v2] [--runs second_trail_r20_sub0_nui0 ...] [--json out.json]

A pre-trained init that fine-tuning moves by more than its own norm, at a cosine near that of a random init, has
been largely overwritten: what it held can then help only through the first steps. Scratch inits are not stored
(they are drawn inside train.py), so the random reference is the negative control's re-seeded backbone, which is.
Blocks: SECOND's VoxelBackBone8x stages and BaseBEVBackbone levels (conv / deconv weights, BN left out).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

BLOCKS = ("backbone_3d.conv_input", "backbone_3d.conv1", "backbone_3d.conv2", "backbone_3d.conv3",
          "backbone_3d.conv4", "backbone_3d.conv_out", "backbone_2d.blocks.0", "backbone_2d.blocks.1",
          "backbone_2d.deblocks")


def block_drift(init: Dict[str, torch.Tensor], final: Dict[str, torch.Tensor]) -> Dict[str, Dict[str, float]]:
    """{block: {'relative': ||Δw|| / ||w_init||, 'cosine': <w_init, w_final> / (|w_init| |w_final|)}} over the
    block's conv weights (tensors of 2+ dims present in both states)."""
    out = {}
    for block in BLOCKS:
        keys = [k for k in init if k.startswith(block + ".") and init[k].dim() > 1 and k in final]
        if not keys:
            continue
        a = torch.cat([init[k].float().flatten() for k in keys])
        b = torch.cat([final[k].float().flatten() for k in keys])
        out[block] = {"relative": float((b - a).norm() / a.norm()),
                      "cosine": float(torch.dot(a, b) / (a.norm() * b.norm()))}
    return out


def last_checkpoint(run_dir: Path) -> Optional[Path]:
    ckpts = sorted((run_dir / "ckpt").glob("checkpoint_epoch_*.pth"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    return ckpts[-1] if ckpts else None


def run_drift(record: Dict, work: Path) -> Optional[Dict]:
    """The drift of one result record's run (None when its init or checkpoints are not on this machine)."""
    from pcdet_trail.utils.checkpoint import load_checkpoint

    if record.get("init_checkpoint") is None:
        return None
    init_file = Path(record["init_checkpoint"]["file"].replace("<work>", str(work)))
    final = last_checkpoint(work / "runs" / record["protocol"] / record["run_id"])
    if not init_file.is_file() or final is None:
        return None
    drift = block_drift(load_checkpoint(init_file)["model_state"], load_checkpoint(final)["model_state"])
    return {"run_id": record["run_id"], "init": record["init"], "checkpoint": final.name, "blocks": drift}


def table(rows: List[Dict]) -> str:
    blocks = [b for b in BLOCKS if any(b in r["blocks"] for r in rows)]
    short = [b.split(".", 1)[1] for b in blocks]
    lines = ["| run | init | " + " | ".join(short) + " |", "|---|---|" + "---:|" * len(blocks)]
    for r in rows:
        cells = [f"{r['blocks'][b]['relative']:.2f} ({r['blocks'][b]['cosine']:.2f})" if b in r["blocks"] else "—"
                 for b in blocks]
        lines.append(f"| {r['run_id']} | {r['init']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--protocol", default="v2")
    p.add_argument("--results", default=str(REPO / "benchmarks" / "results"))
    p.add_argument("--work", default=str(REPO / "output" / "campaign"))
    p.add_argument("--runs", nargs="*", default=None, help="run ids (default: every run found here)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rows = []
    for path in sorted((Path(args.results) / args.protocol).glob("*.json")):
        record = json.loads(path.read_text())
        if args.runs and record["run_id"] not in args.runs:
            continue
        drift = run_drift(record, Path(args.work))
        if drift is not None:
            rows.append(drift)
    if not rows:
        raise SystemExit(f"finetune_drift: no run of {args.protocol} has its init and checkpoints under {args.work}")
    print("||w_final − w_init|| / ||w_init|| per block (cosine of w_init and w_final in brackets)\n")
    print(table(rows))
    if args.json:
        out = Path(args.json)
        tmp = out.with_suffix(out.suffix + ".tmp")
        tmp.write_text(json.dumps({"protocol": args.protocol, "rows": rows}, indent=1) + "\n")
        tmp.replace(out)


if __name__ == "__main__":
    main()
