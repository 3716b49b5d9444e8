"""The label-efficiency campaign (benchmarks/campaign): protocols, plans, the results store, the statistics, the
report rebuilt from result files, and one real end-to-end campaign at smoke size (train.py, EMA, resume)."""
from __future__ import annotations

import io
import json
import lzma
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.campaign import report, runner, stats  # noqa: E402
from benchmarks.campaign.__main__ import main as campaign_main  # noqa: E402
from benchmarks.campaign.plan import RunSpec, build_plan  # noqa: E402
from benchmarks.campaign.runner import Runner  # noqa: E402
from benchmarks.campaign.protocols import PROTOCOLS, get_protocol  # noqa: E402
from benchmarks.campaign.store import REQUIRED, ResultStore, read_record  # noqa: E402


def test_protocol_schedules_end_on_a_saved_checkpoint():
    for protocol in PROTOCOLS.values():
        for ratio in (0.05, 0.1, 0.2, 0.5, 1.0):
            epochs, interval = protocol.epochs(ratio), protocol.checkpoint_interval(ratio)
            assert epochs % interval == 0  # the last epoch is saved, so train.py evaluates it
            steps = epochs * math.ceil(protocol.labelled_frames(ratio) / protocol.batch)
            assert protocol.finetune_iters <= steps < protocol.finetune_iters + protocol.labelled_frames(ratio)
    v2 = get_protocol("v2")
    assert (v2.val_frames, v2.labelled_frames(0.2), v2.epochs(0.2)) == (200, 40, 20)
    with pytest.raises(SystemExit, match="unknown protocol 'v9'"):
        get_protocol("v9")


def test_instrument_plan_interleaves_controls_and_noise_without_repeats():
    plan = build_plan("instrument", "v2", [0, 1])
    ids = [s.run_id for s in plan]
    assert len(ids) == len(set(ids))
    assert ids[:3] == ["second_scratch_r20_sub0_nui0", "second_supervised_r20_sub0_nui0",
                       "second_random_reseed_r20_sub0_nui0"]
    assert "second_scratch_r20_sub0_nui1" in ids and "second_scratch_r20_sub1_nui0" in ids
    noise = build_plan("noise", "v2", [0, 1, 2])
    assert {(s.subset_seed, s.nuisance_seed) for s in noise} == {(0, 0), (0, 1), (0, 2), (1, 0), (2, 0)}
    with pytest.raises(SystemExit, match="unknown init"):
        build_plan("main", "v2", [0], inits=["nope"])


def _record(spec: RunSpec, final: float, ema: float, cpu: str = "cpu A", flags=None, **ap) -> dict:
    def metrics(v):
        return {"mAP_3d_R40": v, "mAP_3d_R11": v, "ap": {c: {"3d_R40": [v, ap.get(c, v), v]} for c in
                                                         ("Car", "Pedestrian", "Cyclist")}}
    return {"schema": 1, "run_id": spec.run_id, "protocol": spec.protocol, "init": spec.init, "ratio": spec.ratio,
            "subset_seed": spec.subset_seed, "nuisance_seed": spec.nuisance_seed,
            "metrics": {"final": metrics(final), "ema": metrics(ema), "final_pbn": metrics(ema)},
            "command": "python ...",
            "cfg_sha256": "0" * 64, "cpu": cpu, "torch": "2.13.0", "threads": 1, "wall_s": 1.0,
            **({"cpu_flags": flags} if flags is not None else {})}


