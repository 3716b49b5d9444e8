"""Write OpenPCDet's own state_dict key/shape list of the Part-A2 cfgs (tests/data/reference/
openpcdet_state_dict_keys_parta2.txt), in the format of tests/data/reference/openpcdet_state_dict_keys.txt.

    python benchmarks/dump_openpcdet_parta2_keys.py --openpcdet /path/to/OpenPCDet [--out FILE] [CFG ...]

Each cfg (default: kitti_models/PartA2.yaml, kitti_models/PartA2_free.yaml, waymo_models/PartA2.yaml, read from
the checkout's tools/cfgs/, else from our byte copies in cfgs/) is built with OpenPCDet's own model code,
imported as benchmarks/compare_openpcdet_parta2.py does (bare packages, our ops, the real spconv 2.3.8 CPU
build), on a dataset stub giving its grid, and `model.state_dict()` is printed in order: one
`<key> <shape> <dtype>` line per entry under a `===== <cfg> grid [X Y Z] nkeys N nparams P` line and the
module_list class names.
"""
from __future__ import annotations

import argparse
import copy
import os
import subprocess
import sys
from pathlib import Path
from typing import List

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from compare_openpcdet_parta2 import install_openpcdet, load_cfg  # noqa: E402
from compare_openpcdet_pointrcnn import snapshot, uninstall_openpcdet  # noqa: E402
from compare_openpcdet_pvrcnn import dataset_stub  # noqa: E402

DEFAULT_CFGS = ['kitti_models/PartA2.yaml', 'kitti_models/PartA2_free.yaml', 'waymo_models/PartA2.yaml']
DEFAULT_OUT = REPO_ROOT / 'tests' / 'data' / 'reference' / 'openpcdet_state_dict_keys_parta2.txt'


def model_rows(model, cfg_name: str, grid: np.ndarray) -> List[str]:
    state = model.state_dict()
    nparams = sum(p.numel() for p in model.parameters())
    rows = [f'===== cfgs/{cfg_name} grid {grid} nkeys {len(state)} nparams {nparams}',
            f'module_list: {[type(m).__name__ for m in model.module_list]}']
    rows += [f'{key} {tuple(value.shape)} {str(value.dtype).replace("torch.", "")}' for key, value in state.items()]
    return rows


def commit_of(openpcdet_dir: Path) -> str:
    """The checkout's commit (git), else 'unknown' (an exported tree has no .git)."""
    try:
        return subprocess.run(['git', '-C', str(openpcdet_dir), 'rev-parse', 'HEAD'], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (subprocess.CalledProcessError, FileNotFoundError):
        return 'unknown'


def header(commit: str) -> List[str]:
    return ['# OpenPCDet state_dict key/shape dumps of the Part-A2 cfgs',
            f'# Source: open-mmlab/OpenPCDet @ {commit} (pcdet 0.6.0).',
            '# Produced by benchmarks/dump_openpcdet_parta2_keys.py: OpenPCDet\'s own detector classes (PartA2Net, '
            'PointRCNN) built on CPU (its CUDA ops replaced by pcdet_trail.ops, real spconv 2.3.8 CPU build) with '
            'model_cfg=cfg.MODEL, num_class=len(CLASS_NAMES), printing model.state_dict() in order.',
            "# Line format: <key> <shape> <dtype>. '=====' lines start a model; 'grid' = dataset grid_size [X,Y,Z]; "
            "nkeys includes global_step and BN num_batches_tracked.",
            '# Spconv weights are in spconv>=2.2 layout [out, kD, kH, kW, in].', '']


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('cfgs', nargs='*', default=DEFAULT_CFGS, help='cfg paths relative to tools/cfgs/')
    parser.add_argument('--openpcdet', type=Path, default=os.environ.get('OPENPCDET_ROOT'),
                        help='OpenPCDet checkout (folder holding pcdet/); default $OPENPCDET_ROOT')
    parser.add_argument('--commit', default=None, help='commit to name in the header (default: git rev-parse)')
    parser.add_argument('--out', type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()
    if args.openpcdet is None:
        parser.error('--openpcdet (or OPENPCDET_ROOT) is required')
    openpcdet_dir = args.openpcdet.resolve()
    lines = header(args.commit or commit_of(openpcdet_dir))
    saved = snapshot()
    try:
        classes = install_openpcdet(openpcdet_dir)
        for name in args.cfgs:
            theirs_cfg = openpcdet_dir / 'tools' / 'cfgs' / name
            cfg = load_cfg(theirs_cfg if theirs_cfg.is_file() else REPO_ROOT / 'cfgs' / name)
            dataset = dataset_stub(cfg)
            model = classes[cfg.MODEL.NAME](model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES),
                                            dataset=dataset)
            lines += model_rows(model, name, np.asarray(dataset.grid_size))
            print(f'{name}: {len(model.state_dict())} keys', flush=True)
    finally:
        uninstall_openpcdet(saved)
    args.out.write_text('\n'.join(lines) + '\n')
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
