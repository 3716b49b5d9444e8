"""The README's main job in miniature: `bash scripts/quickstart.sh` with 4 frames and 1 epoch (real simulator,
KITTI infos, SECOND from cfgs/kitti_models/second_tiny.yaml, the KITTI evaluator, PNGs)."""
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_quickstart_tiny_end_to_end(tmp_path):
    env = dict(os.environ, QUICKSTART_FRAMES="4", QUICKSTART_EPOCHS="1", QUICKSTART_VIS_FRAMES="2",
               QUICKSTART_SKIP_SETUP="1", QUICKSTART_DATA=str(tmp_path / "data"), QUICKSTART_OUT=str(tmp_path / "out"),
               QUICKSTART_WORKERS="0", OMP_NUM_THREADS="2")
    proc = subprocess.run(["bash", str(REPO / "scripts" / "quickstart.sh")], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    out = tmp_path / "out"
    assert "Car AP@0.70, 0.70, 0.70:" in proc.stdout and "3d   AP:" in proc.stdout
    assert "moderate mAP (3D, R11 / R40) over Car" in proc.stdout
    assert "train:" in proc.stderr and "eval:" in proc.stderr  # progress bars were shown
    assert (out / "ckpt" / "checkpoint_epoch_1.pth").is_file()
    assert (out / "eval" / "eval_with_train" / "epoch_1" / "val" / "result.pkl").is_file()
    pngs = sorted((out / "vis").glob("*.png"))
    assert [p.name for p in pngs if p.name.startswith("bev_")] and (out / "vis" / "loss_curve.png") in pngs
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in pngs)