def test_run_logged_measures_the_commands_own_cpu_time_and_peak_memory(tmp_path):
    """The cost of one child (`os.wait4`): its CPU seconds and peak resident memory, not the driver's."""
    cmd = [sys.executable, "-c", "import time; b = bytearray(300 << 20); t = time.process_time()\n"
           "while time.process_time() - t < 0.3: pass"]
    cost = {}
    runner.run_logged(cmd, tmp_path / "log.txt", 1, cost)
    assert cost["max_rss_mb"] > 300 and cost["cpu_s"] >= 0.3 and cost["wall_s"] >= cost["cpu_s"] - 0.05
    assert cost["threads"] == 1
    with pytest.raises(SystemExit, match="command failed \\(exit 3\\)"):
        runner.run_logged([sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "log.txt", 1, {})


def test_store_round_trip_and_clear_errors(tmp_path):
    store = ResultStore(tmp_path)
    spec = RunSpec("v2", "scratch", 0.2, 0, 1)
    assert not store.has(spec)
    path = store.write(spec, _record(spec, 10.0, 11.0))
    assert path == tmp_path / "v2" / "second_scratch_r20_sub0_nui1.json" and store.has(spec)
    assert store.load(spec)["metrics"]["ema"]["mAP_3d_R40"] == 11.0
    assert not list(path.parent.glob("*.tmp"))
    with pytest.raises(ValueError, match="missing cfg_sha256"):
        store.write(spec, {k: v for k, v in _record(spec, 1, 1).items() if k != "cfg_sha256"})
    path.write_text("{not json")
    with pytest.raises(SystemExit, match="second_scratch_r20_sub0_nui1.json is unreadable"):
        read_record(path)


def test_paired_interval_and_power():
    p = stats.paired({0: 3.0, 1: 5.0, 2: 4.0}, {0: 1.0, 1: 2.0, 2: 2.0, 3: 9.0})
    diffs = np.array([2.0, 3.0, 2.0])
    assert p["n"] == 3 and p["above"] == 3 and p["mean"] == pytest.approx(diffs.mean())
    se = diffs.std(ddof=1) / math.sqrt(3)
    assert p["se"] == pytest.approx(se)
    assert p["ci95"][1] - p["mean"] == pytest.approx(4.302653 * se, rel=1e-5)  # t(0.975, 2 dof)
    assert stats.resolvable(1.0, 4) == pytest.approx(1.0)
    assert stats.seeds_needed(4.5, 2.0) == 21
    assert "95 %" in stats.format_paired(p) and stats.paired({0: 1.0}, {1: 2.0}) is None


def test_report_from_result_files(tmp_path):
    store = ResultStore(tmp_path)
    values = {("scratch", 0, 0): 10.0, ("scratch", 0, 1): 12.0, ("scratch", 0, 2): 14.0,  # nuisance std 2
              ("scratch", 1, 0): 10.0, ("scratch", 2, 0): 16.0,
              ("scratch", 1, 1): 11.0, ("scratch", 2, 2): 13.0,
              ("supervised", 0, 0): 20.0, ("supervised", 1, 1): 21.0, ("supervised", 2, 2): 23.0,
              ("random_reseed", 0, 0): 10.5, ("random_reseed", 1, 1): 10.5, ("random_reseed", 2, 2): 13.5}
    for (init, sub, nui), v in values.items():
        spec = RunSpec("v2", init, 0.2, sub, nui)
        record = _record(spec, v - 1.0, v)
        if init == "random_reseed" and sub < 2:  # posthoc --paired_bootstrap on two of the three pairs
            record["metrics"]["final_pbn"]["bootstrap_vs_scratch"] = {"replicates": 10, "std": 0.3 + 0.2 * sub}
        if init == "supervised":  # one init made once: every run carries the same cost
            record["init_cost"] = {"wall_s": 160.0, "cpu_s": 150.0, "max_rss_mb": 901.2, "threads": 1}
            record["init_checkpoint"] = {"file": "b.pth", "sha256": "ab"[min(sub, 1)]}  # made on two machines
        store.write(spec, record)
    text = report.build(store, "v2")
    # the val frames' part of the paired std: root mean square of 0.3 and 0.5, 0.17 / 0.577^2 = 51 %
    assert "a bootstrap std of 0.41 (the paired difference re-scored on resampled val frames, 2 pairs), 51 %" in text
    assert "| val frames (bootstrap of the paired difference re-seeded random − scratch" in text
    for init, v in (("scratch", 30.0), ("random_reseed", 30.5)):  # one pair at 100 % of the labels
        spec = RunSpec("v2", init, 1.0, 0, 0)
        store.write(spec, _record(spec, v, v))
    at_100 = report.build(store, "v2")
    assert "- at 100% of the labels, last-epoch weights, precise BN: one pair between scratch and the re-seeded " \
           "random init (n=1; differences +0.50)." in at_100
    assert "paired std **0.58** mAP between scratch" in at_100  # the 20 % statement is unchanged
    for init in ("scratch", "random_reseed"):
        (tmp_path / "v2" / f"{RunSpec('v2', init, 1.0, 0, 0).run_id}.json").unlink()
    assert "the protocol's read-out: last-epoch weights, precise BN" in text
    nuisance_row = next(line for line in text.splitlines() if line.startswith("| nuisance seed (subset 0), weight"))
    assert "| 3 | 12.00 | **2.00** |" in nuisance_row
    subset_row = next(line for line in text.splitlines() if line.startswith("| labelled subset (nuisance 0), weight"))
    assert "**3.46**" in subset_row  # std of 10, 10, 16
    # negative control - scratch: +0.5, -0.5, +0.5 -> paired std 0.577
    assert "paired std **0.58** mAP" in text
    # supervised - scratch = +10 on average; the negative control recovers 1/6 / 10 of it
    sup = next(line for line in text.splitlines() if line.startswith("| Positive control"))
    assert "+10.00" in sup and "| 100 % |" in sup
    assert sup.endswith("| 2.5 CPU-min, 901 MB peak (1 thread) |")  # the pre-training cost, in the same table
    assert report.init_cost_cell([{"init_cost": {"cpu_s": 60.0, "max_rss_mb": 10.0, "threads": 1,
                                                 "resumed": True}}]) == "1.0 CPU-min, 10 MB peak " \
                                                                       "(1 thread, resumed: its last part only)"
    neg = next(line for line in text.splitlines() if line.startswith("| Negative control"))
    assert "| 2 % |" in neg and neg.endswith("| — |")  # a random init costs nothing to make
    assert "against the schedule" not in text  # one schedule length only so far
    for seed, v in ((0, 8.0), (1, 9.0)):
        spec = RunSpec("v2_s200", "scratch", 0.2, seed, seed)
        store.write(spec, _record(spec, v, v))
    schedule = report.build(store, "v2").split("against the schedule")[1]
    assert "| 200 | 8.50 | 0.71 | 2 (seeds 0, 1) |" in schedule and "| 400 | 11.33 |" in schedule
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n| h |\n|---|\n{report.README_BEGIN}\n| stale |\n{report.README_END}\nafter\n"
                      f"{report.METHODS_BEGIN}\n| old method |\n{report.METHODS_END}\n")
    assert report.update_readme(readme, store, "v2")
    body = readme.read_text()
    assert "| stale |" not in body and "| old method |" not in body and body.startswith("# x\n")
    methods = body.split(report.METHODS_BEGIN)[1].split(report.METHODS_END)[0].strip().splitlines()
    assert len(methods) == len(report.METHODS)  # every method has its row, measured or not
    sup_method = next(line for line in methods if line.startswith("| Positive control"))
    assert "| 21.33 ± 1.53 |" in sup_method and sup_method.endswith("| 3 (2 pre-trainings) | 2.5 CPU-min, 901 MB peak (1 thread) |")
    trail_method = next(line for line in methods if line.startswith("| TraIL-Det |"))
    assert "| not run yet |" in trail_method and "`cfgs/trail_models/second_tiny_kitti.yaml`" in trail_method
    assert "| Positive control: backbone trained with labels | 21.33 ± 1.53 | +10.00 ± " in body
    sup_row = next(line for line in body.splitlines() if line.startswith("| Positive control"))
    assert sup_row.endswith(" runs) | — | 3 |")  # unpaired to the null pool, on Car AP over IoU (no curves), N
    bench = tmp_path / "BENCHMARKS.md"
    bench.write_text(f"# B\nprose\n{report.REPORT_BEGIN}\nold table\n{report.REPORT_END}\nmore prose\n")
    assert report.update_benchmarks_md(bench, store, "v2")
    body = bench.read_text()
    assert "old table" not in body and "#### Protocol v2" in body and body.endswith("more prose\n")
    assert not report.update_benchmarks_md(readme, store, "v2")  # no report markers in it
    assert report.report_markers("v2") == (report.REPORT_BEGIN, report.REPORT_END)
    assert not report.update_benchmarks_md(bench, store, "v2_s200")  # each protocol has its own markers
    png = report.plot(store, "v2", tmp_path / "plot.png")
    assert png.stat().st_size > 1000


