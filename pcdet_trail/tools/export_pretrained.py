"""Export a pre-training checkpoint for fine-tuning and the model zoo: the weights a detector loads, nothing else.

A TraIL-Det pre-training checkpoint (`TrailPretrain`) holds the backbone that a detector fine-tunes from, under
the detector's module names (vfe, backbone_3d, map_to_bev, backbone_2d, ...), plus the pre-training heads
(`trail_*`: the input projection, the TraIL MAE, the D&S head; a peer method's own heads likewise,
`PRETRAIN_HEAD_PREFIXES`) and the optimizer state. `--pretrained_model`
loads matching names only, so the heads and the optimizer are dead weight, and so is `global_step` (the
pre-training's step counter, which only counts: the detector counts its own steps from 0). This writes OpenPCDet's checkpoint
layout `{epoch, it, model_state, version}` without them (xz-compressed when `--out` ends in `.pth.xz`, which every
`--pretrained_model` reads as it reads a `.pth`) and a JSON card beside it: sha256 and size of the file, the
source checkpoint and its sha256, the modules kept and their parameter count, and the entries of `--meta` (a JSON
file: the command that made it, its data, measured figures).

    python -m pcdet_trail.tools.export_pretrained --ckpt output/pretrain/ckpt/checkpoint_epoch_3.pth \
        --out model_zoo/second_tiny_trail_sim_kitti.pth.xz [--meta facts.json]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import torch

from pcdet_trail.utils.checkpoint import (XZ_SUFFIX, load_checkpoint, model_state_of, save_checkpoint,
                                          save_compressed_checkpoint)
from pcdet_trail.utils.common_utils import atomic_write_bytes
from pcdet_trail.utils.errors import PcdetTrailError, UsageError

PRETRAIN_HEAD_PREFIX = "trail_"  # TrailPretrain's own modules: not part of any detector
# every pre-training's own top-level modules (TraIL-Det's and the peers' of `pcdet_trail/models/detectors/`):
# projection heads, DepthContrast's momentum copy of the backbone and its key queue, Occupancy-MAE's decoder
PRETRAIN_HEAD_PREFIXES = (PRETRAIN_HEAD_PREFIX, "point_contrast_", "depth_contrast_", "occupancy_decoder")
CARD_SUFFIX = ".json"


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def detector_state(model_state: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """The tensors under a detector's module names: the pre-training heads (`PRETRAIN_HEAD_PREFIXES`) and bare
    counters dropped."""
    return {k: v for k, v in model_state.items() if "." in k and not k.startswith(PRETRAIN_HEAD_PREFIXES)}


def top_level_modules(state: Dict[str, torch.Tensor]) -> List[str]:
    return list(dict.fromkeys(k.split(".")[0] for k in state))


def card_path(out: Path) -> Path:
    """`model_zoo/x.pth.xz` -> `model_zoo/x.json`; `x.pth` -> `x.json`."""
    name = out.name[: -len(XZ_SUFFIX)] if out.name.endswith(XZ_SUFFIX) else out.stem
    return out.with_name(name + CARD_SUFFIX)


def export(ckpt: Path, out: Path, meta: Optional[Dict] = None) -> Dict:
    """Write the detector-only checkpoint `out` and its card; returns the card."""
    checkpoint = load_checkpoint(ckpt)
    state = detector_state(model_state_of(checkpoint, ckpt))
    if not state:
        raise UsageError(f"--ckpt {ckpt}: no detector weights in it (every key is a pre-training head or a counter)")
    body = {"epoch": checkpoint.get("epoch"), "it": checkpoint.get("it"), "model_state": state,
            "version": checkpoint.get("version")}
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.name.endswith(XZ_SUFFIX):
        save_compressed_checkpoint(body, out)
    elif out.suffix == ".pth":
        save_checkpoint(body, out.with_suffix(""))
    else:
        raise UsageError(f"--out {out}: expected a name ending in .pth or {XZ_SUFFIX}")
    card = {"file": out.name, "sha256": sha256_of(out), "bytes": out.stat().st_size,
            "source_checkpoint": str(ckpt), "source_sha256": sha256_of(ckpt),
            "epoch": checkpoint.get("epoch"), "it": checkpoint.get("it"), "version": checkpoint.get("version"),
            "modules": top_level_modules(state), "parameters": int(sum(v.numel() for v in state.values())),
            **(meta or {})}
    atomic_write_bytes(card_path(out), (json.dumps(card, indent=2) + "\n").encode())
    return card


def verify(path: Path) -> Dict:
    """The card of `path`, after checking that the file is the one it describes (sha256); one-line errors."""
    card_file = card_path(path)
    if not path.is_file():
        raise UsageError(f"{path}: file not found")
    if not card_file.is_file():
        raise UsageError(f"{path}: its card {card_file} is missing")
    card = json.loads(card_file.read_text())
    if card.get("sha256") != sha256_of(path):
        raise UsageError(f"{path}: sha256 differs from the one in {card_file} (a changed or truncated file; "
                         f"git lfs or a partial download?)")
    return card


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m pcdet_trail.tools.export_pretrained",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", type=Path, required=True, help="pre-training (or any) checkpoint")
    parser.add_argument("--out", type=Path, required=True, help=f"output .pth or {XZ_SUFFIX}")
    parser.add_argument("--meta", type=Path, default=None, help="JSON object merged into the card")
    return parser.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    try:
        meta = None
        if args.meta is not None:
            if not args.meta.is_file():
                raise UsageError(f"--meta {args.meta}: file not found")
            meta = json.loads(args.meta.read_text())
            if not isinstance(meta, dict):
                raise UsageError(f"--meta {args.meta}: expected a JSON object")
        card = export(args.ckpt, args.out, meta)
    except (PcdetTrailError, json.JSONDecodeError) as err:
        print(f"export_pretrained: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({card['bytes'] / 1e6:.2f} MB, {card['parameters']:,} parameters of "
          f"{', '.join(card['modules'])}) and {card_path(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
