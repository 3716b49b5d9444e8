"""The README's main job in miniature: `bash scripts/quickstart.sh` with 4 simulated frames and one epoch of
TraIL-Det pre-training and of each fine-tuning (real simulator, KITTI infos, TrailPretrain, SECOND from
cfgs/kitti_models/second_tiny.yaml, the KITTI evaluator, the Table-1-shaped table, PNGs), then a resumed run
that skips every finished stage; and the table / time-left helpers on their own."""
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pcdet_trail.engine.quickstart import (PRIOR_S, Progress, QuickstartError, Stage, _fmt, _run, ap_table, child_env,
                                          format_table1, moderate_mean)
from pcdet_trail.utils.common_utils import CONSOLE_LEVEL_ENV

REPO = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TABLE_HEAD = ("| Pre-train. | mAP (Mod.) | Car Easy | Car Mod. | Car Hard | Pedestrian Easy | Pedestrian Mod. | "
              "Pedestrian Hard | Cyclist Easy | Cyclist Mod. | Cyclist Hard |")
RESULT_TXT = """Car AP@0.70, 0.70, 0.70:
bbox AP:90.0000, 80.0000, 70.0000
3d   AP:60.0000, 50.0000, 40.0000
Car AP_R40@0.70, 0.70, 0.70:
bbox AP:91.0000, 81.0000, 71.0000
3d   AP:62.0000, 52.0000, 42.0000
Car AP_R40@0.70, 0.50, 0.50:
3d   AP:99.0000, 99.0000, 99.0000
Pedestrian AP_R40@0.50, 0.50, 0.50:
3d   AP:30.0000, 20.0000, 10.0000
"""


def test_table1_shape_values_and_difference():
    scratch = ap_table(RESULT_TXT)
    assert scratch[("Car", "moderate")] == 52.0 and scratch[("Pedestrian", "hard")] == 10.0  # R40, strict set
    assert moderate_mean(scratch) == pytest.approx(36.0)  # classes present only (no Cyclist rows)
    trail = {**scratch, ("Car", "moderate"): 55.5}
    text = format_table1({"Scratch": scratch, "TraIL-Det": trail}, "caption", diff_row=("diff", "TraIL-Det", "Scratch"))
    lines = text.splitlines()
    assert lines[0] == "caption" and lines[2] == TABLE_HEAD
    assert lines[4].startswith("| Scratch | 36.00 | 62.00 | 52.00 | 42.00 | 30.00 | 20.00 | 10.00 | n/a |")
    assert lines[6] == "| diff | +1.75 | +0.00 | +3.50 | +0.00 | +0.00 | +0.00 | +0.00 | n/a | n/a | n/a |"


def test_time_left_rescales_the_estimates_by_the_measured_speed(capsys):
    stages = [Stage(n, n, est, lambda: None) for n, est in (("a", 10.0), ("b", 30.0), ("c", 60.0))]
    progress = Progress(stages, start_time=0.0)
    assert progress.time_left(0) == 100.0
    progress.measured.append((10.0, 25.0))  # a short first stage ran 2.5x slower than estimated
    speed = (25.0 + PRIOR_S) / (10.0 + PRIOR_S)  # shrunk towards 1: a short stage says little
    assert 1.0 < speed < 1.2 and progress.time_left(1) == pytest.approx(speed * 90.0)
    progress.announce(1)
    printed = capsys.readouterr().out
    assert "[quickstart 2/3 |" in printed and f"| about {_fmt(speed * 90.0)} left] b" in printed
    progress.measured.append((1000.0, 2500.0))  # a long stage dominates: the speed approaches its own
    assert progress.time_left(2) == pytest.approx((2525.0 + PRIOR_S) / (1010.0 + PRIOR_S) * 60.0)
    assert 2.3 < (2525.0 + PRIOR_S) / (1010.0 + PRIOR_S) < 2.5


# what the stages' consoles leave to their log files (a cfg dump line, an argument line, the per-iteration and
# per-checkpoint lines)
QUIET_IN_CONSOLE = ("cfg.DATA_CONFIG.POINT_CLOUD_RANGE:", "cfg_file         cfgs/", "Save checkpoint of epoch",
                    "acc_iter=", "Start training")


def _numbers(row: str):
    return [None if c.strip() == "n/a" else float(c) for c in row.strip().strip("|").split("|")[1:]]