@pytest.mark.slow
def test_smoke_campaign_end_to_end_and_resume(tmp_path, capsys):
    """Three real runs (scratch and both controls) through train.py at smoke size, then a second invocation that
    finds every result file and trains nothing."""
    work, results = tmp_path / "work", tmp_path / "results"
    args = ["run", "--protocol", "smoke", "--plan", "controls", "--seeds", "0", "--jobs", "2", "--work", str(work),
            "--results", str(results), "--bootstrap", "2"]
    assert campaign_main(args) == 0
    files = sorted((results / "smoke").glob("*.json"))
    assert [f.stem for f in files] == ["second_random_reseed_r20_sub0_nui0", "second_scratch_r20_sub0_nui0",
                                       "second_supervised_r20_sub0_nui0"]
    records = [json.loads(f.read_text()) for f in files]
    for record in records:
        assert set(REQUIRED) <= set(record)
        # the weight average is evaluated too, and both with precise BatchNorm statistics
        assert set(record["metrics"]) == {"final", "ema", "final_pbn", "ema_pbn"}
        assert record["metrics"]["final"]["bootstrap"]["replicates"] == 2
        curves = record["metrics"]["final_pbn"]["ap_by_iou"]  # every evaluation scored at each IoU threshold
        assert len(curves["3d"]["Car"]) == len(curves["thresholds"]) == 19
        errors = record["metrics"]["final_pbn"]["car_errors"]  # and where its Car boxes go wrong
        assert errors["gt_cars"] > 0 and 0.0 <= errors["recall_0.5"] <= 1.0
        assert "<work>" in record["command"] and str(work) not in record["command"]
        assert "OPTIMIZATION.EMA_DECAY 0.99" in record["command"]
        assert record["code_version"] == runner.code_version()  # the commit the run trained with
    assert len({r["cfg_sha256"] for r in records}) == 1  # same cfg, the init is an argument
    assert records[0]["init_checkpoint"]["sha256"] != records[2]["init_checkpoint"]["sha256"]
    ema_ckpt = work / "runs" / "smoke" / "second_scratch_r20_sub0_nui0" / "ema" / "checkpoint_epoch_4.pth"
    assert ema_ckpt.is_file()
    capsys.readouterr()
    mtimes = [f.stat().st_mtime for f in files]
    assert campaign_main(args) == 0
    out = capsys.readouterr().out
    assert "0 runs to go; float32 (protocol smoke; this CPU has" in out  # which arithmetic, and why
    assert [f.stat().st_mtime for f in files] == mtimes

    # post hoc: the mean of the last 2 checkpoints' evaluations, added to the records (nothing else changes)
    assert campaign_main(["posthoc", "--protocol", "smoke", "--work", str(work), "--results", str(results),
                          "--last_k", "2"]) == 0
    after = json.loads(files[1].read_text())
    assert after["metrics"]["last2"]["epochs"] == [3, 4]
    per_epoch = after["metrics"]["last2"]["per_epoch"]
    assert per_epoch[-1] == after["metrics"]["final"]["mAP_3d_R40"]
    assert after["metrics"]["last2"]["mAP_3d_R40"] == pytest.approx(sum(per_epoch) / 2)
    assert {k: v for k, v in after.items() if k != "metrics"} == {k: v for k, v in records[1].items()
                                                                 if k != "metrics"}

    # post hoc: the val-frame bootstrap of each paired difference to scratch (both runs on the same resampled frames)
    assert campaign_main(["posthoc", "--protocol", "smoke", "--work", str(work), "--results", str(results),
                          "--paired_bootstrap", "3"]) == 0
    reseed, scratch = (json.loads(f.read_text()) for f in (files[0], files[1]))
    assert reseed["metrics"]["final"]["bootstrap_vs_scratch"]["replicates"] == 3
    assert "bootstrap_vs_scratch" not in scratch["metrics"]["final"]  # scratch has no partner but itself
    pkl = work / "runs" / "smoke" / "second_scratch_r20_sub0_nui0" / "eval" / "eval_with_train" / "epoch_4" / "val" / \
        "result.pkl"
    smoke = get_protocol("smoke")
    data = Runner(smoke, work, ResultStore(results)).data_for(smoke.sim_seed, smoke.kitti_frames)
    itself = stats.paired_val_bootstrap(pkl, pkl, data, 3)
    assert itself["std"] == 0.0  # a run against itself: no val noise
    assert itself["corr"] is None or itself["corr"] == pytest.approx(1.0)  # never NaN in a result file


@pytest.mark.slow
def test_smoke_self_supervised_init_is_made_once_and_fingerprinted(tmp_path, monkeypatch):
    """A TraIL-Det init: pre-trained through train.py (TrailPretrain, no labels), its backbone fine-tuned; the
    result records the pre-training cfg's fingerprint, and a changed cfg refuses the stale result."""
    from benchmarks.campaign import inits

    work, results = tmp_path / "work", tmp_path / "results"
    args = ["run", "--protocol", "smoke", "--plan", "main", "--inits", "trail", "--ratios", "0.2", "--seeds", "0",
            "--jobs", "1", "--work", str(work), "--results", str(results)]
    assert campaign_main(args) == 0
    record = json.loads((results / "smoke" / "second_trail_r20_sub0_nui0.json").read_text())
    fingerprint = record["init_fingerprint"]
    assert len(fingerprint) == 64
    made = sorted((work / "inits").glob("trail_s7_8_i4_*"))
    assert [p.name for p in made] == [f"trail_s7_8_i4_{fingerprint[:10]}"]
    assert record["init_checkpoint"]["file"] == f"<work>/inits/{made[0].name}/backbone.pth"
    state = torch.load(made[0] / "backbone.pth", map_location="cpu", weights_only=False)["model_state"]
    assert {k.split(".")[0] for k in state} == {"backbone_3d", "backbone_2d"}
    assert "TrailPretrain" in (made[0] / "run.log").read_text()  # the self-supervised detector was trained
    cost = json.loads((made[0] / inits.COST_FILE).read_text())  # what the pre-training cost, in the same run
    assert cost["cpu_s"] > 0 and cost["max_rss_mb"] > 100 and cost["threads"] == 1 and not cost["resumed"]
    assert record["init_cost"] == cost
    # ProposalContrast's variant of the same cfg is another pre-training
    maker = inits.InitMaker(work, get_protocol("smoke"), lambda s, f: work, lambda *a: 0.0)
    assert maker.fingerprint("proposalcontrast") != fingerprint and maker.fingerprint("scratch") is None

    # its model zoo entry: the same tensors, a card with the recipe and the paired figures of the result files
    from benchmarks.campaign import zoo

    spec = RunSpec("smoke", "scratch", 0.2, 0, 0)
    scratch = {**record, "run_id": spec.run_id, "init": "scratch", "init_fingerprint": None}
    scratch["metrics"] = {w: {**m, "mAP_3d_R40": m["mAP_3d_R40"] - 2.0} for w, m in record["metrics"].items()}
    ResultStore(results).write(spec, scratch)
    card = zoo.make_entry("smoke", "trail", work, results, tmp_path / "zoo" / "entry.pth.xz", None)
    exported = torch.load(io.BytesIO(lzma.open(tmp_path / "zoo" / "entry.pth.xz").read()), map_location="cpu",
                          weights_only=False)["model_state"]
    assert set(exported) == set(state) and all(torch.equal(exported[k], state[k]) for k in state)
    assert card["pretraining"]["fingerprint"] == fingerprint and card["pretraining"]["steps"] == 4
    assert card["pretraining"]["cost"] == cost  # what making it cost, measured around its training
    assert card["made_by"][1].startswith("OMP_NUM_THREADS=1 ") and "--seeded_train 0" in card["made_by"][1]
    assert card["benchmark"]["per_seed"]["0"]["trail"] - card["benchmark"]["per_seed"]["0"]["scratch"] == \
        pytest.approx(2.0, abs=0.011)
    # against the null pool, unpaired (one run each: the distance of the means, no interval); paired beside it
    assert card["benchmark"]["gain"] == "+2.00 (1 vs 1 runs, no interval)" and not card["benchmark"]["established"]
    assert card["benchmark"]["paired_gain"] == "+2.00 (n=1)" and card["benchmark"]["runs"] == 1
    assert card["benchmark"]["pretrainings"] == 1 and card["benchmark"]["runs_of_this_file"] == 1
    assert card["benchmark"]["finetune"]["precision"] == get_protocol("smoke").precision
    assert any(line.startswith("TraIL-Det − the null pool") and "no gain is established" in line
               for line in card["summary"])

    real_sets = inits.pretrain_sets
    monkeypatch.setattr(inits, "pretrain_sets", lambda init: real_sets(init) + ["MODEL.TRAIL.DESCRIPTOR.K", "5"])
    with pytest.raises(SystemExit, match="another cfg"):
        campaign_main(args)


