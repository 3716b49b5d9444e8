"""CPU speed of every detector's CPU-size cfg: evaluation ms per frame and training ms per step (issue 37 item 4).

    python benchmarks/bench_detectors.py [--threads 1] [--eval_frames 6] [--train_steps 4] [--only NAME ...]
        [--json benchmarks/results/detector_speed.json]

Each `_tiny` cfg of `cfgs/kitti_models/` and `cfgs/waymo_models/` (the ones the tests, overfit checks and CPU
experiments use: OpenPCDet's modules and key names, smaller widths) on simulated frames of its dataset (simulator
seed 0): the median forward of one frame in eval mode (batch 1, `torch.no_grad`, post-processing included), and
the median training step (batch 2: forward, backward, clip, Adam step), one warm-up each left out. The ratio column
divides by SECOND-tiny measured in the same invocation (first and again last, the mean of the two; both are in the
JSON), so it survives other load on the machine better than the milliseconds do.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.profile_step import build_cfg, load_batches, simulated  # noqa: E402

# name -> (cfg, dataset format, what OpenPCDet calls it)
DETECTORS = {
    "SECOND": ("cfgs/kitti_models/second_tiny.yaml", "kitti", "kitti_models/second.yaml"),
    "PointRCNN": ("cfgs/kitti_models/pointrcnn_tiny.yaml", "kitti", "kitti_models/pointrcnn.yaml"),
    "PV-RCNN": ("cfgs/kitti_models/pv_rcnn_tiny.yaml", "kitti", "kitti_models/pv_rcnn.yaml"),
    "Part-A2-Anchor": ("cfgs/kitti_models/PartA2_tiny.yaml", "kitti", "kitti_models/PartA2.yaml"),
    "Part-A2-Free": ("cfgs/kitti_models/PartA2_free_tiny.yaml", "kitti", "kitti_models/PartA2_free.yaml"),
    "Voxel R-CNN (Car)": ("cfgs/kitti_models/voxel_rcnn_car_tiny.yaml", "kitti", "kitti_models/voxel_rcnn_car.yaml"),
    "CenterPoint": ("cfgs/waymo_models/centerpoint_tiny.yaml", "waymo", "waymo_models/centerpoint.yaml"),
    "CenterPoint + PV-RCNN stage 2": ("cfgs/waymo_models/pv_rcnn_with_centerhead_rpn_tiny.yaml", "waymo",
                                      "waymo_models/pv_rcnn_with_centerhead_rpn.yaml"),
    "CenterPoint + PV-RCNN stage 2, KITTI (ours)": ("cfgs/kitti_models/pv_rcnn_centerhead_tiny.yaml", "kitti",
                                                    "— (waymo_models/pv_rcnn_with_centerhead_rpn.yaml on KITTI)"),
    "CenterPoint + Voxel R-CNN stage 2 (dyn. voxels)": (
        "cfgs/waymo_models/voxel_rcnn_with_centerhead_dyn_voxel_tiny.yaml", "waymo",
        "waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml"),
}
REFERENCE = "SECOND"


def _waymo_sets(data_format: str) -> List[str]:
    # the simulated Waymo folders are small: every frame of a sequence (OpenPCDet's cfg samples every 5th)
    return ["DATA_CONFIG.SAMPLED_INTERVAL", "{'train': 1, 'test': 1}"] if data_format == "waymo" else []


def eval_ms(cfg_file: str, data: Path, data_format: str, frames: int) -> float:
    """Median ms of one frame's eval forward (batch 1, post-processing included), the first left out."""
    from pcdet_trail.models import load_data_to_device

    model, _, loader, _ = build_cfg(cfg_file, 1, data, _waymo_sets(data_format), training=False)
    model.eval()
    batches, _ = load_batches(loader, frames + 1)
    times = []
    with torch.no_grad():
        for batch in batches:
            batch = dict(batch)
            load_data_to_device(batch, torch.device("cpu"))
            start = time.perf_counter()
            model(batch)
            times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times[1:])


