"""Command lines of scripts/train.py, scripts/test.py and scripts/demo.py (OpenPCDet's arguments and defaults)
and the top-level guard that turns the project's errors into one line and exit status 1.

Extras beyond OpenPCDet (all optional): `--output_dir` (experiment folder instead of
`<ROOT_DIR>/output/<EXP_GROUP_PATH>/<TAG>/<extra_tag>`), `--device`, `--allow_numpy_scalars`
(`--ckpt` files written by OpenPCDet itself), test.py's `--use_amp` (bf16 / fp16 evaluation, see
pcdet_trail/engine/amp.py) and `--fuse` (Conv+BN folded), demo.py's `--no_fuse`, and the env variable
PCDET_TRAIL_PLUGINS (comma-separated modules imported first, e.g. to register a custom detector).
PCDET_TRAIL_DEBUG=1 shows the full traceback instead of the one-line error.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Callable, List, Optional, Sequence, Tuple

from easydict import EasyDict

from pcdet_trail.config import cfg, cfg_from_list, cfg_from_yaml_file, set_runtime_keys
from pcdet_trail.engine import dist as dist_utils
from pcdet_trail.utils.errors import PcdetTrailError, UsageError

PLUGINS_ENV = "PCDET_TRAIL_PLUGINS"
AMP_HELP = ("mixed precision (also cfg OPTIMIZATION.USE_AMP): float16 + GradScaler on CUDA, bfloat16 on CPUs with "
            "AMX / AVX512-BF16 (else float32; env PCDET_TRAIL_FORCE_BF16=1 forces bf16)")
DEBUG_ENV = "PCDET_TRAIL_DEBUG"


def _add_common(parser: argparse.ArgumentParser) -> None:
    """Arguments shared by train.py and test.py, as OpenPCDet declares them."""
    parser.add_argument("--cfg_file", type=str, default=None, help="specify the config for training")
    parser.add_argument("--batch_size", type=int, default=None, required=False,
                        help="total batch size (divided by the number of processes); default BATCH_SIZE_PER_GPU")
    parser.add_argument("--workers", type=int, default=4, help="number of workers for dataloader")
    parser.add_argument("--extra_tag", type=str, default="default", help="extra tag for this experiment")
    parser.add_argument("--ckpt", type=str, default=None, help="checkpoint to start from")
    parser.add_argument("--pretrained_model", type=str, default=None, help="pretrained_model")
    parser.add_argument("--launcher", choices=["none", "pytorch", "slurm"], default="none")
    parser.add_argument("--tcp_port", type=int, default=18888, help="tcp port for distributed training")
    parser.add_argument("--local_rank", "--local-rank", type=int, default=None,
                        help="local rank for distributed training (default: env LOCAL_RANK)")
    parser.add_argument("--output_dir", type=str, default=None,
                        help="experiment folder (default <ROOT_DIR>/output/<EXP_GROUP_PATH>/<TAG>/<extra_tag>)")
    parser.add_argument("--device", type=str, default=None, help="cpu or cuda (default: cuda when available)")
    parser.add_argument("--allow_numpy_scalars", action="store_true", default=False,
                        help="accept trusted OpenPCDet checkpoints whose optimizer state holds numpy scalars")


def train_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description="train a detector (OpenPCDet's tools/train.py)")
    _add_common(parser)
    parser.add_argument("--epochs", type=int, default=None, required=False, help="number of epochs to train for")
    parser.add_argument("--sync_bn", action="store_true", default=False, help="whether to use sync bn")
    parser.add_argument("--fix_random_seed", action="store_true", default=False, help="")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed python, numpy and torch with SEED (+ rank) before the model is built (a "
                             "pcdet_trail extension: --fix_random_seed's 666 for a seed of your choice; the "
                             "label-efficiency driver's per-seed runs are `--seed N`)")
    parser.add_argument("--ckpt_save_interval", type=int, default=1, help="number of training epochs")
    parser.add_argument("--max_ckpt_save_num", type=int, default=30, help="max number of saved checkpoint")
    parser.add_argument("--merge_all_iters_to_one_epoch", action="store_true", default=False, help="")
    parser.add_argument("--max_waiting_mins", type=int, default=0, help="max waiting minutes")
    parser.add_argument("--start_epoch", type=int, default=0, help="")
    parser.add_argument("--num_epochs_to_eval", type=int, default=0, help="number of checkpoints to be evaluated")
    parser.add_argument("--save_to_file", action="store_true", default=False, help="")
    parser.add_argument("--use_tqdm_to_record", action="store_true", default=False,
                        help="if True, the intermediate losses will not be logged to file, only tqdm will be used")
    parser.add_argument("--logger_iter_interval", type=int, default=50, help="")
    parser.add_argument("--ckpt_save_time_interval", type=int, default=300, help="in terms of seconds")
    parser.add_argument("--wo_gpu_stat", action="store_true", help="")
    parser.add_argument("--use_amp", action="store_true", help=AMP_HELP)
    parser.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER,
                        help="set extra config keys if needed")
    return parser


def test_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description="evaluate checkpoints (OpenPCDet's tools/test.py)")
    _add_common(parser)
    parser.add_argument("--max_waiting_mins", type=int, default=30, help="max waiting minutes")
    parser.add_argument("--start_epoch", type=int, default=0, help="")
    parser.add_argument("--eval_tag", type=str, default="default", help="eval tag for this experiment")
    parser.add_argument("--eval_all", action="store_true", default=False, help="whether to evaluate all checkpoints")
    parser.add_argument("--ckpt_dir", type=str, default=None, help="specify a ckpt directory to be evaluated if needed")
    parser.add_argument("--save_to_file", action="store_true", default=False, help="")
    parser.add_argument("--infer_time", action="store_true", default=False, help="calculate inference latency")
    parser.add_argument("--use_amp", action="store_true", help=AMP_HELP)
    parser.add_argument("--fuse", action="store_true", default=False,
                        help="fold each Conv/Linear + BatchNorm pair for inference (model.fuse_for_inference())")
    parser.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER,
                        help="set extra config keys if needed")
    return parser


def demo_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description="run a detector on point-cloud files (OpenPCDet's tools/demo.py)")
    parser.add_argument("--cfg_file", type=str, default="cfgs/kitti_models/second.yaml",
                        help="specify the config for demo")
    parser.add_argument("--data_path", type=str, default="demo_data",
                        help="specify the point cloud data file or directory")
    parser.add_argument("--ckpt", type=str, default=None, help="specify the pretrained model")
    parser.add_argument("--ext", type=str, default=".bin", help="specify the extension of your point cloud data file")
    parser.add_argument("--out_dir", type=str, default="demo_output", help="where the bird's-eye-view PNGs go")
    parser.add_argument("--score_thresh", type=float, default=0.3, help="boxes drawn above this score")
    parser.add_argument("--device", type=str, default=None, help="cpu or cuda (default: cuda when available)")
    parser.add_argument("--allow_numpy_scalars", action="store_true", default=False,
                        help="accept trusted OpenPCDet checkpoints whose optimizer state holds numpy scalars")
    parser.add_argument("--no_fuse", dest="fuse", action="store_false", default=True,
                        help="keep Conv + BatchNorm unfolded (by default demo.py runs model.fuse_for_inference())")
    return parser


def import_plugins() -> List[str]:
    """Import the modules named in PCDET_TRAIL_PLUGINS (registering custom classes)."""
    names = [n.strip() for n in os.environ.get(PLUGINS_ENV, "").split(",") if n.strip()]
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as err:
            raise UsageError(f"{PLUGINS_ENV}: cannot import plugin module '{name}' ({err})") from None
    return names


def load_cfg(cfg_file: Optional[str], set_cfgs: Optional[Sequence[str]], config: EasyDict = cfg) -> EasyDict:
    """`cfg_from_yaml_file` + TAG/EXP_GROUP_PATH + `--set`, as OpenPCDet's parse_config."""
    if not cfg_file:
        raise UsageError("--cfg_file is required (e.g. --cfg_file cfgs/kitti_models/second.yaml)")
    cfg_from_yaml_file(cfg_file, config)
    set_runtime_keys(cfg_file, config)
    if set_cfgs:
        cfg_from_list(list(set_cfgs), config)
    return config