def test_peer_inits_pretrain_their_own_cfg_as_trail_does():
    """The peer methods are campaign inits: their own cfg, no TraIL overrides, the same frames / steps / batch as
    `trail`, and a fingerprint of their own."""
    from benchmarks.campaign import inits

    protocol = get_protocol("v2")
    trail = inits.pretrain_train_args(protocol, "trail", Path("data"), Path("out"))
    for init in ("pointcontrast", "depthcontrast", "occupancy_mae"):
        args = inits.pretrain_train_args(protocol, init, Path("data"), Path("out"))
        assert args[args.index("--cfg_file") + 1] == inits.PRETRAIN_CFGS[init] and (REPO / inits.PRETRAIN_CFGS[init]).is_file()
        assert args[args.index("--set"):] == ["--set", "DATA_CONFIG.DATA_PATH", "data"]
        strip = lambda a: [x for i, x in enumerate(a) if i != a.index("--cfg_file") + 1 and x != "--set"  # noqa: E731
                           and i < a.index("--set")]
        assert strip(args) == strip(trail)
    maker = inits.InitMaker(Path("w"), protocol, lambda s, f: Path("w"), lambda *a: 0.0)
    prints = {maker.fingerprint(i) for i in inits.PRETRAINED_INITS}
    assert len(prints) == len(inits.PRETRAINED_INITS)


@pytest.mark.slow
def test_smoke_occupancy_mae_init_transfers_its_3d_backbone(tmp_path):
    """A peer init end to end: Occupancy-MAE pre-trained through train.py, only its backbone_3d exported (the
    release trains no BEV backbone), fine-tuned from it."""
    work, results = tmp_path / "work", tmp_path / "results"
    args = ["run", "--protocol", "smoke", "--plan", "main", "--inits", "occupancy_mae", "--ratios", "0.2", "--seeds",
            "0", "--jobs", "1", "--work", str(work), "--results", str(results)]
    assert campaign_main(args) == 0
    record = json.loads((results / "smoke" / "second_occupancy_mae_r20_sub0_nui0.json").read_text())
    made = sorted((work / "inits").glob("occupancy_mae_s7_8_i4_*"))
    assert len(made) == 1 and record["init_fingerprint"].startswith(made[0].name.rsplit("_", 1)[1])
    state = torch.load(made[0] / "backbone.pth", map_location="cpu", weights_only=False)["model_state"]
    assert {k.split(".")[0] for k in state} == {"backbone_3d"}
    assert "OccupancyMAEPretrain" in (made[0] / "run.log").read_text()


def test_pairs_span_one_machine_only(tmp_path):
    """One CPU model name covers VMs with and without AVX-512: a seed's pair is kept only when both runs share the
    model and the ISA, and the tables say how many pairs were left out."""
    store = ResultStore(tmp_path)
    avx2, avx512 = ["avx2"], ["avx2", "avx512_bf16", "avx512f"]
    runs = [("scratch", 0, 10.0, avx2), ("random_reseed", 0, 11.0, avx2),
            ("scratch", 1, 12.0, avx2), ("random_reseed", 1, 30.0, avx512),  # a cross-machine pair: left out
            ("scratch", 2, 14.0, avx512), ("random_reseed", 2, 13.0, avx512)]
    for init, seed, v, flags in runs:
        spec = RunSpec("v2", init, 0.2, seed, seed)
        store.write(spec, _record(spec, v, v, cpu="AMD EPYC", flags=flags))
    records = store.records("v2")
    assert report.machine(records[0]) in ("AMD EPYC [avx2]", "AMD EPYC [avx512_bf16]")
    assert report.machines(records) == "AMD EPYC [avx2], AMD EPYC [avx512_bf16]"
    assert report.machine({"cpu": "old"}) == "old"  # records written before cpu_flags existed
    p = report.paired_runs(report.select(records, "random_reseed", 0.2), report.select(records, "scratch", 0.2),
                           "final_pbn")
    assert p["n"] == 2 and p["cross_machine"] == 1 and p["mean"] == pytest.approx(0.0)  # +1 and -1
    assert "1 pair across machines left out" in report.format_pair(p)
    text = report.build(store, "v2")
    assert "paired std **1.41** mAP" in text and "each pair on one machine" in text
    neg = next(line for line in text.splitlines() if line.startswith("| Negative control"))
    assert "(n=2, above in 1) (1 pair across machines left out)" in neg
    only_cross = report.paired_runs(report.select(records, "random_reseed", 0.2)[1:2],
                                    report.select(records, "scratch", 0.2), "final_pbn")
    assert only_cross["n"] == 0 and report.format_pair(only_cross).startswith("n/a (1 pair")


def test_precision_table_pairs_bf16_with_float32(tmp_path):
    """v2_s800_bf16 is v2_s800 plus OPTIMIZATION.USE_AMP; the v2_s800 report pairs its runs with it by seed."""
    from benchmarks.campaign.protocols import PRECISION_SIBLING

    assert PRECISION_SIBLING["v2_s800"] == "v2_s800_bf16"
    bf16 = get_protocol("v2_s800_bf16")
    assert bf16.finetune_sets == ("OPTIMIZATION.USE_AMP", "True")
    assert {k: v for k, v in bf16.as_dict().items() if k not in ("name", "summary", "finetune_sets")} == \
        {k: v for k, v in get_protocol("v2_s800").as_dict().items() if k not in ("name", "summary", "finetune_sets")}
    store = ResultStore(tmp_path)
    assert report.precision_table(store, "v2_s800") == []
    for protocol, init, seed, v, wall in (("v2_s800", "scratch", 0, 80.0, 900.0), ("v2_s800", "scratch", 1, 78.0, 900.0),
                                          ("v2_s800", "scratch", 2, 70.0, 5000.0),  # no bf16 partner: not timed
                                          ("v2_s800", "scratch_jitter", 1, 81.0, 900.0),
                                          ("v2_s800_bf16", "scratch", 0, 79.0, 600.0),
                                          ("v2_s800_bf16", "scratch", 1, 78.5, 600.0)):
        spec = RunSpec(protocol, init, 0.2, seed, seed)
        record = _record(spec, v, v)
        record["wall_s"] = wall
        store.write(spec, record)
    table = "\n".join(report.precision_table(store, "v2_s800"))
    assert "| Scratch | -0.25 ± 0.75 SE" in table and "(n=2, above in 1)" in table
    assert "| 0.79 | 1.50x |" in table  # rms of (-1, +0.5); wall time over the same two pairs
    assert "a 1e-6 nudge of scratch's init moves a float32 run by 3.00 (rms, n=1)" in table
    # the null pools unpaired: bf16 (79.0, 78.5) against float32's scratch + nudge (80, 78, 70, 81)
    assert "| the null pools (scratch, its 1e-6 nudge, re-seeded; unpaired, Welch) | +1.50 ± 2.51 SE" in table, table
    assert "(2 vs 4 runs) | — | — |" in table
    assert "bf16 (`v2_s800_bf16`)" in report.build(store, "v2_s800")


def test_partial_inits_keep_one_module_of_their_parent(tmp_path, monkeypatch):
    """trail_3d / trail_2d: the parent's backbone file cut to one module, fingerprinted as the parent."""
    from benchmarks.campaign import inits

    parent = tmp_path / "trail_backbone.pth"
    state = {"backbone_3d.conv_input.0.weight": torch.ones(2, 3), "backbone_2d.blocks.0.1.weight": torch.zeros(4),
             "dense_head.conv_cls.weight": torch.ones(1)}
    inits.write_backbone(state, parent, {"epoch": 3, "it": 30})
    maker = inits.InitMaker(tmp_path / "work", get_protocol("smoke"), lambda s, f: tmp_path, lambda *a: 0.0)
    monkeypatch.setattr(maker, "pretrained", lambda init: parent if init == "trail" else None)
    assert maker.fingerprint("trail_3d") == maker.fingerprint("trail_2d") == maker.fingerprint("trail")
    for init, kept in (("trail_3d", "backbone_3d.conv_input.0.weight"), ("trail_2d", "backbone_2d.blocks.0.1.weight")):
        path = maker.make(RunSpec("smoke", init, 0.2, 0, 0))
        assert path.parent.name == maker.pretrained_dir("trail").name + "_" + init.replace("trail_", "backbone_")
        loaded = torch.load(path, map_location="cpu", weights_only=False)
        assert list(loaded["model_state"]) == [kept] and loaded["epoch"] == 3
        assert maker.make(RunSpec("smoke", init, 0.2, 1, 1)) == path  # made once
    assert {"trail_3d", "trail_2d"} <= set(report.LABELS)