def train_ms(cfg_file: str, data: Path, data_format: str, steps: int) -> float:
    """Median ms of one training step at batch 2 (forward, backward, clip, Adam), the first left out."""
    from pcdet_trail.models import load_data_to_device

    model, optimizer, loader, cfg = build_cfg(cfg_file, 2, data, _waymo_sets(data_format))
    batches, _ = load_batches(loader, steps + 1)
    times = []
    for batch in batches:
        batch = dict(batch)
        load_data_to_device(batch, torch.device("cpu"))
        start = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        ret, _, _ = model(batch)
        ret["loss"].mean().backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.OPTIMIZATION.GRAD_NORM_CLIP)
        optimizer.step()
        model.update_global_step()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times[1:])


def measure_one(name: str, work: Path, eval_frames: int, train_steps: int) -> Dict:
    cfg_file, data_format, openpcdet = DETECTORS[name]
    data = simulated(work / data_format, max(8, 2 * (train_steps + 1)), data_format)
    row = {"cfg": cfg_file, "openpcdet_cfg": openpcdet, "dataset": data_format,
           "eval_ms_per_frame": eval_ms(cfg_file, data, data_format, eval_frames),
           "train_ms_per_step": train_ms(cfg_file, data, data_format, train_steps)}
    print(f"[bench_detectors] {name}: eval {row['eval_ms_per_frame']:.0f} ms / frame, train "
          f"{row['train_ms_per_step']:.0f} ms / step", flush=True)
    return row


def measure(names: List[str], work: Path, eval_frames: int, train_steps: int) -> Dict[str, Dict]:
    """Each detector once; the reference first and again last, its row the mean of the two (both kept), so a
    change of load during the run shows up in the reference's own spread."""
    rows = {name: measure_one(name, work, eval_frames, train_steps) for name in names}
    if REFERENCE in rows and len(rows) > 1:
        first, last = rows[REFERENCE], measure_one(REFERENCE, work, eval_frames, train_steps)
        for key in ("eval_ms_per_frame", "train_ms_per_step"):
            first[f"{key}_first_last"] = [first[key], last[key]]
            first[key] = (first[key] + last[key]) / 2
    return rows


def table(rows: Dict[str, Dict]) -> str:
    ref = rows.get(REFERENCE)
    lines = ["| detector (CPU-size cfg) | OpenPCDet cfg | eval ms / frame | train ms / step (batch 2) | "
             f"eval / {REFERENCE} | train / {REFERENCE} |", "|---|---|---:|---:|---:|---:|"]
    for name, r in rows.items():
        ratios = ("—", "—") if ref is None else (f"{r['eval_ms_per_frame'] / ref['eval_ms_per_frame']:.2f}",
                                                 f"{r['train_ms_per_step'] / ref['train_ms_per_step']:.2f}")
        lines.append(f"| {name} (`{r['cfg']}`) | `{r['openpcdet_cfg']}` | {r['eval_ms_per_frame']:.0f} | "
                     f"{r['train_ms_per_step']:.0f} | {ratios[0]} | {ratios[1]} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--eval_frames", type=int, default=6)
    p.add_argument("--train_steps", type=int, default=4)
    p.add_argument("--only", nargs="+", default=None, choices=sorted(DETECTORS), metavar="NAME",
                   help=f"a subset of: {', '.join(DETECTORS)} (the reference {REFERENCE} is always measured)")
    p.add_argument("--work_dir", default=None, help="the simulated frames (kept and reused)")
    p.add_argument("--json", default=None, help="also write the numbers here")
    args = p.parse_args(argv)
    if args.eval_frames < 1 or args.train_steps < 1:
        p.error("--eval_frames and --train_steps must be >= 1")
    torch.set_num_threads(args.threads)
    names = list(DETECTORS) if args.only is None else [REFERENCE] + [n for n in args.only if n != REFERENCE]
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="bench_detectors_"))
    rows = measure(names, work, args.eval_frames, args.train_steps)
    print(f"\ntorch {torch.__version__}, {args.threads} thread(s), median of {args.eval_frames} frames / "
          f"{args.train_steps} steps after one warm-up, simulated frames\n")
    print(table(rows))
    if args.json:
        out = Path(args.json)
        record = {"threads": args.threads, "torch": torch.__version__, "cpu": _cpu(),
                  "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rows": rows}
        tmp = out.with_suffix(out.suffix + ".tmp")
        tmp.write_text(json.dumps(record, indent=1) + "\n")
        tmp.replace(out)


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    main()
