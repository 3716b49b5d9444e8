"""scripts/train.py and scripts/test.py end to end on the tiny plugin: arguments, output tree, --eval_all,
running from scripts/, and one-line errors for user mistakes."""
import argparse
import os
import subprocess
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))
import engine_tiny_plugin  # noqa: E402
from engine_subprocess import REPO, error_lines, plugin_env, run_inprocess, run_script  # noqa: E402

from pcdet_trail.engine import cli  # noqa: E402
from pcdet_trail.engine.tb_logger import read_scalars  # noqa: E402
from pcdet_trail.utils.checkpoint import load_checkpoint  # noqa: E402

TRAIN_DEFAULTS = {  # OpenPCDet's tools/train.py parse_config
    "cfg_file": None, "batch_size": None, "epochs": None, "workers": 4, "extra_tag": "default", "ckpt": None,
    "pretrained_model": None, "launcher": "none", "tcp_port": 18888, "sync_bn": False, "fix_random_seed": False,
    "ckpt_save_interval": 1, "local_rank": None, "max_ckpt_save_num": 30, "merge_all_iters_to_one_epoch": False,
    "set_cfgs": None, "max_waiting_mins": 0, "start_epoch": 0, "num_epochs_to_eval": 0, "save_to_file": False,
    "use_tqdm_to_record": False, "logger_iter_interval": 50, "ckpt_save_time_interval": 300, "wo_gpu_stat": False,
    "use_amp": False,
}
TEST_DEFAULTS = {  # OpenPCDet's tools/test.py parse_config
    "cfg_file": None, "batch_size": None, "workers": 4, "extra_tag": "default", "ckpt": None,
    "pretrained_model": None, "launcher": "none", "tcp_port": 18888, "local_rank": None, "set_cfgs": None,
    "max_waiting_mins": 30, "start_epoch": 0, "eval_tag": "default", "eval_all": False, "ckpt_dir": None,
    "save_to_file": False, "infer_time": False,
}


@pytest.mark.parametrize("parser, defaults", [(cli.train_parser(), TRAIN_DEFAULTS), (cli.test_parser(), TEST_DEFAULTS)])
def test_arguments_and_defaults_match_openpcdet(parser: argparse.ArgumentParser, defaults):
    parsed = vars(parser.parse_args([]))
    for key, value in defaults.items():
        assert parsed[key] == value, key
    args = parser.parse_args(["--cfg_file", "x.yaml", "--local-rank=3", "--set", "A.B", "1", "C", "d"])
    assert args.local_rank == 3 and args.set_cfgs == ["A.B", "1", "C", "d"]
    with pytest.raises(SystemExit):
        parser.parse_args(["--launcher", "mpi"])


