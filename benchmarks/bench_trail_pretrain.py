"""One TraIL-Det pre-training iteration with the SECOND backbone, split by stage.

    python benchmarks/bench_trail_pretrain.py [--cfg_file cfgs/trail_models/second_kitti.yaml] [--device cpu|cuda]
        [--repeats 3] [--threads 2] [--data_path KITTI_ROOT] [--set KEY VALUE ...]

The frame is a simulated KITTI-format sweep (the built-in LiDAR simulator, HDL-64E, about 120 000 points over
360 degrees; or the first frame of `--data_path`). Rows (medians over `--repeats` after one warm-up):

* views: the data pipeline of one scene, `DatasetTemplate.__getitem__` with `TRAIL_VIEWS` (RANSAC ground,
  two augmented views, overlap, BEV FPS, then the encoder and the voxelizer for both views);
  views (pairing only): `make_paired_views` alone (the rest is the usual voxelization, done twice);
* backbone forward: VFE -> VoxelBackBone8x -> HeightCompression -> BaseBEVBackbone on both views;
* sampling: neighbour pool + ball query (K, r) and bilinear BEV sampling at the centres and neighbours;
* descriptor: the TraIL's points (`DESCRIPTOR.POINTS`: cloud = a kNN over the view, capped at NSAMPLE) and the
  TraIL itself (PDD(k), lexsort, resize, the rows of `DESCRIPTOR.ROWS`); MAE: input projection + TraIL MAE;
  losses: D&S head + IPD + ICS;
* backward: `loss.backward()` of the whole iteration;
* backbone forward + backward (reference): the backbone alone with a fixed random projection of
  `spatial_features_2d` as the loss.

TraIL overhead = (forward stages after the backbone) + (backward - backbone backward), against the reference;
goal <= 25 %. The descriptor's share of the whole step (views + forward + backward) is printed too; goal <= 25 %
(issue 34). Compare descriptor settings with `--set MODEL.TRAIL.DESCRIPTOR.POINTS slots` etc. Prints a markdown
table.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from easydict import EasyDict  # noqa: E402

from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file  # noqa: E402
from pcdet_trail.datasets import build_dataloader  # noqa: E402
from pcdet_trail.models import build_network, load_data_to_device  # noqa: E402
from pcdet_trail.trail.views import make_paired_views  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn: Callable, device: torch.device):
    _sync(device)
    start = time.perf_counter()
    out = fn()
    _sync(device)
    return out, (time.perf_counter() - start) * 1000.0


def _data_root(args) -> Path:
    if args.data_path:
        return Path(args.data_path)
    from pcdet_trail.datasets.synthetic import kitti_writer

    root = Path(tempfile.mkdtemp(prefix="bench_trail_"))
    kitti_writer.write_dataset(root, 2, 0, seed=0, log=lambda *_: None)
    return root


def _iteration(model, batch: dict, device: torch.device) -> Dict[str, float]:
    """One forward + backward through the model's own stage methods; ms per stage."""
    times = {}
    batch = load_data_to_device({k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in batch.items()}, device)
    batch, times["backbone forward"] = _timed(lambda: model.run_backbone(batch), device)
    group, t_group = _timed(lambda: model.group(batch), device)
    t_ball = 0.0
    if model.trail_cfg.use_trail:  # group() made them once; timed again alone (same inputs, same result)
        _, t_ball = _timed(lambda: model.trail_ball(batch, group), device)
    trail, t_rows = _timed(lambda: model.trail_rows(group) if model.trail_cfg.use_trail else None, device)
    times["descriptor (TraIL points + rows)"] = t_ball + t_rows
    backbone, t_feat = _timed(lambda: model.backbone_proposal_features(batch, group), device)
    times["sampling (ball query + BEV)"] = max(t_group - t_ball, 0.0) + t_feat
    inputs = model.pretext_inputs(group, trail, backbone)
    (z, s), times["MAE"] = _timed(lambda: model.embed_inputs(batch, group, inputs), device)
    (loss, _), times["losses (D&S head + IPD + ICS)"] = _timed(lambda: model.compute_loss(z, s), device)
    _, times["backward"] = _timed(lambda: loss.backward(), device)
    model.zero_grad(set_to_none=True)
    return times


