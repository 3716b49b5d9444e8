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

from pcdet_trail.engine.quickstart import (PRIOR_S, Progress, QuickstartError, Stage, _fmt, _run, ap_table,
                                          campaign_lines, child_env, format_table1, moderate_mean)
from pcdet_trail.engine.precision import choose as choose_precision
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


def _quickstart(tmp_path, out: str, **knobs) -> subprocess.CompletedProcess:
    env = dict(os.environ, QUICKSTART_FRAMES="4", QUICKSTART_FINETUNE_EPOCHS="1", QUICKSTART_VIS_FRAMES="1",
               QUICKSTART_SKIP_SETUP="1", QUICKSTART_DATA=str(tmp_path / "data"), QUICKSTART_OUT=str(tmp_path / out),
               QUICKSTART_WORKERS="0", OMP_NUM_THREADS="2", **knobs)
    env.pop(CONSOLE_LEVEL_ENV, None)  # the quickstart's own default (WARNING for its stages)
    proc = subprocess.run(["bash", str(REPO / "scripts" / "quickstart.sh")], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    return proc


def _check_table(proc: subprocess.CompletedProcess, out: Path) -> None:
    """The table: printed, saved, and equal to the evaluator's numbers."""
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
    assert set(json.loads((out / "results.json").read_text())) == {"Scratch", "TraIL-Det (ours)"}


def _loaded(run_dir: Path) -> tuple:
    log = next(run_dir.glob("log_train_*.txt")).read_text()
    return tuple(map(int, re.search(r"==> Done \(loaded (\d+)/(\d+)\)", log).groups()))


@pytest.mark.slow
def test_quickstart_tiny_end_to_end(tmp_path):
    """Default path (the model zoo backbone, both fine-tunings at once), then QUICKSTART_PRETRAIN=1 on the same
    data (the simulation is reused), then that run resumed (every stage skipped but the report)."""
    proc = _quickstart(tmp_path, "zoo")
    out = tmp_path / "zoo"
    stage_lines = re.findall(r"==== \[quickstart (\d)/4 \| \d+m\d\ds elapsed \| about \d+m\d\ds left\] (.*)", proc.stdout)
    assert [int(n) for n, _ in stage_lines] == [1, 2, 3, 4]
    assert "the pre-trained backbone: model_zoo/second_tiny_trail_sim_kitti.pth.xz" in stage_lines[1][1]
    assert "as its card second_tiny_trail_sim_kitti.json says" in proc.stdout  # sha256 checked
    assert "at once, one core each" in stage_lines[2][1] and "train x2:" in proc.stderr  # one bar for both
    assert "epochs:" not in proc.stderr and "eval:" not in proc.stderr  # the runs' own bars are off
    assert proc.stdout.count("$ ") == 3 and "--seed 0" in proc.stdout  # simulate + the two fine-tunings
    console = proc.stdout + proc.stderr
    for noise in QUIET_IN_CONSOLE:  # cfg dump, arguments, checkpoint and per-iteration lines: log files only
        assert noise not in console, noise
    # the console is short: the stages, the report, and the benchmark's v2 figures (which grow with its results);
    # progress-bar refreshes are not counted (a loaded machine writes more of them)
    lines = [line for line in console.splitlines() if not re.search(r"\d+/\d+ \[", line)]
    assert len(lines) < 75 + len(campaign_lines())
    loaded, total = _loaded(out / "finetune_trail")  # the zoo backbone, not the head (nor the step counter)
    assert 0 < loaded < total
    scratch_log = next((out / "finetune_scratch").glob("log_train_*.txt")).read_text()
    assert "pretrained_model None" in scratch_log and "model_zoo" in next(
        (out / "finetune_trail").glob("log_train_*.txt")).read_text()
    for noise in QUIET_IN_CONSOLE:
        assert noise in scratch_log, noise
    _check_table(proc, out)
    assert "another setting, so its figures" in proc.stdout  # 4 frames, 1 epoch: not the card's settings
    auto = choose_precision("auto")  # which path ran, and why: bf16 where the CPU has it (item 4 of issue 36)
    assert f"arithmetic: {auto.reason}" in proc.stdout
    assert ("--use_amp" in proc.stdout) == auto.use_amp  # the fine-tunings' printed commands
    assert "protocol v2_s800" in proc.stdout and "One run is not the result" in proc.stdout  # the campaign's figures
    pngs = {p.name for p in (out / "vis").glob("*.png")}
    assert {"ap_bars.png", "loss_finetune.png"} <= pngs and "loss_pretrain.png" not in pngs
    assert any(n.startswith("bev_compare_") for n in pngs)
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in (out / "vis").glob("*.png"))
    pages = sorted(p.name for p in (out / "vis").glob("view3d_*.html"))
    assert len(pages) == 2 and pages[0].endswith("_scratch.html") and pages[1].endswith("_trail.html")
    page = (out / "vis" / pages[0]).read_text()
    assert '"scoreThresh":0.3' in page and "score &gt;= 0.3" in page  # the slider starts where the title says

    knobs = dict(QUICKSTART_PRETRAIN="1", QUICKSTART_PRETRAIN_FRAMES="4", QUICKSTART_PRETRAIN_EPOCHS="1",
                 QUICKSTART_JOBS="1")
    pre = _quickstart(tmp_path, "pre", **knobs)
    out = tmp_path / "pre"
    assert "(done earlier: skipped)" in pre.stdout.split("\n==== [quickstart 2/4")[0]  # the same data set
    assert "pre-training SECOND's backbone with TraIL-Det on 2 unlabelled frames" in pre.stdout
    assert "DATA_CONFIG.UNLABELED True" in pre.stdout and "one after the other" in pre.stdout
    assert (tmp_path / "data_unlabeled" / "training" / "velodyne").is_dir()
    assert not list((tmp_path / "data_unlabeled").glob("kitti_infos_*.pkl"))  # no labelled infos made or read
    assert (out / "pretrain" / "ckpt" / "checkpoint_epoch_1.pth").is_file()
    assert str(out / "pretrain" / "ckpt" / "checkpoint_epoch_1.pth") in next(
        (out / "finetune_trail").glob("log_train_*.txt")).read_text()
    assert 0 < _loaded(out / "finetune_trail")[0] < _loaded(out / "finetune_trail")[1]
    _check_table(pre, out)
    assert (out / "vis" / "loss_pretrain.png").read_bytes()[:8] == PNG_MAGIC

    resumed = _quickstart(tmp_path, "pre", QUICKSTART_RESUME="1", **knobs)
    assert resumed.stdout.count("(done earlier: skipped)") == 3 and TABLE_HEAD in resumed.stdout


