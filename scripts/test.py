#!/usr/bin/env python
"""Evaluate checkpoints, as OpenPCDet's tools/test.py (same arguments; run from the repo root or scripts/).

    python scripts/test.py --cfg_file cfgs/kitti_models/second.yaml --ckpt output/.../ckpt/checkpoint_epoch_80.pth
    python scripts/test.py --cfg_file cfgs/kitti_models/second.yaml --eval_all [--ckpt_dir DIR]
    bash scripts/dist_test.sh 2 --cfg_file ... --ckpt ...
"""
import sys
from pathlib import Path

try:
    import pcdet_trail  # noqa: F401
except ImportError:  # not installed: use the checkout this script lives in
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_trail.engine import cli, test_runner


def main(argv=None):
    args, cfg = cli.parse_config(cli.test_parser(), argv)
    return test_runner.main(args, cfg)


if __name__ == "__main__":
    sys.exit(cli.run_guarded(main, "test.py"))
