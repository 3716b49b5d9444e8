"""Write OpenPCDet's state_dict key / shape / dtype lists for cfgs, from OpenPCDet's own model code.

    python benchmarks/dump_openpcdet_state_dict_keys.py --openpcdet /path/to/OpenPCDet \
        [--out tests/data/reference/openpcdet_state_dict_keys_two_stage.txt] \
        [--cfg_file cfgs/kitti_models/voxel_rcnn_car.yaml ...]

Each detector is built on CPU by OpenPCDet's detector class (`detectors.__all__[MODEL.NAME](model_cfg=cfg.MODEL,
num_class=len(CLASS_NAMES), dataset=...)`, what its `build_network` does) from the checkout's own cfg file,
imported as `compare_openpcdet_voxel_rcnn.install_openpcdet` does: bare packages, the real spconv 2.3.8 CPU
build, compiled CUDA ops replaced by ours (they are only called in forward, never here). The output has the
format of tests/data/reference/openpcdet_state_dict_keys.txt: a '=====' line per model (cfg, dataset grid_size
[X, Y, Z], number of keys, number of parameters), its module_list, then `<key> <shape> <dtype>` in order.
"""
from __future__ import annotations

import argparse
import copy
import os
import subprocess
import sys
from pathlib import Path
from typing import List

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import compare_openpcdet_voxel_rcnn as compare  # noqa: E402

DEFAULT_OUT = HERE.parent / 'tests' / 'data' / 'reference' / 'openpcdet_state_dict_keys_two_stage.txt'


def openpcdet_commit(openpcdet_dir: Path) -> str:
    """The checkout's commit (git, else a `.commit` file beside pcdet/, else 'unknown')."""
    try:
        out = subprocess.run(['git', '-C', str(openpcdet_dir), 'log', '-1', '--format=%H %cs'], capture_output=True,
                             text=True, timeout=30)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except OSError:
        pass
    marker = Path(openpcdet_dir) / '.commit'
    return marker.read_text().strip() if marker.is_file() else 'unknown'


def model_block(cfg_file: str, openpcdet_dir: Path) -> List[str]:
    """The '=====' block of one cfg (cfg_file relative to tools/, e.g. cfgs/kitti_models/voxel_rcnn_car.yaml)."""
    detectors = compare.install_openpcdet(openpcdet_dir)
    cfg = compare.load_cfg(cfg_file.replace('cfgs/', '', 1), openpcdet_dir)
    dataset = compare.dataset_stub(cfg)
    model = detectors[cfg.MODEL.NAME](model_cfg=copy.deepcopy(cfg.MODEL), num_class=len(cfg.CLASS_NAMES),
                                      dataset=dataset)
    state = model.state_dict()
    nparams = sum(p.numel() for p in model.parameters())
    lines = [f'===== {cfg_file} grid {dataset.grid_size} nkeys {len(state)} nparams {nparams}',
             f'module_list: {[type(m).__name__ for m in model.module_list]}']
    lines += [f'{key} {tuple(value.shape)} {str(value.dtype).replace("torch.", "")}' for key, value in state.items()]
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--openpcdet', type=Path, default=os.environ.get('OPENPCDET_ROOT'),
                        help='OpenPCDet checkout (folder holding pcdet/ and tools/cfgs/); default $OPENPCDET_ROOT')
    parser.add_argument('--cfg_file', nargs='+', default=['cfgs/' + c for c in compare.CFG_FILES],
                        help='cfg files relative to tools/ (default: the three two-stage cfgs)')
    parser.add_argument('--commit', default=None, help='commit to name in the header (default: from the checkout)')
    parser.add_argument('--out', type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()
    if args.openpcdet is None:
        parser.error('--openpcdet (or OPENPCDET_ROOT) is required')
    import spconv
    import spconv.pytorch  # noqa: F401  (before the snapshots: its extension cannot be imported twice)
    header = ['# OpenPCDet state_dict key/shape dumps',
              f'# Source: open-mmlab/OpenPCDet @ {args.commit or openpcdet_commit(args.openpcdet)}.',
              f'# Produced by benchmarks/dump_openpcdet_state_dict_keys.py: each detector instantiated on CPU by '
              f'OpenPCDet\'s own code (compiled ops replaced by pcdet_trail\'s, real spconv {spconv.__version__} CPU '
              f'build, torch {torch.__version__}) and model.state_dict() printed in order.',
              "# Line format: <key> <shape> <dtype>. '=====' lines start a model; 'grid' = dataset grid_size [X,Y,Z]; "
              "nkeys includes global_step and BN num_batches_tracked.",
              '# Spconv weights are in spconv>=2.2 layout [out, kD, kH, kW, in].', '']
    body: List[str] = []
    for cfg_file in args.cfg_file:
        saved = compare.snapshot()
        try:
            body += model_block(cfg_file, args.openpcdet.resolve())
        finally:
            compare.uninstall_openpcdet(saved)
    args.out.write_text('\n'.join(header + body) + '\n')
    print(f'wrote {args.out}: {sum(line.startswith("=====") for line in body)} models')
    return 0


if __name__ == '__main__':
    sys.exit(main())
