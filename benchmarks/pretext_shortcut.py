"""Which input solves the pre-training pretext: the backbone features, the geometry, or both?

A contrastive pretext teaches the backbone only as much as the backbone is needed to solve it. TraIL-Det's encoder
sees two inputs per proposal: the backbone features F sampled at the centre and its K neighbours, and the
geometry of the ball (the TraIL rows, and for ProposalContrast's encoder the neighbours' relative xyz and for both
the valid-neighbour mask). When the geometry alone matches a proposal to its partner in the other view, the IPD
loss can be driven down without the backbone, and pre-training teaches the backbone little.

This script measures it on a trained pre-training checkpoint: the IPD accuracy (% of rows whose positive beats the
hardest negative, `DSLoss`) of fixed pre-training batches with one input group's information removed in view 2:
that group is permuted across the proposals of the frame (so its distribution stays the same and only its
correspondence with view 1 is lost).

    full            nothing removed (the pretext as trained)
    backbone off    F of view 2 permuted: what the geometry alone matches
    geometry off    TraIL rows, relative xyz and masks of view 2 permuted: what the backbone alone matches
    both off        both permuted (chance)

Beside them, the raw inputs matched by nearest neighbour across the views (no encoder): how instance-telling the
backbone features at the centres and the TraIL rows are by themselves.

    python benchmarks/pretext_shortcut.py --cfg_file RUN/second_tiny_kitti.yaml --ckpt RUN/ckpt/checkpoint_epoch_3.pth \
        --names trail --batches 8 --out /tmp/shortcut

The cfg is the one the pre-training run copied into its output folder (with the driver's --set applied).
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ABLATIONS = ("full", "backbone off", "geometry off", "both off")


def raw_match_accuracy(features: torch.Tensor) -> float:
    """features (B, N, D), b = 2 * scene + view -> % of view-1 rows whose nearest view-2 row (Euclidean, same
    scene) is their partner: how instance-telling an input is before any training (chance 100 / N)."""
    hits = []
    for b in range(0, features.shape[0], 2):
        dist = torch.cdist(features[b].float(), features[b + 1].float())  # (N, N)
        hits.append(dist.argmin(dim=1) == torch.arange(features.shape[1]))
    return float(torch.cat(hits).float().mean() * 100.0)


@torch.no_grad()
def ipd_accuracy(model, batch: dict, ablation: str, seed: int) -> Dict[str, float]:
    """IPD accuracy, IPD and ICS losses of one batch with `ablation`'s input group of view 2 permuted (the
    groups of `TrailPretrain.pretext_inputs`; the training log's shortcut measure permutes the same ones)."""
    from pcdet_trail.trail.health import permute_view2, view2_permutations

    batch = model.run_backbone(copy.deepcopy(batch))
    group = model.group(batch)
    trail = model.trail_rows(group) if model.trail_cfg.use_trail else None
    inputs = model.pretext_inputs(group, trail, model.backbone_proposal_features(batch, group))
    perms = view2_permutations(inputs["x_c"].shape[0], inputs["x_c"].shape[1], seed, inputs["x_c"].device)
    permuted = dict(inputs)
    if ablation in ("backbone off", "both off"):
        permuted.update({k: permute_view2(inputs[k], perms) for k in ("x_c", "x_n")})
    if ablation in ("geometry off", "both off"):
        permuted.update({k: permute_view2(v, perms) for k, v in inputs.items()
                         if k in ("valid", "rel_pos", "rows", "centre_row")})
    z, s = model.embed_inputs(batch, group, permuted)
    _, tb_dict = model.compute_loss(z, s)
    out = {key: float(tb_dict[key]) for key in ("ipd_acc", "loss_ipd", "loss_ics")}
    if ablation == "full":  # the inputs themselves, matched by nearest neighbour
        out["match_backbone"] = raw_match_accuracy(inputs["x_c"])
        if trail is not None:
            out["match_trail"] = raw_match_accuracy(trail[0].flatten(2))  # (B, N, T * W_t) rows of the tokens
    return out


