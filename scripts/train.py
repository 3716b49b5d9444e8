#!/usr/bin/env python
"""Train a detector, as OpenPCDet's tools/train.py (same arguments; run from the repo root or from scripts/).

    python scripts/train.py --cfg_file cfgs/kitti_models/second.yaml [--batch_size 4] [--epochs 80] ...
    bash scripts/dist_train.sh 2 --cfg_file cfgs/kitti_models/second.yaml     # torchrun, NCCL / Gloo

Outputs go to output/<EXP_GROUP_PATH>/<TAG>/<extra_tag>/ (ckpt/, eval/, tensorboard/, log_train_*.txt);
a restarted run resumes from the newest complete checkpoint in ckpt/.
"""
import sys
from pathlib import Path

try:
    import pcdet_trail  # noqa: F401
except ImportError:  # not installed: use the checkout this script lives in
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_trail.engine import cli, train_runner


def main(argv=None):
    args, cfg = cli.parse_config(cli.train_parser(), argv)
    return train_runner.main(args, cfg)


if __name__ == "__main__":
    sys.exit(cli.run_guarded(main, "train.py"))
