"""scripts/train.py pre-trains TrailPretrain on a KITTI folder with no label_2/ and no info files, and ends
without the after-training evaluation; the checkpoint then loads into SECOND through the same script's
--pretrained_model path (Detector3DTemplate.load_params_from_file)."""
import logging
import os
import shutil
import subprocess
import sys

import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.datasets import build_dataloader
from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.datasets.synthetic import kitti_writer, sensor
from pcdet_trail.models import build_network

TINY = ROOT_DIR / "cfgs" / "trail_models" / "second_tiny_kitti.yaml"


def test_train_script_pretrains_on_an_unlabeled_folder_without_evaluation(tmp_path, caplog):
    root = tmp_path / "kitti"
    kitti_writer.write_dataset(root, 2, 0, seed=0, lidar=sensor.hdl64e(1024), log=lambda *_: None)
    shutil.rmtree(root / "training" / "label_2")
    out = tmp_path / "run"
    cmd = [sys.executable, str(ROOT_DIR / "scripts" / "train.py"), "--cfg_file", str(TINY), "--epochs", "1",
           "--batch_size", "1", "--workers", "0", "--output_dir", str(out), "--set", "DATA_CONFIG.DATA_PATH",
           str(root)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=str(tmp_path),
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    assert ckpt.exists()
    log = "".join(p.read_text() for p in out.glob("log_train_*.txt"))
    assert "End training" in log and "Start evaluation" not in log
    assert not (out / "eval").exists()

    # fine-tuning SECOND (second_tiny) takes the backbone keys
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml", EasyDict())
    cfg.DATA_CONFIG.DATA_PATH, cfg.DATA_CONFIG.UNLABELED = str(root), True
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                     training=False, logger=logging.getLogger("tests.trail"))
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    with caplog.at_level(logging.INFO, logger="tests.trail"):
        model.load_params_from_file(ckpt, logger=logging.getLogger("tests.trail"), to_cpu=True)
    state = torch.load(ckpt, weights_only=True)["model_state"]
    backbone = [k for k in model.state_dict() if not k.startswith("dense_head.")]
    for key in backbone:
        torch.testing.assert_close(model.state_dict()[key], state[key], msg=key)
    assert f"loaded {len(backbone)}/{len(model.state_dict())}" in caplog.text


def test_dist_train_script_pretrains_on_two_cpu_processes(tmp_path):
    """`bash scripts/dist_train.sh 2 --cfg_file cfgs/trail_models/...` as for any model (Gloo on CPU)."""
    root = tmp_path / "kitti"
    kitti_writer.write_dataset(root, 2, 0, seed=1, lidar=sensor.hdl64e(1024), log=lambda *_: None)
    shutil.rmtree(root / "training" / "label_2")
    out = tmp_path / "run"
    cmd = ["bash", str(ROOT_DIR / "scripts" / "dist_train.sh"), "2", "--cfg_file", str(TINY), "--epochs", "1",
           "--batch_size", "2", "--workers", "0", "--output_dir", str(out), "--set", "DATA_CONFIG.DATA_PATH",
           str(root)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=str(tmp_path),
                          env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHON": sys.executable})
    assert proc.returncode == 0, proc.stderr[-3000:]
    state = torch.load(out / "ckpt" / "checkpoint_epoch_1.pth", weights_only=True)["model_state"]
    assert any(key.startswith("backbone_3d.") for key in state) and not any(k.startswith("module.") for k in state)
    log = "".join(p.read_text() for p in out.glob("log_train_*.txt"))
    assert "End training" in log and "Start evaluation" not in log