@pytest.mark.slow
def test_quickstart_tiny_end_to_end(tmp_path):
    env = dict(os.environ, QUICKSTART_FRAMES="4", QUICKSTART_PRETRAIN_EPOCHS="1", QUICKSTART_FINETUNE_EPOCHS="1",
               QUICKSTART_VIS_FRAMES="1", QUICKSTART_SKIP_SETUP="1", QUICKSTART_DATA=str(tmp_path / "data"),
               QUICKSTART_OUT=str(tmp_path / "out"), QUICKSTART_WORKERS="0", OMP_NUM_THREADS="2")
    env.pop(CONSOLE_LEVEL_ENV, None)  # the quickstart's own default (WARNING for its stages)
    proc = subprocess.run(["bash", str(REPO / "scripts" / "quickstart.sh")], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    out = tmp_path / "out"
    stage_lines = re.findall(r"==== \[quickstart (\d)/5 \| \d+m\d\ds elapsed \| about \d+m\d\ds left\] (.*)", proc.stdout)
    assert [int(n) for n, _ in stage_lines] == [1, 2, 3, 4, 5]
    assert "pre-training SECOND's backbone with TraIL-Det" in stage_lines[1][1]
    assert "train:" in proc.stderr and "eval:" in proc.stderr  # the training / evaluation progress bars
    assert "DATA_CONFIG.UNLABELED True" in proc.stdout and "--pretrained_model" in proc.stdout  # commands shown
    console = proc.stdout + proc.stderr
    for noise in QUIET_IN_CONSOLE:  # cfg dump, arguments, checkpoint and per-iteration lines: log files only
        assert noise not in console, noise
    assert len(console.splitlines()) < 120  # ~50 lines (stages, commands, bars, table, files); ~1060 at INFO

    # pre-training wrote a checkpoint; the TraIL-Det fine-tuning loaded its backbone (not the head)
    assert (out / "pretrain" / "ckpt" / "checkpoint_epoch_1.pth").is_file()
    trail_log = next((out / "finetune_trail").glob("log_train_*.txt")).read_text()
    loaded, total = map(int, re.search(r"==> Done \(loaded (\d+)/(\d+)\)", trail_log).groups())
    assert 0 < loaded < total
    assert "Not updated weight" in trail_log and "Not updated weight" not in console  # the head's weights
    scratch_log = next((out / "finetune_scratch").glob("log_train_*.txt")).read_text()
    assert "pretrained_model None" in scratch_log
    for noise in QUIET_IN_CONSOLE:
        assert noise in scratch_log, noise

    # the table: printed, saved, and equal to the evaluator's numbers
    lines = proc.stdout.splitlines()
    head = lines.index(TABLE_HEAD)
    rows = {line.split("|")[1].strip(): _numbers(line) for line in lines[head + 2:head + 5]}
    assert list(rows) == ["Scratch", "TraIL-Det (ours)", "TraIL-Det - Scratch"]
    for name, folder in (("Scratch", "finetune_scratch"), ("TraIL-Det (ours)", "finetune_trail")):
        table = ap_table((out / folder / "eval" / "eval_with_train" / "epoch_1" / "val" / "result.txt").read_text())
        assert rows[name][1] == pytest.approx(table[("Car", "easy")], abs=0.006)
        assert rows[name][0] == pytest.approx(moderate_mean(table), abs=0.006)
    assert rows["TraIL-Det - Scratch"][0] == pytest.approx(rows["TraIL-Det (ours)"][0] - rows["Scratch"][0], abs=0.011)
    assert TABLE_HEAD in (out / "quickstart_table.md").read_text()
    summary = json.loads((out / "results.json").read_text())
    assert set(summary) == {"Scratch", "TraIL-Det (ours)"}

    pngs = {p.name for p in (out / "vis").glob("*.png")}
    assert {"ap_bars.png", "loss_pretrain.png", "loss_finetune.png"} <= pngs
    assert any(n.startswith("bev_compare_") for n in pngs)
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in (out / "vis").glob("*.png"))
    pages = sorted(p.name for p in (out / "vis").glob("view3d_*.html"))
    assert len(pages) == 2 and pages[0].endswith("_scratch.html") and pages[1].endswith("_trail.html")
    page = (out / "vis" / pages[0]).read_text()
    assert '"scoreThresh":0.3' in page and "score &gt;= 0.3" in page  # the slider starts where the title says

    # resumed: every finished stage is skipped, the report is made again
    resumed = subprocess.run(["bash", str(REPO / "scripts" / "quickstart.sh")], cwd=tmp_path,
                             env=dict(env, QUICKSTART_RESUME="1"), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert resumed.stdout.count("(done earlier: skipped)") == 4 and TABLE_HEAD in resumed.stdout


def test_missing_inputs_and_foreign_data_folder_are_clear_errors(tmp_path):
    from pcdet_trail.engine.quickstart import QuickstartError, Quickstart, parse_args

    qs = Quickstart(parse_args(["--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--frames", "4",
                                "--pretrain_cfg", "cfgs/trail_models/none.yaml"]))
    with pytest.raises(QuickstartError, match="pre-training cfg cfgs/trail_models/none.yaml not found"):
        qs.pretrain()
    with pytest.raises(QuickstartError, match="pre-trained checkpoint .* missing"):
        qs.finetune("trail")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "mine.txt").write_text("a user's file")
    with pytest.raises(QuickstartError, match="not a quickstart data set .* refusing to overwrite"):
        qs.simulate()
    assert (tmp_path / "d" / "mine.txt").is_file()


FAILING_RUN = """import os, sys
from pathlib import Path
Path(sys.argv[1], "log_train_new.txt").write_text("line 1\\nlast line before the error\\n")
print("console level " + os.environ["PCDET_TRAIL_CONSOLE_LEVEL"] + "; train.py: error: no data", file=sys.stderr)
sys.exit(1)
"""


def test_a_failed_stage_prints_its_log_tail_and_names_the_log(tmp_path, capfd, monkeypatch):
    monkeypatch.delenv(CONSOLE_LEVEL_ENV, raising=False)
    old = tmp_path / "log_train_old.txt"  # an earlier run's log: not the one to show
    old.write_text("an earlier run\n")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    with pytest.raises(QuickstartError, match=r"fine-tuning \(scratch\) failed \(exit status 1\); full log .*new"):
        _run([sys.executable, "-c", FAILING_RUN, tmp_path], "fine-tuning (scratch)", tmp_path)
    out, err = capfd.readouterr()
    assert out.startswith("$ ") and "console level WARNING; train.py: error: no data" in err
    assert "log_train_new.txt" in err and "last line before the error" in err and "an earlier run" not in err


def test_the_stages_console_level_defaults_to_warning_and_the_user_wins(monkeypatch):
    monkeypatch.delenv(CONSOLE_LEVEL_ENV, raising=False)
    assert child_env()[CONSOLE_LEVEL_ENV] == "WARNING"
    monkeypatch.setenv(CONSOLE_LEVEL_ENV, "INFO")
    assert child_env()[CONSOLE_LEVEL_ENV] == "INFO"
