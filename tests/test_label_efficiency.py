"""The label-efficiency benchmark driver (benchmarks/label_efficiency.py): schedule, run order, resumption,
parallel jobs and the report, with the training runs replaced by stubs that write result files (the real runs
take hours; the pipeline itself is what scripts/quickstart.sh's CI test runs end to end)."""
from __future__ import annotations

import importlib.util
import json
import os
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("label_efficiency", REPO / "benchmarks" / "label_efficiency.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


le = _load()


def test_equal_steps_schedule_gives_small_ratios_more_epochs():
    sizes = le.Sizes(waymo_frames=10, frames_per_sequence=5, kitti_frames=80, pretrain_epochs=1, finetune_epochs=30,
                     batch=2, finetune_iters=100)
    # 40 training frames: 20 % = 8 frames = 4 steps per epoch -> 25 epochs; 100 % = 20 steps -> 5 epochs
    assert sizes.finetune_epochs_for(0.2) == 25
    assert sizes.finetune_epochs_for(1.0) == 5
    assert sizes.finetune_epochs_for(0.5) == 10  # 20 frames = 10 steps per epoch
    sizes.finetune_iters = None
    assert sizes.finetune_epochs_for(0.2) == 30 and sizes.finetune_epochs_for(1.0) == 30


def test_run_order_is_seed_major_with_ablations_at_20_percent():
    args = le.parse_args(["--seeds", "0", "1", "--ratios", "0.2", "1.0", "--ablations", "trail_k5", "trail",
                          "--dry_run"])
    runs = le.Benchmark(args).finetune_runs("second")
    assert runs[:4] == [("scratch", 0.2, 0), ("proposalcontrast", 0.2, 0), ("trail", 0.2, 0), ("trail_k5", 0.2, 0)]
    assert [s for _, _, s in runs] == [0] * 7 + [1] * 7  # a killed run has finished whole seeds first
    assert ("trail_k5", 1.0, 0) not in runs and runs.count(("trail", 0.2, 1)) == 1


def test_table3_axes_run_for_second_only_unless_asked():
    """The paper ablates one voxel detector (CenterPoint on WOD 20 %): Table-3 rows for SECOND by default."""
    plain = le.Benchmark(le.parse_args(["--detectors", "second", "pointrcnn", "--seeds", "0", "--ratios", "0.2"]))
    assert [v for v, _, _ in plain.finetune_runs("pointrcnn")] == list(le.MAIN_VARIANTS)
    assert plain.pretrain_variants("pointrcnn") == ["proposalcontrast", "trail"]
    assert ("trail_k10", 0.2, 0) in plain.finetune_runs("second")
    both = le.Benchmark(le.parse_args(["--detectors", "pointrcnn", "--seeds", "0", "--ratios", "0.2",
                                       "--ablation_detectors", "second", "pointrcnn"]))
    assert ("trail_r_trail", 0.2, 0) in both.finetune_runs("pointrcnn")
    assert len(both.pretrain_variants("pointrcnn")) == 6


@pytest.mark.parametrize("argv, message", [
    (["--jobs", "0"], "--jobs"), (["--finetune_iters", "-3"], "--finetune_iters"), (["--ratios", "1.5"], "--ratios"),
])
def test_bad_arguments_fail_with_the_option_named(argv, message, capsys):
    with pytest.raises(SystemExit):
        le.parse_args(argv)
    assert message in capsys.readouterr().err


def _stub_runs(monkeypatch, bench, calls, delay=0.0):
    """Pre-training / fine-tuning stubs: record the call and write the result file the real run would."""
    active = {"now": 0, "max": 0}
    lock = threading.Lock()

    def track(fn):
        def wrapped(*a):
            with lock:
                active["now"] += 1
                active["max"] = max(active["max"], active["now"])
            try:
                time.sleep(delay)
                return fn(*a)
            finally:
                with lock:
                    active["now"] -= 1
        return wrapped

    def pretrain(detector, variant):
        calls.append(("pretrain", variant))
        return bench.out / f"{variant}.pth"

    def finetune(detector, variant, ratio, seed):
        if le.VARIANTS[variant] is not None:
            assert ("pretrain", variant) in calls, "a fine-tune started before its pre-training"
        calls.append(("finetune", variant, ratio, seed))
        path = bench.out / f"{variant}_{ratio}_{seed}.txt"
        path.write_text(str(10 * ratio + seed + (5 if variant == "trail" else 0)))
        return path

    monkeypatch.setattr(bench, "pretrain", track(pretrain))
    monkeypatch.setattr(bench, "finetune", track(finetune))
    monkeypatch.setattr(bench, "simulate", lambda: None)
    monkeypatch.setattr(le, "_moderate_map", lambda path: float(Path(path).read_text()))
    return active


@pytest.mark.parametrize("jobs", [1, 2])
def test_run_reports_mean_and_std_over_seeds(tmp_path, monkeypatch, jobs):
    md = tmp_path / "BENCHMARKS.md"
    args = le.parse_args(["--out", str(tmp_path / "le"), "--seeds", "0", "2", "--ratios", "0.2", "1.0",
                          "--ablations", "trail_k5", "--jobs", str(jobs), "--benchmarks_md", str(md),
                          "--finetune_iters", "100"])
    bench = le.Benchmark(args)
    bench.out.mkdir(parents=True)
    calls = []
    active = _stub_runs(monkeypatch, bench, calls, delay=0.05 if jobs > 1 else 0.0)
    results = bench.run()
    assert sorted(c[1] for c in calls if c[0] == "pretrain") == ["proposalcontrast", "trail", "trail_k5"]
    assert len([c for c in calls if c[0] == "finetune"]) == 2 * (2 * 3 + 1)
    assert active["max"] == jobs
    # seeds 0 and 2: scratch at 20 % -> 2.0 and 4.0, mean 3.00, sample std 1.41; TraIL-Det at 100 % -> 16, 17
    assert results["second"]["scratch"][0.2] == {0: 2.0, 2: 4.0}
    text = (bench.out / "results.md").read_text()
    assert "| Scratch | 3.00 ± 1.41 (n=2) | 11.00 ± 1.41 (n=2) |" in text
    assert "| TraIL-Det (k=7) | 8.00 ± 1.41 (n=2) | 16.00 ± 1.41 (n=2) |" in text
    # Table-3 rows in the paper's order (scratch, TraIL off, k = 5, k = 7), each paired with scratch and with k = 7
    table3 = text[text.index("Table-3 axes"):]
    rows = [line.split(" | ")[0] for line in table3.splitlines() if line.startswith("| ") and "---" not in line]
    assert rows == ["| variant", "| Scratch", "| ProposalContrast (its encoder, TraIL off)", "| TraIL-Det k=5",
                    "| TraIL-Det (k=7)"]
    assert "| TraIL-Det k=5 | 3.00 ± 1.41 (n=2) | +0.00 ± 0.00 (n=2, above in 0/2) | " \
           "-5.00 ± 0.00 (n=2, above in 0/2) |" in text
    # a row is not compared with itself
    assert "| Scratch | 3.00 ± 1.41 (n=2) | — | -5.00 ± 0.00 (n=2, above in 0/2) |" in text
    assert "| TraIL-Det (k=7) | 8.00 ± 1.41 (n=2) | +5.00 ± 0.00 (n=2, above in 2/2) | — |" in text
    assert (bench.out / "label_efficiency_second_table3.png").stat().st_size > 1000
    assert "Plot: `" + str(bench.out / "label_efficiency_second_table3.png") + "`" in text
    # paired by seed: TraIL-Det is the scratch value + 5 in every seed, so the spread of the differences is 0
    assert "| TraIL-Det (k=7) − Scratch | +5.00 ± 0.00 (n=2, above in 2/2) | " \
           "+5.00 ± 0.00 (n=2, above in 2/2) |" in text
    assert "100 optimiser steps at every label ratio, i.e. epochs 20%: 25, 100%: 5" in text
    assert ("Sizes: 200 Waymo-format frames (`--align shift`), translate views (`--views translate`), for "
            "pre-training") in text
    in_domain = le.Benchmark(le.parse_args(["--out", str(tmp_path / "le2"), "--pretrain_data", "kitti", "--views",
                                            "paper"]))
    assert in_domain._pretrain_set_text().startswith("200 unlabelled KITTI-format frames of simulator seed 7")
    assert (bench.out / "label_efficiency_second.png").stat().st_size > 1000
    assert json.loads((bench.out / "results.json").read_text())["second"]["trail"]["1"] == {"0": 15.0, "2": 17.0}
    assert text in md.read_text() and md.read_text().startswith("# Benchmarks")


def test_report_only_tabulates_the_finished_runs_and_trains_nothing(tmp_path, monkeypatch, capsys):
    md = tmp_path / "BENCHMARKS.md"
    args = le.parse_args(["--out", str(tmp_path / "le"), "--seeds", "0", "1", "--ratios", "0.2", "1.0",
                          "--ablations", "--benchmarks_md", str(md), "--finetune_iters", "100", "--report_only"])
    bench = le.Benchmark(args)
    finished = {("scratch", 0.2, 0): 2.0, ("scratch", 0.2, 1): 4.0, ("trail", 0.2, 0): 7.0, ("scratch", 1.0, 0): 9.0}
    for (v, r, s), m_ap in finished.items():
        result = bench.finetune_result("second", v, r, s)
        result.parent.mkdir(parents=True)
        result.write_text(str(m_ap))
    (bench.out / "wall_time_s.json").write_text(json.dumps({"done": 600.0}))

    def no_training(*a):
        raise AssertionError("--report_only started a run")

    for name in ("simulate", "pretrain", "finetune"):
        monkeypatch.setattr(bench, name, no_training)
    monkeypatch.setattr(le, "_moderate_map", lambda path: float(Path(path).read_text()))
    results = bench.run()
    assert results["second"]["scratch"] == {0.2: {0: 2.0, 1: 4.0}, 1.0: {0: 9.0}}
    out = capsys.readouterr().out
    assert "report only: 4 of 12 runs finished" in out and "proposalcontrast 20% seed 0" in out
    text = (bench.out / "results.md").read_text()
    assert "| Scratch | 3.00 ± 1.41 (n=2) | 9.00 (n=1) |" in text
    assert "| ProposalContrast (its encoder, TraIL off) | n/a | n/a |" in text
    assert "4 of the 12 runs of this plan finished" in text and "Wall time: 10.0 min" in text
    assert "| TraIL-Det (k=7) − Scratch | +5.00 (n=1, above in 1/1) | n/a |" in text  # seed 0 only
    assert text in md.read_text()


def test_a_report_that_fails_to_write_leaves_benchmarks_md_as_it_was(tmp_path, monkeypatch):
    md = tmp_path / "BENCHMARKS.md"
    md.write_text("# Benchmarks\n\nearlier results\n")
    args = le.parse_args(["--out", str(tmp_path / "le"), "--seeds", "0", "--ratios", "1.0", "--ablations",
                          "--benchmarks_md", str(md), "--finetune_iters", "100"])
    bench = le.Benchmark(args)
    bench.out.mkdir(parents=True)
    _stub_runs(monkeypatch, bench, [])
    real_replace = os.replace

    def replace_fails_for_benchmarks_md(src, dst):
        if Path(dst) == md:
            raise OSError("disk full")
        real_replace(src, dst)

    monkeypatch.setattr(le.os, "replace", replace_fails_for_benchmarks_md)
    with pytest.raises(OSError, match="disk full"):
        bench.run()
    assert md.read_text() == "# Benchmarks\n\nearlier results\n"  # not half a report
    assert sorted(p.name for p in tmp_path.iterdir()) == ["BENCHMARKS.md", "le"]  # no temporary file left
    assert "| Scratch |" in (bench.out / "results.md").read_text()


@pytest.mark.skipif(sys.platform == "win32", reason="the results-folder lock uses fcntl (POSIX)")
def test_a_second_invocation_into_a_folder_in_use_is_refused(tmp_path, monkeypatch):
    args = le.parse_args(["--out", str(tmp_path / "le"), "--seeds", "0", "--ratios", "1.0", "--ablations",
                          "--benchmarks_md", str(tmp_path / "BENCHMARKS.md"), "--finetune_iters", "100"])
    bench = le.Benchmark(args)
    bench.out.mkdir(parents=True)
    calls = []
    _stub_runs(monkeypatch, bench, calls)
    with le._exclusive(bench.out):  # another invocation holds the folder
        with pytest.raises(SystemExit, match=r"le is in use by another invocation \(pid \d+"):
            bench.run()
    assert calls == []  # refused before any run started
    bench.run()  # released: the folder can be used again
    assert len([c for c in calls if c[0] == "finetune"]) == 3
    assert (bench.out / ".lock").read_text() == ""  # no stale pid left behind


def test_a_failed_run_stops_the_benchmark_with_its_log_tail(tmp_path):
    log = tmp_path / "run.log"
    with pytest.raises(SystemExit, match="command failed"):
        le._run(["python3", "-c", "import sys; print('boom-line'); sys.exit(3)"], log, threads=1)
    assert "boom-line" in log.read_text()


def test_child_threads_follow_the_jobs(tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    log = tmp_path / "run.log"
    le._run(["python3", "-c", "import os; print('threads=' + os.environ['OMP_NUM_THREADS'])"], log, threads=1)
    assert "threads=1" in log.read_text()
    bench = le.Benchmark(le.parse_args(["--jobs", "2", "--dry_run"]))
    assert bench.threads == max(1, le.CORES // 2)
    assert le.Benchmark(le.parse_args(["--jobs", "1", "--dry_run"])).threads is None  # one job: train.py's own default


def test_default_sizes_and_jobs_fit_a_night_on_two_cores():
    args = le.parse_args([])
    assert args.jobs == min(2, le.CORES) and args.seeds == [0, 1, 2] and args.ratios == [0.2, 0.5, 1.0]
    bench = le.Benchmark(args)
    assert bench.sizes.finetune_iters == 800 and len(bench.finetune_runs("second")) == 27 + 12
    if le.CORES >= 2:
        assert bench.estimate_hours("second") <= 10.0 and bench.estimate_hours("pointrcnn") <= 10.0


def test_pretraining_takes_the_fine_tuning_voxels_by_default(tmp_path):
    bench = le.Benchmark(le.parse_args(["--out", str(tmp_path), "--dry_run"]))
    voxels = {p["NAME"]: p for p in bench.pretrain_data_cfg("second")["DATA_PROCESSOR"]}
    assert voxels["transform_points_to_voxels"]["VOXEL_SIZE"] == [0.1, 0.1, 0.1]  # second_tiny.yaml's
    assert voxels["transform_points_to_voxels"]["MAX_NUMBER_OF_VOXELS"] == {"train": 16000, "test": 40000}
    points = {p["NAME"]: p for p in bench.pretrain_data_cfg("pointrcnn")["DATA_PROCESSOR"]}
    assert points["sample_points"]["NUM_POINTS"] == {"train": 4096, "test": 4096}
    own = le.Benchmark(le.parse_args(["--out", str(tmp_path), "--pretrain_voxels", "cfg", "--dry_run"]))
    shipped = yaml.safe_load((REPO / "cfgs" / "trail_models" / "second_tiny_kitti.yaml").read_text())
    # the pre-training cfg's own processors (since the benchmark's choice, second_tiny.yaml's voxels as well)
    assert own.pretrain_data_cfg("second")["DATA_PROCESSOR"] == shipped["DATA_CONFIG"]["DATA_PROCESSOR"]


def test_the_shipped_tiny_pretraining_cfg_is_the_benchmarks_in_domain_one(tmp_path):
    """cfgs/trail_models/second_tiny_kitti.yaml is what the driver pre-trains in-domain with `--views
    heading_kept` (its per-view keys since 2026-12-24) and its default voxels: the campaign's `trail` init, which
    `bash scripts/quickstart.sh` with QUICKSTART_PRETRAIN=1 runs."""
    from easydict import EasyDict
    from pcdet_trail.config import cfg_from_yaml_file

    bench = le.Benchmark(le.parse_args(["--out", str(tmp_path), "--dry_run", "--pretrain_data", "kitti", "--views",
                                        "heading_kept"]))
    made = le._plain(cfg_from_yaml_file(str(bench.pretrain_cfg("second")), EasyDict()))
    shipped = le._plain(cfg_from_yaml_file(str(REPO / "cfgs" / "trail_models" / "second_tiny_kitti.yaml"),
                                           EasyDict()))
    made.pop("_BASE_CONFIG_"), shipped.pop("_BASE_CONFIG_")
    assert made == shipped


def test_pretraining_sets_alignment_and_views(tmp_path):
    """Waymo -> KITTI: SHIFT_COOR lowers Waymo's road (z = 0) to KITTI's -1.73 m by default (`--align range` keeps
    the earlier z-range shift instead); `--pretrain_data kitti` pre-trains in-domain; `--views translate` replaces
    the per-view flips / rotation / scaling by a shift."""
    def data_cfg(*argv):
        return le.Benchmark(le.parse_args(["--out", str(tmp_path), "--dry_run", *argv])).pretrain_data_cfg("second")

    aligned = data_cfg()
    assert aligned["SHIFT_COOR"] == [0.0, 0.0, -1.73] and aligned["POINT_CLOUD_RANGE"][2::3] == [-3, 1]
    assert aligned["_BASE_CONFIG_"].endswith("waymo_dataset.yaml")
    ranged = data_cfg("--align", "range")
    assert "SHIFT_COOR" not in ranged and ranged["POINT_CLOUD_RANGE"][2::3] == pytest.approx([-1.3, 2.7])
    indomain = data_cfg("--pretrain_data", "kitti")
    assert indomain["_BASE_CONFIG_"].endswith("kitti_dataset.yaml") and "SHIFT_COOR" not in indomain
    shifted = aligned["TRAIL_VIEWS"]["VIEW_AUG"]  # the default: --views translate
    assert shifted["ROT_RANGE"] == [0.0, 0.0] and shifted["SCALE_RANGE"] == [1.0, 1.0] and not shifted["FLIP_X"]
    assert shifted["TRANSLATE_STD"] == [2.0, 2.0, 0.2] and shifted["MAX_POINTS"] == 20000  # the rest kept
    assert data_cfg("--views", "translate")["TRAIL_VIEWS"]["VIEW_AUG"] == shifted
    paper = data_cfg("--views", "paper")["TRAIL_VIEWS"]["VIEW_AUG"]
    assert paper["ROT_RANGE"] == pytest.approx([-3.14159265, 3.14159265]) and paper["SCALE_RANGE"] == [0.5, 1.5]
    assert paper["FLIP_X"] and paper["FLIP_Y"] and "TRANSLATE_STD" not in paper  # as the earlier rows ran
    assert paper["DROPOUT"] == shifted["DROPOUT"] and paper["MAX_POINTS"] == 20000
    mild = data_cfg("--views", "mild")["TRAIL_VIEWS"]["VIEW_AUG"]  # the view-strength diagnostic's middle points
    assert mild["ROT_RANGE"] == pytest.approx([-0.39269908, 0.39269908]) and mild["SCALE_RANGE"] == [0.9, 1.1]
    assert not mild["FLIP_X"] and mild["TRANSLATE_STD"] == [2.0, 2.0, 0.2] and mild["DROPOUT"] == shifted["DROPOUT"]
    dropped = data_cfg("--views", "translate_drop")["TRAIL_VIEWS"]["VIEW_AUG"]
    assert dropped == {**shifted, "DROPOUT": 0.5} and shifted["DROPOUT"] == 0.1
    bench = le.Benchmark(le.parse_args(["--out", str(tmp_path), "--dry_run", "--pretrain_data", "kitti"]))
    assert bench.pretrain_root.name == "sim_kitti_unlabeled" and bench.pretrain_cfg("second").name == \
        "second_trail_kitti.yaml"


def test_a_pretraining_made_with_other_views_is_not_reused(tmp_path):
    import yaml

    own = le.Benchmark(le.parse_args(["--out", str(tmp_path), "--views", "paper", "--dry_run"]))
    run_dir = tmp_path / "runs" / "second" / "pretrain_trail"
    (run_dir / "ckpt").mkdir(parents=True)
    (run_dir / "ckpt" / f"checkpoint_epoch_{own.sizes.pretrain_epochs}.pth").write_bytes(b"x")
    cfg = yaml.safe_load(own.pretrain_cfg("second").read_text())
    (run_dir / "second_trail_waymo.yaml").write_text(yaml.safe_dump(cfg))  # what train.py keeps of its cfg
    assert own.pretrain("second", "trail").name == f"checkpoint_epoch_{own.sizes.pretrain_epochs}.pth"
    default = le.Benchmark(le.parse_args(["--out", str(tmp_path), "--dry_run"]))
    with pytest.raises(SystemExit, match="pre-trained with another DATA_CONFIG"):
        default.pretrain("second", "trail")


def test_parallel_pretrainings_write_their_shared_cfg_safely(tmp_path):
    """Two pre-training variants of a detector start together (--jobs 2) and both write its cfg file."""
    import yaml
    from concurrent.futures import ThreadPoolExecutor

    bench = le.Benchmark(le.parse_args(["--out", str(tmp_path), "--jobs", "2", "--dry_run"]))
    with ThreadPoolExecutor(max_workers=8) as pool:
        paths = list(pool.map(lambda _: bench.pretrain_cfg("second"), range(16)))
    assert len(set(paths)) == 1
    cfg = yaml.safe_load(paths[0].read_text())
    assert cfg["DATA_CONFIG"] == bench.pretrain_data_cfg("second")
    assert sorted(p.name for p in paths[0].parent.iterdir()) == ["second_trail_waymo.yaml"]  # no temp files left


def test_backbone_lr_scale_fine_tunes_the_pretrained_modules_slower_in_their_own_folders(tmp_path, monkeypatch):
    import torch

    ckpt = tmp_path / "pretrain.pth"
    torch.save({"model_state": {"backbone_3d.conv.weight": torch.zeros(1),
                                "backbone_2d.blocks.0.weight": torch.zeros(1),
                                "trail_head.proj.weight": torch.zeros(1), "global_step": torch.zeros(1)}}, ckpt)
    assert le.pretrained_modules(ckpt) == ["backbone_3d", "backbone_2d"]
    bench = le.Benchmark(le.parse_args(["--out", str(tmp_path / "le"), "--backbone_lr_scale", "0.1", "--dry_run"]))
    monkeypatch.setattr(bench, "pretrain", lambda detector, variant: ckpt)
    commands = []

    def fake_run(cmd, log_file, threads=None):
        commands.append([str(c) for c in cmd])
        result = Path(log_file).parent / "eval" / "eval_with_train" / f"epoch_{bench.sizes.finetune_epochs_for(0.2)}"
        (result / "val").mkdir(parents=True)
        (result / "val" / "result.txt").write_text("1.0")

    monkeypatch.setattr(le, "_run", fake_run)
    trail = bench.finetune("second", "trail", 0.2, 0)
    scratch = bench.finetune("second", "scratch", 0.2, 0)
    assert "finetune_trail_lrs0.1_r20_s0" in str(trail) and "finetune_scratch_r20_s0" in str(scratch)
    trail_cmd, scratch_cmd = commands
    at = trail_cmd.index("OPTIMIZATION.LR_SCALE")
    assert trail_cmd[at + 1] == "backbone_3d:0.1,backbone_2d:0.1" and "--pretrained_model" in trail_cmd
    assert "OPTIMIZATION.LR_SCALE" not in scratch_cmd  # nothing pre-trained to protect
    unscaled = le.Benchmark(le.parse_args(["--out", str(tmp_path / "le"), "--dry_run"]))
    assert unscaled.finetune_dir("second", "trail", 0.2, 0).name == "finetune_trail_r20_s0"
    with pytest.raises(SystemExit):
        le.parse_args(["--backbone_lr_scale", "-1"])


def test_scale_scratch_freezes_the_same_modules_of_scratch_in_its_own_folder(tmp_path, monkeypatch):
    """--backbone_lr_scale 0 --scale_scratch: the frozen-backbone control, a random backbone frozen like the
    pre-trained one (the modules a TraIL-Det checkpoint holds); --variants restricts the main variants."""
    import torch

    ckpt = tmp_path / "pretrain.pth"
    torch.save({"model_state": {"backbone_3d.conv.weight": torch.zeros(1),
                                "backbone_2d.blocks.0.weight": torch.zeros(1)}}, ckpt)
    argv = ["--out", str(tmp_path / "le"), "--backbone_lr_scale", "0", "--scale_scratch", "--variants", "scratch",
            "trail", "--ablations", "--seeds", "0", "--ratios", "0.2", "--dry_run"]
    bench = le.Benchmark(le.parse_args(argv))
    assert bench.finetune_runs("second") == [("scratch", 0.2, 0), ("trail", 0.2, 0)]
    pretrained = []
    monkeypatch.setattr(bench, "pretrain", lambda detector, variant: pretrained.append(variant) or ckpt)
    commands = []

    def fake_run(cmd, log_file, threads=None):
        commands.append([str(c) for c in cmd])

    monkeypatch.setattr(le, "_run", fake_run)
    scratch = bench.finetune("second", "scratch", 0.2, 0)
    assert "finetune_scratch_lrs0_r20_s0" in str(scratch) and pretrained == ["trail"]
    cmd = commands[0]
    assert cmd[cmd.index("OPTIMIZATION.LR_SCALE") + 1] == "backbone_3d:0,backbone_2d:0"
    assert "--pretrained_model" not in cmd
    assert bench._plot_suffix() == "_lrs0_all"
    with pytest.raises(SystemExit):
        le.parse_args(["--scale_scratch"])


@pytest.mark.parametrize("detector", sorted(le.DETECTORS))
def test_every_variant_and_view_setting_applies_to_the_shipped_pretraining_cfgs(detector):
    """The driver's --set overrides of each pre-training variant and each --views setting name keys that the
    shipped TraIL-Det cfgs have, with types they accept (train.py refuses an unknown key before training)."""
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file

    pretrain_cfg = REPO / le.DETECTORS[detector][1]
    for name, overrides in le.VARIANTS.items():
        if overrides is None:
            continue
        cfg = cfg_from_list(overrides, cfg_from_yaml_file(pretrain_cfg, EasyDict()))
        for key, value in zip(overrides[0::2], overrides[1::2]):
            node = cfg
            for part in key.split("."):
                node = node[part]
            assert str(node).replace(" ", "").strip("[]") == value, (name, key)  # a list as --set writes it
    for views, keys in le.VIEWS.items():
        cfg = cfg_from_yaml_file(pretrain_cfg, EasyDict())
        view_aug = cfg.DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG
        assert set(keys) <= set(view_aug) | {"TRANSLATE_STD"}, views


def test_an_extra_variant_runs_alone_with_its_overrides(tmp_path):
    """`--variants trail_ball256 --ablations`: that variant's fine-tunes and pre-training only, with the TraIL over up
    to 256 ball points from a pool of every point (DESCRIPTOR.POINTS pool, NSAMPLE, NEIGHBOUR_POOL)."""
    bench = le.Benchmark(le.parse_args(["--out", str(tmp_path), "--dry_run", "--variants", "trail_ball256",
                                        "--ablations", "--ratios", "0.2", "--seeds", "0", "1"]))
    assert bench.finetune_runs("second") == [("trail_ball256", 0.2, 0), ("trail_ball256", 0.2, 1)]
    assert bench.pretrain_variants("second") == ["trail_ball256"]
    sets = le.VARIANTS["trail_ball256"]
    assert dict(zip(sets[::2], sets[1::2])) == {"MODEL.TRAIL.NEIGHBOUR_POOL": "16384",
                                                "MODEL.TRAIL.DESCRIPTOR.POINTS": "pool",
                                                "MODEL.TRAIL.DESCRIPTOR.NSAMPLE": "256"}
    assert le.VARIANTS["trail_slots"] == ["MODEL.TRAIL.DESCRIPTOR.POINTS", "slots"]  # the TraIL before 2026-12-24
    assert "trail_ball256" not in le.parse_args(["--out", str(tmp_path)]).ablations  # not a Table-3 default


UNET_DECODER = {"conv_up_t4", "conv_up_m4", "inv_conv4", "conv_up_t3", "conv_up_m3", "inv_conv3", "conv_up_t2",
                "conv_up_m2", "inv_conv2", "conv_up_t1", "conv_up_m1", "conv5"}


@pytest.mark.parametrize("detector,new_in_backbone", [("parta2", UNET_DECODER), ("centerpoint_2stage", set())])
def test_table2_detectors_of_the_driver_take_secords_pretraining(tmp_path, detector, new_in_backbone):
    """`--detectors parta2` (Part-A2-Anchor tiny) and `centerpoint_2stage` (CenterHead + PV-RCNN stage 2) fine-tune
    from SECOND's pre-training cfg: the driver lists their runs, and the pre-training cfg it writes builds every
    tensor it shares with their backbones at their shapes (Part-A2's UNetV2 also has a decoder, which is new)."""
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_yaml_file
    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.datasets.synthetic import kitti_writer, sensor
    from pcdet_trail.models import build_network

    bench = le.Benchmark(le.parse_args(["--out", str(tmp_path / "out"), "--dry_run", "--detectors", detector,
                                        "--seeds", "0", "--ratios", "0.2", "--pretrain_data", "kitti"]))
    assert [v for v, _, _ in bench.finetune_runs(detector)] == list(le.MAIN_VARIANTS)
    root = tmp_path / "kitti"
    kitti_writer.write_dataset(root, 2, 0, seed=0, lidar=sensor.hdl64e(512), log=lambda *_: None)

    def state(cfg_file):
        cfg = cfg_from_yaml_file(str(cfg_file), EasyDict())
        cfg.DATA_CONFIG.DATA_PATH, cfg.DATA_CONFIG.UNLABELED = str(root), True
        cfg.DATA_CONFIG.DATA_SPLIT = EasyDict({"train": "train", "test": "train"})
        dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                         training=False)
        return build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).state_dict()

    pre, ft = state(bench.pretrain_cfg(detector)), state(REPO / le.DETECTORS[detector][0])
    shared = [k for k in ft if k.startswith(("backbone_3d.", "backbone_2d.")) and k in pre]
    assert len(shared) == 120 and all(pre[k].shape == ft[k].shape for k in shared)
    assert {k.split(".")[1] for k in ft if k.startswith("backbone_3d.") and k not in pre} == new_in_backbone
