"""Faults: SIGKILL mid-epoch then restart resumes from the last complete checkpoint with the same step count;
checkpoints are never half-written even when the writer is killed while saving."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
import engine_tiny_plugin  # noqa: E402
from engine_subprocess import REPO, plugin_env, run_script  # noqa: E402

from pcdet_trail.engine.train_utils import remove_stale_temp_files  # noqa: E402
from pcdet_trail.utils.checkpoint import load_checkpoint  # noqa: E402


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.time() + timeout
    while not path.exists():
        assert proc.poll() is None, f"training ended early:\n{proc.stderr.read()[-3000:]}"
        assert time.time() < deadline, f"{path} did not appear in {timeout} s"
        time.sleep(0.05)


def test_sigkill_mid_epoch_then_resume_gives_the_same_step_count(tmp_path):
    # 3 epochs x 2 iterations, >= 0.4 s per iteration so the kill lands inside epoch 2
    cfg_file = engine_tiny_plugin.write_tiny_cfg(tmp_path, epochs=3, overrides={"MODEL.SLEEP_PER_STEP": 0.4})
    out = tmp_path / "out"
    args = [sys.executable, str(REPO / "scripts" / "train.py"), "--cfg_file", str(cfg_file), "--output_dir",
            str(out), "--workers", "0"]
    proc = subprocess.Popen(args, cwd=REPO, env=plugin_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        _wait_for(out / "ckpt" / "checkpoint_epoch_1.pth", proc)
        time.sleep(0.5)  # inside the first iteration of epoch 2
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    names = sorted(p.name for p in (out / "ckpt").glob("*.pth"))
    assert names == ["checkpoint_epoch_1.pth"], names  # killed before epoch 2 ended
    assert load_checkpoint(out / "ckpt" / "checkpoint_epoch_1.pth")["it"] == 2

    restart = run_script("train.py", "--cfg_file", cfg_file, "--output_dir", out, "--workers", 0)
    assert restart.returncode == 0, restart.stderr[-3000:]
    log = sorted(out.glob("log_train_*.txt"))[-1].read_text()
    assert "auto-resume: continuing from" in log and "checkpoint_epoch_1.pth (epoch 1, iteration 2)" in log
    final = load_checkpoint(out / "ckpt" / "checkpoint_epoch_3.pth")
    assert (final["epoch"], final["it"]) == (3, 6)  # what an uninterrupted 3 x 2 run ends with
    assert int(final["model_state"]["global_step"]) == 6


WRITER = r"""
import sys, time, torch
from pcdet_trail.engine.train_utils import save_epoch_checkpoint
model = torch.nn.Linear(1024, 2048)  # ~8 MB per checkpoint
opt = torch.optim.Adam(model.parameters())
epoch = 0
print("ready", flush=True)
while True:
    epoch += 1
    save_epoch_checkpoint(model, opt, sys.argv[1], epoch, epoch, max_ckpt_save_num=3)
"""


def test_checkpoints_survive_a_kill_while_saving(tmp_path):
    ckpt_dir = tmp_path / "ckpt"
    for delay in (0.7, 1.1):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(ckpt_dir)], cwd=REPO, env=plugin_env(),
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        complete = sorted(ckpt_dir.glob("*.pth"))
        assert complete, "no checkpoint written before the kill"
        for path in complete:
            assert load_checkpoint(path)["model_state"]["weight"].shape == (2048, 1024), path
        assert len(complete) <= 4  # max_ckpt_save_num, +1 while the oldest waits for deletion
        remove_stale_temp_files(ckpt_dir)
        assert sorted(ckpt_dir.glob("*.pth")) == complete and not list(ckpt_dir.glob(".*tmp*"))