def test_cfgs_paths_resolve_from_scripts_dir(monkeypatch):
    monkeypatch.chdir(REPO / "scripts")
    config = cli.load_cfg("cfgs/kitti_models/second.yaml", ["OPTIMIZATION.LR", "0.001"], cli.reset_global_cfg())
    assert (config.TAG, config.EXP_GROUP_PATH, config.OPTIMIZATION.LR) == ("second", "kitti_models", 0.001)
    assert config.DATA_CONFIG.DATASET == "KittiDataset"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One 2-epoch training run (module-scoped: the other tests read its outputs)."""
    root = tmp_path_factory.mktemp("train")
    cfg_file = engine_tiny_plugin.write_tiny_cfg(root, epochs=2)
    out = root / "out"
    proc = run_script("train.py", "--cfg_file", cfg_file, "--output_dir", out, "--workers", 0,
                      "--max_ckpt_save_num", 5, "--fix_random_seed")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root, cfg_file, out, proc


def test_train_writes_openpcdet_output_tree(trained):
    _, cfg_file, out, proc = trained
    assert sorted(p.name for p in (out / "ckpt").iterdir()) == ["checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"]
    assert len(list(out.glob("log_train_*.txt"))) == 1 and (out / cfg_file.name).is_file()
    assert "train/loss" in read_scalars(out / "tensorboard")
    eval_dir = out / "eval" / "eval_with_train"
    assert (eval_dir / "epoch_2" / "val" / "result.pkl").is_file()
    assert (eval_dir / "eval_list_val.txt").read_text().split() == ["2"]  # only the last epoch by default
    log = next(out.glob("log_train_*.txt")).read_text()
    assert "Start training tiny_models/tiny(default)" in log and "centre recall@1m" in log
    assert "epoch: 1/2, acc_iter=4" in log and "it/s" in log and "ETA(all)" in log and "loss_cls=" in log
    assert "train:" in proc.stderr and "epochs:" in proc.stderr  # tqdm bars


def test_rerun_resumes_and_does_not_train_again(trained):
    _, cfg_file, out, _ = trained
    proc = run_script("train.py", "--cfg_file", cfg_file, "--output_dir", out, "--workers", 0,
                      "--num_epochs_to_eval", 2, cwd=REPO / "scripts")
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = sorted(out.glob("log_train_*.txt"))[-1].read_text()
    assert "auto-resume: continuing from" in log and "checkpoint_epoch_2.pth (epoch 2, iteration 4)" in log
    assert load_checkpoint(out / "ckpt" / "checkpoint_epoch_2.pth")["it"] == 4
    assert sorted((out / "eval" / "eval_with_train" / "eval_list_val.txt").read_text().split()) == ["1", "2"]


def test_test_py_single_ckpt_and_eval_all_from_scripts_dir(trained):
    _, cfg_file, out, _ = trained
    single = run_script("test.py", "--cfg_file", cfg_file, "--output_dir", out, "--workers", 0,
                        "--ckpt", out / "ckpt" / "checkpoint_epoch_1.pth", "--infer_time", cwd=REPO / "scripts")
    assert single.returncode == 0, single.stderr[-3000:]
    result_dir = out / "eval" / "epoch_1" / "val" / "default"
    assert (result_dir / "result.pkl").is_file() and list(result_dir.glob("log_eval_*.txt"))
    assert "Inference time per batch" in next(result_dir.glob("log_eval_*.txt")).read_text()
    every = run_script("test.py", "--cfg_file", cfg_file, "--output_dir", out, "--workers", 0, "--eval_all",
                       "--max_waiting_mins", 0, cwd=REPO / "scripts")
    assert every.returncode == 0, every.stderr[-3000:]
    eval_all = out / "eval" / "eval_all_default" / "default"
    assert sorted((eval_all / "eval_list_val.txt").read_text().split()) == ["1", "2"]
    assert (eval_all / "epoch_2" / "val" / "result.pkl").is_file()


def _assert_one_line_error(proc, prog, *fragments):
    assert proc.returncode == 1, proc.stderr[-2000:]
    _assert_one_error_line(proc.stderr, prog, *fragments)


def _assert_one_error_line(stderr, prog, *fragments):
    assert "Traceback" not in stderr
    lines = error_lines(stderr)
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def _inprocess_error(capsys, script, *args):
    capsys.readouterr()
    assert run_inprocess(script, *args) == 1
    return capsys.readouterr().err


def test_missing_pretrained_model_is_one_line(trained, tmp_path):
    _, cfg_file, _, _ = trained
    proc = run_script("train.py", "--cfg_file", cfg_file, "--output_dir", tmp_path / "o", "--workers", 0,
                      "--pretrained_model", tmp_path / "nope.pth")
    _assert_one_line_error(proc, "train.py", "--pretrained_model", "nope.pth", "no such file")


def test_checkpoint_of_another_cfg_is_one_line(trained, tmp_path, capsys):
    root, _, out, _ = trained
    other = engine_tiny_plugin.write_tiny_cfg(tmp_path, name="one_class.yaml", overrides={"CLASS_NAMES": ["Car"]})
    ckpt = out / "ckpt" / "checkpoint_epoch_2.pth"
    proc = run_script("test.py", "--cfg_file", other, "--output_dir", tmp_path / "o", "--workers", 0, "--ckpt", ckpt)
    _assert_one_line_error(proc, "test.py", "does not match the model of the cfg", "cls_head.weight")
    err = _inprocess_error(capsys, "train.py", "--cfg_file", other, "--output_dir", tmp_path / "o2", "--workers", 0,
                           "--ckpt", ckpt)
    _assert_one_error_line(err, "train.py", "--ckpt", "does not match")


def test_unusable_pretrained_model_and_bad_cfg_are_one_line(trained, tmp_path, capsys):
    _, cfg_file, _, _ = trained
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    err = _inprocess_error(capsys, "train.py", "--cfg_file", cfg_file, "--output_dir", tmp_path / "o", "--workers", 0,
                           "--pretrained_model", junk)
    _assert_one_error_line(err, "train.py", "checkpoint", "junk.pth")
    err = _inprocess_error(capsys, "train.py", "--cfg_file", tmp_path / "missing.yaml")
    _assert_one_error_line(err, "train.py", "missing.yaml")
    err = _inprocess_error(capsys, "train.py", "--cfg_file", cfg_file, "--set", "OPTIMIZATION.NOPE", "1")
    _assert_one_error_line(err, "train.py", "OPTIMIZATION.NOPE")
    err = _inprocess_error(capsys, "test.py", "--cfg_file", cfg_file, "--output_dir", tmp_path / "o")
    _assert_one_error_line(err, "test.py", "--ckpt")
    err = _inprocess_error(capsys, "train.py", "--cfg_file", cfg_file, "--output_dir", tmp_path / "o",
                           "--batch_size", 0)
    _assert_one_error_line(err, "train.py", "--batch_size 0")


def test_nan_loss_stops_the_script_with_the_iteration(tmp_path, capsys):
    cfg_file = engine_tiny_plugin.write_tiny_cfg(tmp_path, epochs=2, overrides={"MODEL.NAN_AT_STEP": 3})
    err = _inprocess_error(capsys, "train.py", "--cfg_file", cfg_file, "--output_dir", tmp_path / "o", "--workers", 0)
    _assert_one_error_line(err, "train.py", "non-finite loss", "at iteration 3 (epoch 1, batch 1)")


def _weights_after_one_epoch(root, name: str, *launch) -> dict:
    """Train the tiny cfg one epoch with `launch` (a script and its seeding arguments); its checkpoint's weights."""
    cfg_file = engine_tiny_plugin.write_tiny_cfg(root, name=f"{name}.yaml", epochs=1)
    out = root / name
    script, *seeding = launch
    cmd = [sys.executable, str(REPO / script), *seeding, "--cfg_file", str(cfg_file), "--output_dir", str(out),
           "--workers", "0", "--max_ckpt_save_num", "1"]
    proc = subprocess.run(cmd, cwd=REPO, env=plugin_env(), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return load_checkpoint(out / "ckpt" / "checkpoint_epoch_1.pth")["model_state"]


def test_seed_flag_reproduces_the_label_efficiency_drivers_seeded_runs(tmp_path):
    """`train.py --seed N` (what the quickstart runs) is the benchmark driver's `--seeded_train N -- ...`: the
    same weights after training, so the quickstart's fine-tunings are the benchmark's runs of that seed."""
    flag = _weights_after_one_epoch(tmp_path, "flag", "scripts/train.py", "--seed", "3")
    driver = _weights_after_one_epoch(tmp_path, "driver", "benchmarks/label_efficiency.py", "--seeded_train", "3",
                                      "--")
    other = _weights_after_one_epoch(tmp_path, "other", "scripts/train.py", "--seed", "4")
    assert flag.keys() == driver.keys()
    assert all(torch.equal(flag[k], driver[k]) for k in flag)
    assert any(not torch.equal(flag[k], other[k]) for k in flag if flag[k].is_floating_point())
