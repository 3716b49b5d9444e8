"""CLI glue: the one-line error guard, plugins, devices, batch split, output tree, slurm env."""
import argparse
from pathlib import Path

import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import ConfigError
from pcdet_trail.engine import cli
from pcdet_trail.engine import dist as dist_utils
from pcdet_trail.engine.dist_launch import random_free_port
from pcdet_trail.engine.experiment import experiment_dir, per_process_batch_size, select_device
from pcdet_trail.engine.train_utils import NonFiniteLossError
from pcdet_trail.utils.checkpoint import CheckpointError
from pcdet_trail.utils.errors import MissingFileError, UnknownNameError, UsageError


@pytest.mark.parametrize("error, expected", [
    (ConfigError("config file not found: x.yaml"), "prog: error: config file not found: x.yaml"),
    (CheckpointError("checkpoint a.pth is empty (0 bytes)"), "prog: error: checkpoint a.pth is empty (0 bytes)"),
    (MissingFileError("--ckpt b.pth: no such file"), "prog: error: --ckpt b.pth: no such file"),
    (NonFiniteLossError("non-finite loss (nan) at iteration 7\nmore"),
     "prog: error: non-finite loss (nan) at iteration 7"),
    (UnknownNameError("unknown MODEL.NAME 'X'; known: SECONDNet"),
     "prog: error: unknown MODEL.NAME 'X'; known: SECONDNet"),
    (UsageError("--cfg_file is required"), "prog: error: --cfg_file is required"),
])
def test_guard_prints_one_line_and_returns_1(error, expected, capsys, monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)

    def fail():
        raise error

    assert cli.run_guarded(fail, "prog") == 1
    assert capsys.readouterr().err.strip() == expected


def test_guard_keeps_bugs_and_debug_mode_tracebacks(monkeypatch):
    def bug():
        raise ZeroDivisionError("bug")

    with pytest.raises(ZeroDivisionError):
        cli.run_guarded(bug, "prog")
    for builtin_error in (ValueError("shape bug inside an op"), KeyError("voxel_features"), FileNotFoundError("x")):
        def raise_builtin(err=builtin_error):
            raise err

        with pytest.raises(type(builtin_error)):  # not a user error: the traceback is kept
            cli.run_guarded(raise_builtin, "prog")
    monkeypatch.setenv(cli.DEBUG_ENV, "1")

    def user_error():
        raise UsageError("x")

    with pytest.raises(UsageError):
        cli.run_guarded(user_error, "prog")
    assert cli.run_guarded(lambda: None, "prog") == 0


def test_plugins_are_imported_or_named(monkeypatch):
    monkeypatch.setenv(cli.PLUGINS_ENV, "json, pcdet_trail.engine.tb_logger")
    assert cli.import_plugins() == ["json", "pcdet_trail.engine.tb_logger"]
    monkeypatch.setenv(cli.PLUGINS_ENV, "no_such_plugin_module")
    with pytest.raises(ValueError, match="no_such_plugin_module"):
        cli.import_plugins()


def test_parse_config_resets_the_global_cfg(tmp_path):
    args, cfg = cli.parse_config(cli.test_parser(), ["--cfg_file", "cfgs/kitti_models/second.yaml"])
    cfg.LEFTOVER = 1
    _, cfg = cli.parse_config(cli.test_parser(), ["--cfg_file", "cfgs/kitti_models/second.yaml",
                                                  "--set", "OPTIMIZATION.NUM_EPOCHS", "3"])
    assert "LEFTOVER" not in cfg and cfg.OPTIMIZATION.NUM_EPOCHS == 3 and cfg.ROOT_DIR is not None
    with pytest.raises(ValueError, match="--cfg_file is required"):
        cli.load_cfg(None, None)


def test_batch_split_and_device_choice():
    cfg = EasyDict(OPTIMIZATION=EasyDict(BATCH_SIZE_PER_GPU=4))
    assert per_process_batch_size(None, cfg, 2) == 4
    assert per_process_batch_size(8, cfg, 2) == 4
    with pytest.raises(ValueError, match="multiple of the number of processes"):
        per_process_batch_size(3, cfg, 2)
    assert select_device("cpu", 0) == torch.device("cpu")
    with pytest.raises(ValueError, match="--device 'gpu0'"):
        select_device("gpu0", 0)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            select_device("cuda", 0)
        assert select_device(None, 3) == torch.device("cpu")


def test_output_tree_is_openpcdet_unless_overridden(tmp_path):
    cfg = EasyDict(ROOT_DIR=Path("/repo"), EXP_GROUP_PATH="kitti_models", TAG="second")
    args = argparse.Namespace(extra_tag="default", output_dir=None)
    assert experiment_dir(cfg, args) == Path("/repo/output/kitti_models/second/default")
    args.output_dir = str(tmp_path / "x")
    assert experiment_dir(cfg, args) == tmp_path / "x"


def test_slurm_env_joins_a_one_process_group(monkeypatch):
    monkeypatch.setenv("SLURM_PROCID", "0")
    monkeypatch.setenv("SLURM_NTASKS", "1")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.delenv("MASTER_PORT", raising=False)
    try:
        assert dist_utils.init_dist_slurm(random_free_port(), backend="gloo") == (1, 0)
        assert dist_utils.all_gather_object("x") == ["x"]
        assert dist_utils.average_reduce_values([2.0, 4.0]) == [2.0, 4.0]
    finally:
        dist_utils.destroy_dist()
    for key in ("MASTER_PORT", "RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    monkeypatch.delenv("SLURM_NTASKS")
    with pytest.raises(ValueError, match="SLURM_NTASKS"):
        dist_utils.init_dist_slurm(18888)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_device_is_chosen_by_local_rank():
    assert select_device(None, 0).type == "cuda"
    assert dist_utils.default_backend() == "nccl"