def test_missing_inputs_and_foreign_data_folder_are_clear_errors(tmp_path):
    from pcdet_trail.engine.quickstart import QuickstartError, Quickstart, parse_args

    qs = Quickstart(parse_args(["--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--frames", "4",
                                "--pretrain", "--pretrain_cfg", "cfgs/trail_models/none.yaml"]))
    with pytest.raises(QuickstartError, match="pre-training cfg cfgs/trail_models/none.yaml not found"):
        qs.pretrain()
    with pytest.raises(QuickstartError, match="pre-trained checkpoint .* missing"):
        qs.finetune("trail")
    missing = Quickstart(parse_args(["--out", str(tmp_path / "o"), "--pretrained_ckpt", str(tmp_path / "no.pth")]))
    with pytest.raises(QuickstartError, match="no.pth missing .*QUICKSTART_PRETRAIN=1"):
        missing.check_backbone()
    zoo = REPO / "model_zoo" / "second_tiny_trail_sim_kitti"
    changed = tmp_path / "zoo" / "second_tiny_trail_sim_kitti.pth.xz"  # a truncated copy beside its real card
    changed.parent.mkdir()
    changed.write_bytes(Path(f"{zoo}.pth.xz").read_bytes()[:1000])
    (tmp_path / "zoo" / "second_tiny_trail_sim_kitti.json").write_text(Path(f"{zoo}.json").read_text())
    with pytest.raises(QuickstartError, match="sha256 differs"):
        Quickstart(parse_args(["--out", str(tmp_path / "o"), "--pretrained_ckpt", str(changed)])).check_backbone()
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