def collect_batches(cfg, num_batches: int, seed: int) -> Tuple[List[dict], object]:
    """`num_batches` training batches of the pre-training cfg (paired views), made once with fixed seeds."""
    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.models import load_data_to_device

    np.random.seed(seed)
    torch.manual_seed(seed)
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False, workers=0,
                                          training=True, logger=logging.getLogger("pcdet_trail.shortcut"))
    batches = []
    for i in range(num_batches):
        batches.append(load_data_to_device(dataset.collate_batch([dataset[2 * i], dataset[2 * i + 1]]), "cpu"))
    return batches, dataset


def evaluate(cfg, dataset, ckpt: Optional[str], batches: List[dict], seed: int) -> Dict[str, Dict[str, float]]:
    """Mean IPD accuracy / loss per ablation; BatchNorm in train mode (batch statistics), as in pre-training."""
    from pcdet_trail.models import build_network

    torch.manual_seed(seed)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    if ckpt is not None:
        model.load_params_from_file(filename=ckpt, logger=logging.getLogger("pcdet_trail.shortcut"), to_cpu=True)
    state = copy.deepcopy(model.state_dict())
    out = {}
    for ablation in ABLATIONS:
        model.load_state_dict(state)  # train-mode BN moves the running statistics: every ablation starts equal
        model.train()
        rows = [ipd_accuracy(model, batch, ablation, seed + i) for i, batch in enumerate(batches)]
        out[ablation] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    return out


def format_table(results: Dict[str, Dict[str, Dict[str, float]]]) -> str:
    """IPD accuracy per ablation, then the nearest-neighbour match of the raw inputs (backbone F, TraIL rows)."""
    lines = ["| checkpoint | " + " | ".join(f"IPD acc % ({a})" for a in ABLATIONS)
             + " | NN match % (backbone F) | NN match % (TraIL rows) |", "|---|" + "---:|" * (len(ABLATIONS) + 2)]
    for name, res in results.items():
        full = res["full"]
        raw = [f"{full[k]:.1f}" if k in full else "—" for k in ("match_backbone", "match_trail")]
        lines.append(f"| {name} | " + " | ".join(f"{res[a]['ipd_acc']:.1f}" for a in ABLATIONS) + " | "
                     + " | ".join(raw) + " |")
    return "\n".join(lines)


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cfg_file", nargs="+", required=True,
                   help="pre-training cfg per checkpoint (one for all, or one each)")
    p.add_argument("--ckpt", nargs="+", required=True, help="pre-training checkpoints ('random': an untrained init)")
    p.add_argument("--names", nargs="+", default=None)
    p.add_argument("--data_path", default=None, help="DATA_CONFIG.DATA_PATH (default: the cfg's)")
    p.add_argument("--batches", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="folder for shortcut.json / shortcut.md")
    p.add_argument("--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=None,
                   help="cfg overrides for every checkpoint (KEY VALUE ...), as the pre-training ran with")
    return p.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file

    args = parse_args(argv)
    cfg_files = args.cfg_file * len(args.ckpt) if len(args.cfg_file) == 1 else args.cfg_file
    names = args.names or [Path(c).parent.parent.name if c != "random" else "random init" for c in args.ckpt]
    if len(cfg_files) != len(args.ckpt) or len(names) != len(args.ckpt):
        raise SystemExit("pretext_shortcut: error: expected one --cfg_file (or one per --ckpt) and one --names "
                         "per --ckpt")
    results = {}
    for cfg_file, ckpt, name in zip(cfg_files, args.ckpt, names):
        cfg = cfg_from_yaml_file(cfg_file, EasyDict())
        if args.set_cfgs:
            cfg_from_list(args.set_cfgs, cfg)
        if args.data_path:
            cfg.DATA_CONFIG.DATA_PATH = args.data_path
        batches, dataset = collect_batches(cfg, args.batches, args.seed)
        results[name] = evaluate(cfg, dataset, None if ckpt == "random" else ckpt, batches, args.seed)
        print(f"[shortcut] {name}: " + ", ".join(f"{a} {r['ipd_acc']:.1f} %" for a, r in results[name].items()),
              flush=True)
    table = format_table(results)
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "shortcut.json").write_text(json.dumps(results, indent=2))
        (out / "shortcut.md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