def test_renormed_init_has_scratchs_norms_and_computes_the_same_function_in_training(tmp_path, monkeypatch):
    """trail_renorm: each conv weight at the norm of scratch's own init; a conv feeding BatchNorm (batch statistics)
    gives the same output, so only the optimizer's relative step changes."""
    from benchmarks.campaign import inits

    torch.manual_seed(0)
    block = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, bias=False), torch.nn.BatchNorm2d(4)).train()
    pretrained = {f"backbone_2d.blocks.0.{k}": v * (3.0 if k == "0.weight" else 1.0)
                  for k, v in block.state_dict().items()}
    pretrained["dense_head.conv_cls.weight"] = torch.ones(2, 2)  # not transferred: left out of the file
    reference = {k: torch.randn_like(v) if v.dim() >= 2 else v for k, v in pretrained.items()}
    out = inits.renormed_state(pretrained, reference)
    key = "backbone_2d.blocks.0.0.weight"
    assert torch.allclose(out[key].norm(), reference[key].norm())
    assert torch.equal(out["backbone_2d.blocks.0.1.bias"], pretrained["backbone_2d.blocks.0.1.bias"])
    assert torch.equal(out["dense_head.conv_cls.weight"], pretrained["dense_head.conv_cls.weight"])
    x = torch.randn(2, 3, 8, 8)
    outputs = []
    for state in (pretrained, out):
        block.load_state_dict({k.split("blocks.0.")[1]: v for k, v in state.items() if "blocks.0." in k})
        outputs.append(block(x))
    assert torch.allclose(outputs[0], outputs[1], atol=1e-4)
    # the maker: one file per nuisance seed beside the parent's folder, fingerprinted as the parent
    parent = tmp_path / "trail_backbone.pth"
    inits.write_backbone(pretrained, parent, {"epoch": 3, "it": 30})
    maker = inits.InitMaker(tmp_path / "work", get_protocol("smoke"), lambda s, f: tmp_path, lambda *a: 0.0)
    monkeypatch.setattr(maker, "pretrained", lambda init: parent if init == "trail" else None)
    monkeypatch.setattr(inits, "random_backbone_state", lambda cfg, data, seed: reference)
    path = maker.make(RunSpec("smoke", "trail_renorm", 0.2, 2, 2))
    assert path.parent.name == maker.pretrained_dir("trail").name + "_renorm2"
    assert maker.fingerprint("trail_renorm") == maker.fingerprint("trail")
    saved = torch.load(path, map_location="cpu", weights_only=False)["model_state"]
    assert torch.allclose(saved[key].norm(), reference[key].norm()) and "dense_head.conv_cls.weight" not in saved
    assert "trail_renorm" in report.LABELS


def test_use_amp_is_a_settable_cfg_key():
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file

    cfg = cfg_from_yaml_file(str(Path(__file__).resolve().parents[1] / "cfgs/kitti_models/second_tiny.yaml"),
                             EasyDict())
    cfg_from_list(["OPTIMIZATION.USE_AMP", "True"], cfg)
    assert cfg.OPTIMIZATION.USE_AMP is True


def test_fit_table_and_train_loss_end(tmp_path):
    """The report's fit of mAP on the training loss at the end (exact for points on a line), and the runner's
    reading of that loss from a run's scalars file (the mean of the last 10 % of the steps)."""
    store = ResultStore(tmp_path)
    for seed, (init, loss) in enumerate([("scratch", 1.0), ("scratch", 1.1), ("trail", 1.2), ("trail", 1.3)]):
        spec = RunSpec("v2", init, 0.2, seed, seed)
        store.write(spec, {**_record(spec, 0.0, 60.0 - 100.0 * (loss - 1.0)), "train_loss_end": loss})
    far = RunSpec("v2", "scratch", 0.05, 9, 9)  # another label ratio is fitted on its own, not pooled
    store.write(far, {**_record(far, 0.0, 90.0), "train_loss_end": 0.5})
    text = report.build(store, "v2")
    assert "20% labels, 4 runs: correlation **-1.00**, -10.0 mAP per +0.1 of loss" in text
    assert "| Scratch | 2 | 1.050 | 55.00 |" in text and "| TraIL-Det | 2 | 1.250 | 35.00 |" in text
    from benchmarks.campaign.runner import Runner

    runner = Runner.__new__(Runner)  # only run_dir is needed: work / runs / protocol / run_id
    runner.work = tmp_path / "work"
    spec = RunSpec("v2", "scratch", 0.2, 0, 0)
    assert runner.train_loss_end(spec) is None
    scalars = runner.run_dir(spec) / "tensorboard" / "scalars.jsonl"
    scalars.parent.mkdir(parents=True)
    scalars.write_text("".join(json.dumps({"tag": "train/loss", "step": i, "value": float(i)}) + "\n"
                               for i in range(20)))
    assert runner.train_loss_end(spec) == pytest.approx(18.5)  # steps 18 and 19


def test_a_protocols_extra_sets_reach_every_fine_tuning():
    """v2_lrs03 = v2 with the backbones at 0.3x the LR (OPTIMIZATION.LR_SCALE), for every init; v2 adds nothing."""
    from benchmarks.campaign.protocols import PROTOCOLS
    from benchmarks.campaign.runner import Runner

    def sets(protocol):
        runner = Runner.__new__(Runner)
        runner.protocol = PROTOCOLS[protocol]
        return runner.finetune_sets(RunSpec(protocol, "trail", 0.2, 1, 1), Path("data"))

    assert sets("v2_lrs03")[-2:] == ["OPTIMIZATION.LR_SCALE", "backbone_3d:0.3,backbone_2d:0.3"]
    assert "OPTIMIZATION.LR_SCALE" not in sets("v2") and sets("v2") == sets("v2_lrs03")[:-2]
    assert PROTOCOLS["v2_lrs03"].finetune_iters == PROTOCOLS["v2"].finetune_iters