def test_the_benchmarks_figures_are_printed_only_for_the_cards_settings(tmp_path):
    """The zoo card's benchmark block: the gain with its interval and whether it is established, always; a seed's
    own figures only when this run has the card's fine-tuning settings; nothing for a backbone pre-trained here."""
    from pcdet_trail.engine.quickstart import Quickstart, parse_args

    real = json.loads((REPO / "model_zoo" / "second_tiny_trail_sim_kitti.json").read_text())["benchmark"]
    lines = Quickstart(parse_args(["--out", str(tmp_path)])).benchmark_lines()
    assert real["gain"] in lines[0]
    if not real["established"]:
        expected = "no gain is established"
    else:  # the interval excludes 0 on one side or the other
        expected = "a gain is established" if real["ci95"][0] > 0 else "a loss is established"
    assert expected in lines[0]
    card = {"benchmark": {"where": "BENCHMARKS.md, protocol x", "protocol": "x", "established": False,
                          "ci95": [-3.0, 1.0], "gain": "-1.00 ± 0.50 SE, 95 % [-3.00, +1.00] (n=3, above in 1)",
                          "finetune": {"frames": 80, "label_ratio": 0.2, "batch": 2, "steps": 400},
                          "per_seed": {"0": {"scratch": 14.82, "trail": 15.33}, "1": {"scratch": 20.0, "trail": 19.0}}}}
    (tmp_path / "zoo.json").write_text(json.dumps(card))
    ckpt = str(tmp_path / "zoo.pth.xz")
    fp32 = ["--out", str(tmp_path), "--pretrained_ckpt", ckpt, "--precision", "fp32"]  # the card's: no precision
    lines = Quickstart(parse_args(fp32)).benchmark_lines()
    assert "seeds 0, 1: TraIL-Det - scratch -1.00 ± 0.50 SE" in lines[0] and "no gain is established" in lines[0]
    assert "Its seed 0: scratch 14.82, TraIL-Det 15.33" in lines[1]
    assert len(Quickstart(parse_args(fp32 + ["--seed", "99"])).benchmark_lines()) == 1
    other = Quickstart(parse_args(fp32 + ["--finetune_iters", "200"]))
    assert "another setting, so its figures are not this run's" in other.benchmark_lines()[1]
    card["benchmark"]["finetune"]["precision"] = "bf16"  # a card measured in bf16: a float32 run is another setting
    (tmp_path / "zoo.json").write_text(json.dumps(card))
    assert "steps, bf16; this run: 80 frames, 400 steps, float32" in Quickstart(parse_args(fp32)).benchmark_lines()[1]
    card["benchmark"]["finetune"].pop("precision")
    card["benchmark"].update(established=True, ci95=[0.5, 3.0])
    (tmp_path / "zoo.json").write_text(json.dumps(card))
    assert "a gain is established" in Quickstart(parse_args(fp32)).benchmark_lines()[0]
    assert Quickstart(parse_args(["--out", str(tmp_path), "--pretrain"])).benchmark_lines() == []
    card["benchmark"].update(runs=5, against="the null pool (scratch-equal runs)", established=False, ci95=[-2.0, 1.0])
    (tmp_path / "zoo.json").write_text(json.dumps(card))  # a card of the unpaired design: the init's runs, the pool
    line = Quickstart(parse_args(fp32)).benchmark_lines()[0]
    assert "fine-tuned this backbone 5 times: TraIL-Det - the null pool (scratch-equal runs) -1.00" in line
    assert "no gain is established (its 95 % interval includes 0)" in line


def test_the_pretraining_here_is_the_zoo_entrys_command(tmp_path):
    """QUICKSTART_PRETRAIN=1 runs the campaign's `trail` init command (benchmarks/campaign/inits.py), so that at one
    thread it remakes the model zoo file: same cfg, sets, batch, epochs and seed; the folders differ, and the
    quickstart's frames have no labels (DATA_CONFIG.UNLABELED)."""
    sys.path.insert(0, str(REPO))
    from benchmarks.campaign.inits import pretrain_train_args
    from benchmarks.campaign.protocols import get_protocol
    from pcdet_trail.engine.quickstart import Quickstart, parse_args

    qs = Quickstart(parse_args(["--out", str(tmp_path), "--pretrain"]))
    ours = [str(x) for x in qs.pretrain_cmd()]
    theirs = pretrain_train_args(get_protocol("v2_s800"), "trail", Path("DATA"), Path("OUT"))

    def options(args):
        opts, key = {}, None
        for x in args[args.index("--cfg_file"):]:
            if x == "--set":
                break
            if x.startswith("--"):
                key = x
                opts[key] = None
            else:
                opts[key] = x
        return {k: v for k, v in opts.items() if k not in ("--output_dir", "--logger_iter_interval")}

    assert {k: v for k, v in options(ours).items() if k != "--seed"} == options(theirs)
    assert ours[ours.index("--seed") + 1] == "0"  # the init maker's --seeded_train 0
    assert ours[ours.index("--set") + 1:] == ["DATA_CONFIG.DATA_PATH", str(qs.unlabeled), "DATA_CONFIG.UNLABELED",
                                              "True"]  # the same weights: the next test
    assert theirs[theirs.index("--set") + 1:] == ["DATA_CONFIG.DATA_PATH", "DATA"]  # no sets for `trail`
    card = json.loads((REPO / "model_zoo" / "second_tiny_trail_sim_kitti.json").read_text())
    assert card["pretraining"]["steps"] == 400 and card["pretraining"]["batch"] == 1 and card["it"] == 400