def reset_global_cfg() -> EasyDict:
    """Empty the global cfg but ROOT_DIR / LOCAL_RANK, so a second run in one process starts clean."""
    for key in [k for k in cfg if k not in ("ROOT_DIR", "LOCAL_RANK")]:
        del cfg[key]
    cfg.LOCAL_RANK = 0
    return cfg


def parse_config(parser: argparse.ArgumentParser,
                 argv: Optional[Sequence[str]] = None) -> Tuple[argparse.Namespace, EasyDict]:
    """Parse argv, import plugins, load the cfg into the (reset) global `cfg`; returns (args, cfg)."""
    args = parser.parse_args(argv)
    import_plugins()
    reset_global_cfg()
    load_cfg(args.cfg_file, getattr(args, "set_cfgs", None))
    if hasattr(args, "use_amp"):
        args.use_amp = bool(args.use_amp or cfg.get("OPTIMIZATION", {}).get("USE_AMP", False))
    return args, cfg


def run_guarded(main: Callable[[], object], prog: str) -> int:
    """Call `main()`; a user error (`PcdetTrailError`) becomes `<prog>: error: <one line>` and exit status 1.

    Every other exception (a bug, a bare `ValueError` from inside an op) keeps its traceback.
    PCDET_TRAIL_DEBUG=1 re-raises user errors too.
    """
    try:
        main()
        dist_utils.barrier()  # no rank tears the process group down while another still talks to it
    except PcdetTrailError as err:
        if os.environ.get(DEBUG_ENV, "") not in ("", "0"):
            raise
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"{prog}: error: {message}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr, flush=True)
        return 130
    finally:
        dist_utils.destroy_dist()
    return 0