def test_repeat_and_own_init_are_bit_identical_at_one_thread(tmp_path):
    """A scratch run repeats bit for bit at one thread, and loading its own initial backbone through
    --pretrained_model (the path every loaded init takes) changes nothing: a gap between a loaded init and scratch
    is then the weights' doing."""
    from benchmarks.campaign import repeat

    rows = repeat.repeat("smoke", tmp_path, steps=4, threads=[1])
    assert rows[0]["steps"] == 4 and rows[0]["bit_identical"], rows
    loaded = repeat.own_init("smoke", tmp_path, steps=4, seed=1)
    assert loaded["bit_identical"], loaded
    assert (tmp_path / "repeat" / "own_init_seed1" / "own_init_loaded" / "run.log").read_text().count(
        "pretrained") >= 1  # the second run did load the file
    # and a different backbone does change the run: the check can fail
    smoke = get_protocol("smoke")
    run = Runner(smoke, tmp_path, ResultStore(tmp_path / "unused"))
    data = run.data_for(smoke.sim_seed, smoke.kitti_frames)
    other_init = repeat.write_backbone(repeat.random_backbone_state(smoke.detector_cfg, data, 7), tmp_path / "b7.pth",
                                       {"epoch": 0, "it": 0})
    other = repeat.short_run(run, RunSpec("smoke", "scratch", 0.2, 1, 1), tmp_path / "other", 4, other_init)
    plain = tmp_path / "repeat" / "own_init_seed1" / "scratch" / "ckpt" / "checkpoint_epoch_4.pth"
    assert repeat.max_weight_difference(other, plain) > 0


def _kitti_cars(shift_x: float = 0.0, frames: int = 20):
    """(gt, dt) KITTI annos: `frames` x 4 easy 4 m cars, each detected once, the detection `shift_x` m along its
    length (3D IoU (4 - shift) / (4 + shift))."""
    def frame(dx, scores):
        xs = np.array([-9.0, -3.0, 3.0, 9.0])
        return {"name": np.array(["Car"] * 4), "truncated": np.zeros(4), "occluded": np.zeros(4),
                "alpha": np.zeros(4), "bbox": np.array([[50 + 300 * s, 100, 150 + 300 * s, 150] for s in range(4)],
                                                       dtype=np.float64),
                "dimensions": np.tile([4.0, 1.5, 1.6], (4, 1)),
                "location": np.stack([xs + dx, np.full(4, 1.65), np.full(4, 20.0)], axis=1),
                "rotation_y": np.zeros(4), "score": np.asarray(scores, dtype=np.float64)}
    gt = [frame(0.0, np.ones(4)) for _ in range(frames)]
    dt = [frame(shift_x, 1.0 - 0.01 * (4 * f + np.arange(4))) for f in range(frames)]
    return gt, dt


def test_ap_by_iou_follows_the_overlap_and_endpoints_read_it():
    from benchmarks.campaign import endpoints

    exact = endpoints.ap_by_iou_of_annos(*_kitti_cars(0.0))
    assert exact["thresholds"][0] == 0.05 and exact["thresholds"][-1] == 0.95
    assert all(v == pytest.approx(100.0) for v in exact["3d"]["Car"]) and exact["3d"]["Car"] == exact["bev"]["Car"]
    shifted = endpoints.ap_by_iou_of_annos(*_kitti_cars(1.2))  # IoU 2.8 / 5.2 = 0.538
    assert [ap for ap in shifted["3d"]["Car"]] == pytest.approx([100.0 if t < 0.538 else 0.0
                                                                 for t in shifted["thresholds"]])
    assert all(v == 0.0 for v in shifted["3d"]["Cyclist"])  # no Cyclist in the set
    m = {"mAP_3d_R40": 50.0, "ap": {"Car": {"3d_R40": [0.0, 40.0, 0.0]}}, "ap_by_iou": shifted}
    # mean over 0.5, 0.55, ..., 0.8: a match at 0.5 only
    assert endpoints.ENDPOINTS["Car 3D AP, mean over IoU 0.5–0.8"](m) == pytest.approx(100.0 / 7)
    assert endpoints.ENDPOINTS["Car 3D AP @0.7"](m) == 40.0 and endpoints.ENDPOINTS["Car 3D AP @0.5"](m) == 100.0
    assert endpoints.ENDPOINTS["Car 3D AP @0.5"]({"mAP_3d_R40": 1.0}) is None  # no curves: no value


def test_endpoint_table_pairs_the_controls_per_endpoint(tmp_path):
    store = ResultStore(tmp_path)
    grid = [0.5, 0.7]
    car = {("scratch", 0): (90.0, 60.0), ("scratch", 1): (92.0, 70.0),
           ("random_reseed", 0): (90.0, 63.0), ("random_reseed", 1): (92.0, 66.0),
           ("supervised", 0): (91.0, 72.0), ("supervised", 1): (93.0, 80.0)}
    for (init, k), (at5, at7) in car.items():
        spec = RunSpec("v2", init, 0.2, k, k)
        record = _record(spec, at7, at7, Car=at7)
        record["metrics"]["final_pbn"]["ap_by_iou"] = {
            "thresholds": grid, "3d": {"Car": [at5, at7], "Pedestrian": [0.0, 0.0], "Cyclist": [0.0, 0.0]},
            "bev": {"Car": [at5, at7], "Pedestrian": [0.0, 0.0], "Cyclist": [0.0, 0.0]}}
        store.write(spec, record)
    text = report.build(store, "v2")
    assert "Which number separates the controls (20% labels" in text
    row = next(line for line in text.splitlines() if line.startswith("| Car 3D AP @0.7 |"))
    # negative control +3 / -4 -> rms 3.54; positive +12 / +10 -> gain 11, 3.11 noise stds
    assert "| 65.00 ± 7.07 (n=2) | +3.0 -4.0 | 3.54 | +12.0 +10.0 | 11.00 | +3.11 |" in row
    row = next(line for line in text.splitlines() if line.startswith("| Car 3D AP @0.5 |"))
    assert "| +0.0 +0.0 | 0.00 | +1.0 +1.0 | 1.00 | n/a |" in row  # zero noise: no ratio
    row = next(line for line in text.splitlines() if line.startswith("| Car 3D AP, mean over IoU 0.5–0.8 |"))
    assert "| 78.00 ± 4.24 (n=2) | +1.5 -2.0 | 1.77 | +6.5 +5.5 | 6.00 | +3.39 |" in row


def test_null_pool_endpoint_table_pools_the_equal_inits_per_endpoint(tmp_path):
    """Per endpoint: the null pool (scratch, its nudge, re-seeded) as mean ± std, what 5 runs against it resolve,
    and each other init against it, unpaired (Welch)."""
    store = ResultStore(tmp_path)
    car = {("scratch", 0): 60.0, ("scratch", 1): 70.0, ("scratch_jitter", 1): 64.0, ("random_reseed", 0): 66.0,
           ("supervised", 0): 72.0, ("supervised", 1): 80.0, ("trail", 0): 61.0}
    for (init, k), at7 in car.items():
        spec = RunSpec("v2", init, 0.2, k, k)
        record = _record(spec, at7, at7, Car=at7)
        record["metrics"]["final_pbn"]["ap_by_iou"] = {  # Car AP over IoU 0.5-0.8 = at7 + 10
            "thresholds": [0.5, 0.7], "3d": {"Car": [at7 + 20.0, at7], "Pedestrian": [0.0, 0.0], "Cyclist": [0.0, 0.0]},
            "bev": {"Car": [at7 + 20.0, at7], "Pedestrian": [0.0, 0.0], "Cyclist": [0.0, 0.0]}}
        store.write(spec, record)
    text = report.build(store, "v2")
    assert "Each endpoint against the null pool (20% labels" in text
    sup = next(r for r in report.readme_rows(store, "v2") if r.startswith("| Positive control"))
    assert sup.endswith("(2 vs 4 runs) | +11.00 ± 4.51 SE, 95 % [-14.36, +36.36] (2 vs 4 runs) | 2 |")  # mAP, Car-IoU
    line = report.car_pool_line(store.records("v2"), "final_pbn")
    assert line.startswith("- on Car 3D AP, mean over IoU 0.5–0.8 (20%, last-epoch weights, precise BN)")
    assert "Positive control: backbone trained with labels +11.00 ± 4.51 SE" in line and "TraIL-Det" not in line
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| endpoint | null pool | resolves |"))
    assert lines[start].endswith("| Positive control: backbone trained with labels − pool | TraIL-Det − pool |")
    row = next(line for line in lines[start:] if line.startswith("| Car 3D AP @0.7 |"))
    # pool 60, 70, 64, 66: mean 65, std 4.163; 2 SE of 5 runs against 4: 2 * 4.163 * sqrt(1/4 + 1/5) = 5.59
    assert row.startswith("| Car 3D AP @0.7 | 65.00 ± 4.16 (n=4) | ±5.59 | +11.00 ± ")
    assert row.endswith("(2 vs 4 runs) | -4.00 (n=1) |")  # one TraIL-Det run: its distance from the pool's mean