@pytest.mark.slow
def test_unlabelled_pretraining_is_the_campaigns_labelled_one_bit_for_bit(tmp_path):
    """The pre-training reads points only: on the same simulated frames without labels (`DATA_CONFIG.UNLABELED`,
    frames listed from ImageSets) it ends with the same weights as the campaign's run over labelled infos."""
    sys.path.insert(0, str(REPO))
    from benchmarks.campaign.repeat import max_weight_difference

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    ckpts = []
    for name, infos, sets in (("labelled", ["--create_infos"], []), ("unlabelled", [], ["DATA_CONFIG.UNLABELED",
                                                                                      "True"])):
        data, out = tmp_path / f"data_{name}", tmp_path / f"run_{name}"
        subprocess.run([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", data, "--format", "kitti",
                        "--frames", "6", "--seed", "7", "--workers", "1", *infos], check=True, env=env, cwd=REPO,
                       capture_output=True)
        subprocess.run([sys.executable, "scripts/train.py", "--cfg_file", "cfgs/trail_models/second_tiny_kitti.yaml",
                        "--output_dir", out, "--epochs", "1", "--batch_size", "1", "--workers", "0", "--seed", "0",
                        "--set", "DATA_CONFIG.DATA_PATH", data, *sets], check=True, env=env, cwd=REPO,
                       capture_output=True)
        ckpts.append(out / "ckpt" / "checkpoint_epoch_1.pth")
    assert not list((tmp_path / "data_unlabelled").glob("kitti_infos_*.pkl"))
    assert max_weight_difference(*ckpts) == 0.0


def test_the_fine_tunings_take_the_chosen_precision(tmp_path):
    """--precision auto / fp32 / bf16: `--use_amp` in both fine-tuning commands exactly when bf16 runs, never in the
    pre-training (the zoo entry's command, float32)."""
    from pcdet_trail.engine.quickstart import Quickstart, parse_args

    ckpt = tmp_path / "zoo.pth.xz"
    ckpt.write_bytes(b"")
    for requested in ("auto", "fp32", "bf16"):
        qs = Quickstart(parse_args(["--out", str(tmp_path), "--pretrained_ckpt", str(ckpt), "--precision", requested]))
        assert qs.precision == choose_precision(requested)
        for which in ("scratch", "trail"):
            assert ("--use_amp" in qs.finetune_cmd(which)) == qs.precision.use_amp
    assert "--use_amp" not in Quickstart(parse_args(["--out", str(tmp_path), "--pretrain"])).pretrain_cmd()
    assert not Quickstart(parse_args(["--out", str(tmp_path), "--precision", "fp32"])).precision.use_amp


def test_the_protocol_v2_figures_come_from_the_result_files(tmp_path):
    """The quickstart prints what benchmarks/results/<HEADLINE_PROTOCOL> holds: each init's paired difference with its interval,
    that TraIL-Det is not measured there until it is, and that one run is not the result."""
    from pcdet_trail.engine.quickstart import HEADLINE_PROTOCOL, campaign_lines

    proto = HEADLINE_PROTOCOL  # the campaign's default protocol on a bf16 CPU

    assert "no finished runs" in campaign_lines(tmp_path)[0]
    for init, seed, value in [("scratch", 0, 10.0), ("scratch", 1, 12.0), ("supervised", 0, 20.0),
                              ("supervised", 1, 21.0), ("random_reseed", 0, 10.5), ("random_reseed", 1, 11.0)]:
        run_id = f"second_{init}_r20_sub{seed}_nui{seed}"
        metrics = {"mAP_3d_R40": value, "mAP_3d_R11": value, "ap": {}}
        record = {"schema": 1, "run_id": run_id, "protocol": proto, "init": init, "ratio": 0.2, "subset_seed": seed,
                  "nuisance_seed": seed, "metrics": {"final": metrics, "ema": metrics, "final_pbn": metrics}, "command": "python ...",
                  "cfg_sha256": "0" * 64, "cpu": "cpu A", "torch": "2.13.0", "threads": 1, "wall_s": 1.0}
        (tmp_path / proto).mkdir(exist_ok=True)
        (tmp_path / proto / f"{run_id}.json").write_text(json.dumps(record))
    text = "\n".join(campaign_lines(tmp_path))
    assert "scratch 11.00 moderate mAP over 2 seeds" in text
    assert "Positive control: backbone trained with labels − scratch: +9.50 ± 0.50 SE, 95 % [" in text
    assert f"TraIL-Det has not been measured on protocol {proto} yet" in text
    assert "differ by 1.06 mAP (paired std over 2 seeds)" in text  # std of +0.5 and -1.0
