"""scripts/demo.py on point files: predictions and bird's-eye-view PNGs (tiny plugin detector)."""
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
import engine_tiny_plugin  # noqa: E402
from engine_subprocess import run_inprocess  # noqa: E402

from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402
from pcdet_trail.engine.demo import DemoDataset  # noqa: E402
from pcdet_trail.models import build_network  # noqa: E402
from pcdet_trail.utils.checkpoint import checkpoint_state, save_checkpoint  # noqa: E402
from easydict import EasyDict  # noqa: E402


def _inputs(tmp_path):
    cfg_file = engine_tiny_plugin.write_tiny_cfg(tmp_path)
    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    frames = tmp_path / "points"
    frames.mkdir()
    for i in range(2):
        points, _, _ = engine_tiny_plugin._frame(i, cfg.DATA_CONFIG.POINT_CLOUD_RANGE)
        points.tofile(frames / f"{i:06d}.bin")
    np.save(frames / "extra.npy", points)
    dataset = DemoDataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, root_path=frames, ext=".bin")
    torch.manual_seed(0)
    ckpt = save_checkpoint(checkpoint_state(build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)),
                           tmp_path / "model")
    return cfg_file, frames, ckpt


def test_demo_writes_one_png_per_frame(tmp_path, capsys):
    cfg_file, frames, ckpt = _inputs(tmp_path)
    out = tmp_path / "vis"
    assert run_inprocess("demo.py", "--cfg_file", cfg_file, "--data_path", frames, "--ckpt", ckpt,
                         "--out_dir", out, "--score_thresh", "0.0") == 0
    assert sorted(p.name for p in out.glob("*.png")) == ["demo_000000.png", "demo_000001.png"]
    assert run_inprocess("demo.py", "--cfg_file", cfg_file, "--data_path", frames / "extra.npy", "--ext", ".npy",
                         "--ckpt", ckpt, "--out_dir", out) == 0
    assert (out / "demo_extra.png").is_file()


def test_demo_errors_are_one_line(tmp_path, capsys):
    cfg_file, frames, ckpt = _inputs(tmp_path)
    capsys.readouterr()
    assert run_inprocess("demo.py", "--cfg_file", cfg_file, "--data_path", tmp_path / "none", "--ckpt", ckpt) == 1
    assert "demo.py: error: --data_path" in capsys.readouterr().err
    assert run_inprocess("demo.py", "--cfg_file", cfg_file, "--data_path", frames, "--ckpt", ckpt, "--ext", ".pcd") == 1
    assert "--ext .pcd" in capsys.readouterr().err
    assert run_inprocess("demo.py", "--cfg_file", cfg_file, "--data_path", frames) == 1
    assert "needs --ckpt" in capsys.readouterr().err
    (frames / "bad.bin").write_bytes(b"\x00" * 6)
    assert run_inprocess("demo.py", "--cfg_file", cfg_file, "--data_path", frames / "bad.bin", "--ckpt", ckpt) == 1
    assert "not a multiple of 4" in capsys.readouterr().err