def test_car_errors_measure_centre_size_heading_and_recall_of_the_boxes_on_cars(tmp_path):
    """`endpoints.car_errors` on crafted predictions: three cars found 0.6 m off (two of them 10 % larger, one facing
    backwards), a fourth missed, a Pedestrian left out."""
    from benchmarks.campaign import endpoints
    from pcdet_trail.utils.common_utils import atomic_pickle_dump as dump_pickle

    gt = np.array([[10.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0], [20.0, 5.0, -1.0, 4.0, 1.8, 1.5, 0.5],
                   [30.0, -5.0, -1.0, 4.0, 1.8, 1.5, 1.0], [40.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]])
    pred = gt[:3].copy()
    pred[:, 0] += 0.6 * np.cos(pred[:, 6])  # 60 cm along each car's length
    pred[:, 1] += 0.6 * np.sin(pred[:, 6])
    pred[[0, 2], 3:6] *= 1.1  # 10 % larger: IoU 0.63
    pred[1, 6] += np.pi  # facing backwards, IoU untouched (0.74)
    infos = [{"point_cloud": {"lidar_idx": "000000"},
              "annos": {"name": np.array(["Car"] * 4 + ["Pedestrian"]),
                        "gt_boxes_lidar": np.concatenate([gt, [[5.0, 5.0, -1.0, 0.8, 0.6, 1.7, 0.0]]])}}]
    dets = [{"frame_id": "000000", "name": np.array(["Car"] * 4), "score": np.array([0.9, 0.8, 0.7, 0.05]),
             "boxes_lidar": np.concatenate([pred, gt[3:]])}]  # the fourth car's box is below the score threshold
    dump_pickle(infos, tmp_path / "kitti_infos_val.pkl")
    dump_pickle(dets, tmp_path / "result.pkl")
    m = {"car_errors": endpoints.car_errors(tmp_path / "result.pkl", tmp_path)}
    assert m["car_errors"]["gt_cars"] == 4 and m["car_errors"]["matched"] == 3

    def err(name):
        return endpoints.CAR_ERRORS[name](m)
    assert err("Car recall @ IoU 0.5 (%)") == pytest.approx(75.0)
    assert err("Car recall @ IoU 0.7 (%)") == pytest.approx(25.0)  # only the backwards box keeps IoU >= 0.7
    assert err("Car centre error (cm, median of matches)") == pytest.approx(60.0, abs=1e-3)
    assert err("Car size error (% of the size, median)") == pytest.approx(10.0, abs=1e-3)
    assert err("Car heading error (deg, median)") == pytest.approx(0.0, abs=1e-3)
    assert err("Car boxes facing backwards (%)") == pytest.approx(100.0 / 3, abs=1e-3)
    assert endpoints.CAR_ERRORS["Car recall @ IoU 0.5 (%)"]({"mAP_3d_R40": 1.0}) is None  # no breakdown: no value


def test_car_error_table_gives_each_init_against_the_null_pool(tmp_path):
    store = ResultStore(tmp_path)
    centre = {("scratch", 0): 0.20, ("scratch", 1): 0.24, ("random_reseed", 0): 0.22, ("supervised", 0): 0.15,
              ("supervised", 1): 0.17, ("trail", 0): 0.30}
    for (init, k), err in centre.items():
        spec = RunSpec("v2", init, 0.2, k, k)
        record = _record(spec, 50.0, 50.0)
        record["metrics"]["final_pbn"]["car_errors"] = {
            "gt_cars": 100, "recall_0.5": 0.9, "recall_0.7": 0.6, "matched": 90, "centre_err_m": err,
            "size_rel_err": 0.05, "heading_err_deg": 2.0, "flipped_share": 0.01}
        store.write(spec, record)
    text = report.build(store, "v2")
    assert "Where the Car boxes go wrong, against the null pool (20% labels" in text
    row = next(line for line in text.splitlines() if line.startswith("| Car centre error (cm, median of matches) |"))
    # pool 20, 24, 22 cm: mean 22, std 2; the positive control -6, one TraIL-Det run +8
    assert row.startswith("| Car centre error (cm, median of matches) | 22.00 ± 2.00 (n=3) |")
    assert "-6.00 ± " in row and row.endswith("| +8.00 (n=1) |")


def test_scratch_jitter_is_scratchs_own_backbone_nudged_by_rounding_size(tmp_path, monkeypatch):
    """The chaos control: scratch's seeded backbone with weights x (1 + 1e-6 N(0, 1)); buffers and the head untouched,
    one file per nuisance seed, the same nudge every time."""
    from benchmarks.campaign import inits

    gen = torch.Generator().manual_seed(0)
    state = {"backbone_3d.conv_input.0.weight": torch.randn(64, 3, generator=gen),
             "backbone_3d.conv_input.1.running_var": torch.rand(8, generator=gen) + 0.5,
             "backbone_3d.conv_input.1.num_batches_tracked": torch.tensor(0),
             "backbone_2d.blocks.0.1.weight": torch.randn(16, generator=gen),
             "dense_head.conv_cls.weight": torch.randn(4, generator=gen)}
    built = []
    monkeypatch.setattr(inits, "random_backbone_state", lambda cfg, data, seed: built.append(seed) or dict(state))
    maker = inits.InitMaker(tmp_path / "work", get_protocol("smoke"), lambda s, f: tmp_path, lambda *a: 0.0)
    path = maker.make(RunSpec("smoke", "scratch_jitter", 0.2, 5, 3))
    assert built == [3]  # scratch's own build: the run's nuisance seed
    loaded = torch.load(path, map_location="cpu", weights_only=False)["model_state"]
    assert set(loaded) == {k for k in state if not k.startswith("dense_head")}
    for key in ("backbone_3d.conv_input.0.weight", "backbone_2d.blocks.0.1.weight"):
        rel = (loaded[key].double() / state[key].double() - 1.0).abs()
        assert 0 < rel.max() < 1e-5 and rel.mean() > 1e-7, key  # nudged, by about 1e-6
    assert torch.equal(loaded["backbone_3d.conv_input.1.running_var"], state["backbone_3d.conv_input.1.running_var"])
    assert maker.make(RunSpec("smoke", "scratch_jitter", 0.2, 0, 3)) == path and built == [3]  # made once
    again = inits.jittered(state, inits.JITTER_OFFSET + 3)
    assert torch.equal(again["backbone_3d.conv_input.0.weight"], loaded["backbone_3d.conv_input.0.weight"])
    assert "scratch_jitter" in report.LABELS and maker.fingerprint("scratch_jitter") is None


