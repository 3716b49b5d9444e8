#!/usr/bin/env python
"""Run a trained detector on point-cloud files, as OpenPCDet's tools/demo.py, saving per frame a bird's-eye-view
PNG and a self-contained interactive 3D HTML page (ground truth too for frames in a KITTI layout).

    python scripts/demo.py --cfg_file cfgs/kitti_models/second.yaml --ckpt second.pth --data_path points.bin

Conv + BN pairs are folded for inference by default (`model.fuse_for_inference()`, same boxes to float
rounding); `--no_fuse` runs the model as trained.
"""
import sys
from pathlib import Path

try:
    import pcdet_trail  # noqa: F401
except ImportError:  # not installed: use the checkout this script lives in
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_trail.engine import cli


def main(argv=None):
    parser = cli.demo_parser()
    args = parser.parse_args(argv)
    cli.import_plugins()
    cfg = cli.load_cfg(args.cfg_file, None, cli.reset_global_cfg())
    from pcdet_trail.engine import demo

    return demo.main(args, cfg)


if __name__ == "__main__":
    sys.exit(cli.run_guarded(main, "demo.py"))
