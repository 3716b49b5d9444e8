"""`python -m pcdet_trail.openpcdet <OpenPCDet>/tools/<script>.py [its arguments]`

Runs one of OpenPCDet's own `tools/` scripts (train.py, test.py, ...) with TraIL-Det registered first
(`pcdet_trail.openpcdet.register`), as `python <script>.py [args]` would from its `tools/` folder: sys.argv is
the script and its arguments, `tools/` is first on sys.path (its `_init_path`, `test`, `train_utils`, `eval_utils`
import as there). Two adjustments, both only for what OpenPCDet cannot know:

* cfg files: `--cfg_file cfgs/trail_models/...` (and their `_BASE_CONFIG_`) are looked up in the current folder
  first (OpenPCDet's own cfgs when run from its tools/), then in this project (`pcdet_trail.config`);
* the evaluation at the end of `train.py` is skipped for a model without predictions (`TrailPretrain`).
"""
from __future__ import annotations

import argparse
import importlib.util
import runpy
import sys
from pathlib import Path
from typing import List, Optional

from easydict import EasyDict

USAGE = "python -m pcdet_trail.openpcdet <OpenPCDet>/tools/train.py --cfg_file cfgs/trail_models/<cfg>.yaml [args]"


def _without_base_keys(config: dict) -> dict:
    """The merged cfg without its `_BASE_CONFIG_` entries (already merged; OpenPCDet would open them again)."""
    return {k: (_without_base_keys(v) if isinstance(v, dict) else v) for k, v in config.items()
            if k != "_BASE_CONFIG_"}


def _patch_cfg_loader(config_module) -> None:
    """OpenPCDet's `cfg_from_yaml_file(cfg_file, config)`, resolving paths as `pcdet_trail.config` does."""
    from pcdet_trail.config import cfg_from_yaml_file as project_loader
    if getattr(config_module.cfg_from_yaml_file, "pcdet_trail_plugin", False):
        return

    def cfg_from_yaml_file(cfg_file, config):
        merged = project_loader(cfg_file, EasyDict())  # _BASE_CONFIG_ already merged
        config_module.merge_new_config(config=config, new_config=EasyDict(_without_base_keys(merged)))
        return config

    cfg_from_yaml_file.pcdet_trail_plugin = True
    config_module.cfg_from_yaml_file = cfg_from_yaml_file


def _patch_after_training_eval(tools_dir: Path) -> None:
    """tools/test.py's `repeat_eval_ckpt`, skipped for a model that has no predictions."""
    test_py = tools_dir / "test.py"
    if not test_py.is_file():
        return
    spec = importlib.util.spec_from_file_location("test", test_py)
    module = importlib.util.module_from_spec(spec)
    sys.modules["test"] = module  # tools/test.py, not the standard library's test package
    spec.loader.exec_module(module)
    original = module.repeat_eval_ckpt

    def repeat_eval_ckpt(model, *args, **kwargs):
        inner = getattr(model, "module", model)
        if not getattr(inner, "has_predictions", True):
            logger = args[3] if len(args) > 3 else kwargs.get("logger")
            if logger is not None:
                logger.info(f"{type(inner).__name__} has no predictions: evaluation after training skipped")
            return None
        return original(model, *args, **kwargs)

    module.repeat_eval_ckpt = repeat_eval_ckpt


def run(script: Path, script_args: List[str]) -> None:
    """Register TraIL-Det into the importable `pcdet`, then run `script` as `__main__` with `script_args`."""
    from pcdet_trail.openpcdet import _import, register

    tools_dir = script.parent
    if str(tools_dir) not in sys.path:
        sys.path.insert(0, str(tools_dir))
    _patch_cfg_loader(_import("pcdet.config"))
    register()
    _patch_after_training_eval(tools_dir)
    sys.argv = [str(script)] + list(script_args)
    runpy.run_path(str(script), run_name="__main__")


def main(argv: Optional[List[str]] = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m pcdet_trail.openpcdet", usage=USAGE,
                                     description="run an OpenPCDet tools/ script with TraIL-Det registered")
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        raise SystemExit(0 if argv else 2)
    script = Path(argv[0]).resolve()
    if script.suffix != ".py" or not script.is_file():
        parser.error(f"{argv[0]}: expected an OpenPCDet tools/ script (e.g. <OpenPCDet>/tools/train.py), "
                     f"no such .py file")
    try:
        run(script, argv[1:])
    except ImportError as err:
        if "plugin mode needs OpenPCDet" in str(err):
            parser.error(str(err).splitlines()[0])
        raise


if __name__ == "__main__":
    main()
