#!/usr/bin/env python
"""Evaluate checkpoints, as OpenPCDet's tools/test.py (same arguments; run from the repo root or scripts/).

    python scripts/test.py --cfg_file cfgs/kitti_models/second.yaml --ckpt output/.../ckpt/checkpoint_epoch_80.pth
    python scripts/test.py --cfg_file cfgs/kitti_models/second.yaml --eval_all [--ckpt_dir DIR]
    bash scripts/dist_test.sh 2 --cfg_file ... --ckpt ...

Extras: `--use_amp` (fp16 on CUDA, bf16 on CPUs with AMX / AVX512-BF16; env PCDET_TRAIL_FORCE_BF16=1 forces bf16)
and `--fuse` (Conv + BN folded for inference, `model.fuse_for_inference()`; the state_dict is untouched).
`--workers` is capped at the CPUs this process may use.
"""
import sys
from pathlib import Path

try:
    import pcdet_trail  # noqa: F401
except ImportError:  # not installed: use the checkout this script lives in
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_trail.engine import cli, test_runner
from pcdet_trail.utils.common_utils import create_logger
from pcdet_trail.utils.cpu_features import cap_workers


def main(argv=None):
    args, cfg = cli.parse_config(cli.test_parser(), argv)
    args.workers, note = cap_workers(args.workers)
    if note:
        create_logger().info(note)
    return test_runner.main(args, cfg)


if __name__ == "__main__":
    sys.exit(cli.run_guarded(main, "test.py"))