def _backbone_reference(model, batch: dict, device: torch.device) -> Dict[str, float]:
    batch = load_data_to_device({k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in batch.items()}, device)
    out, t_fwd = _timed(lambda: model.run_backbone(batch), device)
    features = out["spatial_features_2d"]
    projection = torch.randn(features.shape, generator=torch.Generator().manual_seed(0)).to(device)
    _, t_bwd = _timed(lambda: (features * projection).sum().backward(), device)
    model.zero_grad(set_to_none=True)
    return {"fwd": t_fwd, "bwd": t_bwd}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cfg_file", default=str(REPO_ROOT / "cfgs" / "trail_models" / "second_kitti.yaml"))
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--data_path", default=None)
    parser.add_argument("--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cfg = cfg_from_yaml_file(args.cfg_file, EasyDict())
    if args.set_cfgs:
        cfg_from_list(args.set_cfgs, cfg)
    cfg.DATA_CONFIG.DATA_PATH = str(_data_root(args))
    np.random.seed(0)
    torch.manual_seed(0)
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                     training=True)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).to(device).train()

    views_ms, pair_ms, runs, refs = [], [], [], []
    raw = dataset.get_lidar(dataset.kitti_infos[0]["point_cloud"]["lidar_idx"]) if hasattr(dataset, "kitti_infos") \
        else None
    for rep in range(args.repeats + 1):
        sample, t_views = _timed(lambda: dataset[0], torch.device("cpu"))
        batch = dataset.collate_batch([sample])
        if raw is not None:
            _, t_pair = _timed(lambda: make_paired_views(raw, dataset.trail_views, dataset.point_cloud_range,
                                                         np.random.default_rng(rep)), torch.device("cpu"))
        else:
            t_pair = float("nan")
        times = _iteration(model, batch, device)
        ref = _backbone_reference(model, batch, device)
        if rep > 0:  # the first run is a warm-up (numba compilation, allocator)
            views_ms.append(t_views)
            pair_ms.append(t_pair)
            runs.append(times)
            refs.append(ref)
    med = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
    ref_fwd = statistics.median(r["fwd"] for r in refs)
    ref_bwd = statistics.median(r["bwd"] for r in refs)
    added_fwd = sum(v for k, v in med.items() if k not in ("backbone forward", "backward"))
    added_bwd = max(med["backward"] - ref_bwd, 0.0)
    reference = ref_fwd + ref_bwd
    voxels = batch["voxels"].shape[0]
    print(f"device: {device} ({torch.get_num_threads()} threads), cfg {Path(args.cfg_file).name}, 1 scene = 2 views, "
          f"{voxels} voxels, {batch['trail_centers'].shape[1]} proposals x {model.trail_cfg.nsample} neighbours, "
          f"medians of {args.repeats}\n")
    print("| stage | ms |")
    print("|---|---:|")
    print(f"| views + voxelization (data pipeline, 1 scene) | {statistics.median(views_ms):.1f} |")
    print(f"| views (pairing only: RANSAC, augment, overlap, FPS) | {statistics.median(pair_ms):.1f} |")
    for key, value in med.items():
        print(f"| {key} | {value:.1f} |")
    print(f"| backbone forward + backward (reference) | {reference:.1f} |")
    print(f"| TraIL added in the model (forward after backbone + extra backward) | {added_fwd + added_bwd:.1f} |")
    step = statistics.median(views_ms) + sum(med.values())
    print(f"| whole step (views + forward + backward) | {step:.1f} |")
    print(f"\nTraIL overhead: {100.0 * (added_fwd + added_bwd) / reference:.1f} % of the backbone's forward + backward "
          f"(goal <= 25 %)")
    print(f"descriptor: {100.0 * med['descriptor (TraIL points + rows)'] / step:.1f} % of the whole step "
          f"(POINTS {model.trail_cfg.desc_points}, NSAMPLE {model.trail_cfg.desc_nsample}, ROWS "
          f"{model.trail_cfg.rows}; goal <= 25 %)")


if __name__ == "__main__":
    main()