def test_endpoint_table_adds_the_chaos_control_where_it_ran(tmp_path):
    store = ResultStore(tmp_path)
    for init, k, v in (("scratch", 0, 60.0), ("scratch", 1, 70.0), ("random_reseed", 0, 63.0),
                       ("random_reseed", 1, 66.0), ("supervised", 0, 72.0), ("scratch_jitter", 1, 72.0)):
        spec = RunSpec("v2", init, 0.2, k, k)
        store.write(spec, _record(spec, v, v, Car=v))
    text = report.build(store, "v2")
    assert "| endpoint | scratch | negative control − scratch | noise | chaos control − scratch | its rms |" in text
    row = next(line for line in text.splitlines() if line.startswith("| Car 3D AP @0.7 |"))
    assert "| +3.0 -4.0 | 3.54 | +2.0 | 2.00 | +12.0 | 12.00 | +3.39 |" in row
    assert "| Chaos control: scratch's own backbone nudged by 1e-6 |" in text  # its row in the init table
    # the power section's chaos line: +2.0 (seed 1; final_pbn = the ema value here) against the negative
    # control's rms sqrt((3^2 + 4^2) / 2) = 3.54
    assert ("- chaos control at 20%, last-epoch weights, precise BN: scratch's own backbone nudged by 1e-6 (relative) "
            "moves a run by +2.00 mAP (n=1; root mean square 2.00, against 3.54 for the re-seeded random backbone "
            "(n=2)): a perturbation at float32 rounding spreads the runs as far as a new random draw.") in text


def test_welch_matches_scipy_and_the_pool_column_stays_on_one_machine(tmp_path):
    from scipy.stats import ttest_ind

    a, b = [76.33, 75.37, 74.9], [67.47, 75.20, 69.61, 71.0]
    w = stats.welch(a, b)
    ref = ttest_ind(a, b, equal_var=False)
    assert w["mean"] == pytest.approx(np.mean(a) - np.mean(b))
    assert w["mean"] / w["se"] == pytest.approx(ref.statistic)
    lo, hi = ref.confidence_interval(0.95)
    assert w["ci95"] == pytest.approx((lo, hi)) and w["n"] == (3, 4)
    assert stats.welch([1.0], b) is None and stats.welch([1.0, 1.0], [2.0, 2.0]) is None
    store = ResultStore(tmp_path)
    runs = [("scratch", 0, 60.0, "A"), ("scratch", 1, 70.0, "A"), ("scratch", 2, 65.0, "A"), ("scratch", 3, 99.0, "B"),
            ("supervised", 0, 74.0, "A"), ("supervised", 1, 76.0, "A")]
    for init, k, v, cpu in runs:
        spec = RunSpec("v2", init, 0.2, k, k)
        store.write(spec, _record(spec, v, v, cpu=f"cpu {cpu}"))
    row = next(line for line in report.build(store, "v2").splitlines() if line.startswith("| Positive control"))
    # 75 vs (60, 70, 65) on machine A; machine B's 99 stays out of the pool
    assert row.endswith(stats.format_welch(stats.welch([74.0, 76.0], [60.0, 70.0, 65.0])) + " | — |")  # no cost
    assert "+10.00 ± 3.06 SE" in row and "(2 vs 3 runs)" in row
    # the unpaired design's power: 2 sqrt(5^2 / 20 + 1.414^2 / 5) = 2.57
    assert "scratch spreads 5.00 (n=3), the positive control 1.41 (n=2); a pool of 20 scratch runs, shared by every " \
           "init, and 5 runs per pre-trained init would resolve ±2.57 mAP" in report.build(store, "v2")


def test_null_pool_holds_every_init_that_must_equal_scratch_on_one_machine(tmp_path):
    store = ResultStore(tmp_path)
    runs = [("scratch", 0, 60.0, "A"), ("scratch_jitter", 0, 70.0, "A"), ("random_reseed", 1, 65.0, "A"),
            ("scratch", 3, 99.0, "B"), ("supervised", 0, 74.0, "A"), ("supervised", 1, 76.0, "A"),
            ("trail", 0, 66.0, "A"), ("trail", 1, 64.0, "A")]
    for init, k, v, cpu in runs:
        spec = RunSpec("v2", init, 0.2, k, k)
        store.write(spec, _record(spec, v, v, cpu=f"cpu {cpu}"))
    line = report.null_pool_line(store.records("v2"), "final")
    null = [60.0, 70.0, 65.0]  # machine B's 99 stays out
    assert line.startswith("- the null pool at 20% (last-epoch weights, cpu A): 3 runs of inits that must equal "
                           "scratch (scratch, its 1e-6 nudge, a re-seeded random backbone) read 65.00 ± 5.00 (std)")
    assert f"Positive control: backbone trained with labels {stats.format_welch(stats.welch([74.0, 76.0], null))}" in line
    assert f"TraIL-Det {stats.format_welch(stats.welch([66.0, 64.0], null))}" in line
    assert report.null_pool_line([], "final") is None


def test_divergence_starts_at_the_nudge_and_is_measured_every_epoch(tmp_path):
    """--divergence: scratch's own init and its 1e-6 nudge, both loaded; the distance before training is the
    nudge's size (~1e-6 of the norm) and is given after every epoch."""
    from benchmarks.campaign import repeat

    rows = repeat.divergence("smoke", tmp_path, steps=3, seed=1)
    assert [r["steps"] for r in rows] == [0, 1, 2, 3]
    assert 3e-7 < rows[0]["relative_backbone_distance"] < 3e-6, rows[0]
    assert all(r["relative_backbone_distance"] > 0 for r in rows)
    for folder in ("own", "nudged"):
        assert (tmp_path / "repeat" / "divergence_seed1" / folder / "run.log").read_text().count("pretrained") >= 1


def test_zoo_probe_line_names_the_entry_against_the_others(tmp_path):
    from benchmarks.campaign import zoo

    probe = {"ours": {"Car_ap": 0.75, "offset_r2": 0.65, "erank_3d": 8.5},
             "random init, seed 0": {"Car_ap": 0.36, "offset_r2": 0.30, "erank_3d": 36.4}}
    line = zoo.probe_lines(probe)[0]
    assert "Car-cell AP 0.750 vs 0.360 (random init, seed 0)" in line
    assert line.endswith("effective rank of backbone_3d's BEV map 8.500 vs 36.400 (random init, seed 0)")
    own, ref = Path(tmp_path) / "own.json", Path(tmp_path) / "ref.json"
    own.write_text(json.dumps({"results": {"ours": probe["ours"]}}))
    ref.write_text(json.dumps({"results": {"TraIL": {"Car_ap": 0.1}, **probe}}))  # "ours" again: skipped
    assert list(zoo.merged_probe([own, ref])) == ["ours", "TraIL", "random init, seed 0"]
    assert zoo.merged_probe([own, ref])["ours"] == probe["ours"]
    del probe["ours"]["erank_3d"]  # an older probe: no rank, no claim
    assert "effective rank" not in zoo.probe_lines(probe)[0] and zoo.probe_lines(None) == []
