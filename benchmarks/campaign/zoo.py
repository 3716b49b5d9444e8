"""A model zoo entry of a campaign init: the pre-training checkpoint that a protocol's rows fine-tuned from, cut to
the detector's modules (`python -m pcdet_trail.tools.export_pretrained`), with a card that holds the command that
made it, its data and seeds, its linear probe and the protocol's figures for it, seed by seed.

    python -m benchmarks.campaign.zoo --init trail --protocol v2_s800_bf16 --probe output/probe_zoo/probe.json \\
        --out model_zoo/second_tiny_trail_sim_kitti.pth.xz

The card's `benchmark` block is rebuilt from the committed result files (`benchmarks/results/<protocol>/`): the
init's runs against the null pool (scratch and the inits that must equal it, one machine), unpaired with the 95 %
interval, and per seed beside scratch. The quickstart prints the card's `summary` lines and the gain, or that none
is established.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from benchmarks.campaign import report
from benchmarks.campaign.inits import PRETRAIN_BATCH, PRETRAINED_INITS, InitMaker, pretrain_sets
from benchmarks.campaign.protocols import PROTOCOLS, Protocol, get_protocol
from benchmarks.campaign.store import DEFAULT_RESULTS, ResultStore


def pretraining_checkpoint(maker: InitMaker, init: str) -> Path:
    """The last checkpoint of `init`'s pre-training in the campaign's work folder (made by `campaign run`)."""
    ckpts = sorted((maker.pretrained_dir(init) / "ckpt").glob("checkpoint_epoch_*.pth"),
                   key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    if not ckpts:
        raise SystemExit(f"zoo: error: no pre-training checkpoint under {maker.pretrained_dir(init)}/ckpt; "
                         f"`python -m benchmarks.campaign run --plan main --inits {init} ...` makes it")
    return ckpts[-1]


NULL_POOL = "the null pool (every run of scratch, its 1e-6 nudge and re-seeded random backbones)"


def benchmark_block(store: ResultStore, protocol: Protocol, init: str, ratio: float = 0.2,
                    backbone_sha256: Optional[str] = None) -> Dict:
    """The init's runs at `ratio` against the null pool, unpaired (Welch), on the official mAP and on Car AP over IoU
    0.5-0.8: the comparison the campaign established (a run is one draw that any rounding re-draws, so pairing by
    seed cancels nothing, BENCHMARKS.md); beside it the per-seed figures and their paired difference, from the
    records."""
    from benchmarks.campaign import stats

    records = store.records(protocol.name) if (store.root / protocol.name).is_dir() else []
    readout = report.readout_of(protocol.name)
    mine, scratch = report.select(records, init, ratio), report.select(records, "scratch", ratio)
    null = [r for name in report.NULL_INITS for r in report.select(records, name, ratio)]
    pooled = report.pooled_runs(mine, null, readout)
    car = report.pooled_runs(mine, null, readout, report.car_iou_value)
    pairs = report.paired_runs(mine, scratch, readout)
    per_seed = {str(seed): {"scratch": round(report.value(theirs, readout), 2),
                            init: round(report.value(ours, readout), 2), "machine": report.machine(ours)}
                for seed, (ours, theirs) in report.seed_pairs(mine, scratch, readout)[0].items()}
    if pooled is not None:
        gain, ci95 = stats.format_welch(pooled), list(pooled["ci95"])
    else:  # under two runs on either side: the distance of the means, without an interval
        ours = [report.value(r, readout) for r in mine]
        pool = [report.value(r, readout) for r in null]
        gain = (f"{stats.mean(ours) - stats.mean(pool):+.2f} ({len(ours)} vs {len(pool)} runs, no interval)"
                if ours and pool else "n/a")
        ci95 = None
    established = bool(ci95 and (ci95[0] > 0 or ci95[1] < 0))
    return {"where": f"BENCHMARKS.md, protocol {protocol.name}", "protocol": protocol.name,
            "protocol_summary": protocol.summary, "readout": report.WEIGHT_LABELS[readout],
            "finetune": {"frames": protocol.kitti_frames, "label_ratio": ratio, "batch": protocol.batch,
                         "steps": protocol.finetune_iters, "precision": protocol.precision},
            "against": NULL_POOL, "runs": len(mine), "gain": gain, "ci95": ci95, "established": established,
            # a pre-training repeats bit for bit on one machine only: the runs may hold several draws of the recipe
            "pretrainings": report.pretrainings(mine),
            "runs_of_this_file": (sum((r.get("init_checkpoint") or {}).get("sha256") == backbone_sha256 for r in mine)
                                  if backbone_sha256 else None),
            "gain_car_iou": stats.format_welch(car), "per_seed": per_seed,
            "paired_gain": report.format_pair(pairs)}


def file_sha256(path: Path) -> str:
    from pcdet_trail.tools.export_pretrained import sha256_of

    return sha256_of(path)


def gain_sentence(block: Dict, name: str = "TraIL-Det") -> str:
    """One line: the gain the benchmark has established for this entry, or that none is."""
    if not block.get("runs", block["per_seed"]):
        return f"{name} has not been measured on protocol {block['protocol']}: no gain of it is established."
    head = (f"{name} − {block.get('against', 'scratch')} on protocol {block['protocol']} "
            f"({block['protocol_summary']}): {block['gain']}")
    if block["established"]:
        if block["ci95"][0] > 0:
            return head + "; a gain is established (its 95 % interval excludes 0)."
        return head + "; a loss is established (its 95 % interval lies below 0)."
    if block["ci95"] is None:
        return head + "; no gain is established (too few runs for an interval)."
    return head + "; no gain is established (its 95 % interval includes 0)."


def probe_lines(probe: Optional[Dict]) -> List[str]:
    if not probe:
        return []
    ours = next(iter(probe))
    others = [name for name in probe if name != ours]

    def fmt(key: str) -> str:
        return (f"{probe[ours][key]:.3f} vs " + ", ".join(f"{probe[o][key]:.3f} ({o})" for o in others))

    line = (f"linear probe of frozen BEV features: Car-cell AP {fmt('Car_ap')}; Car centre-offset R² "
            f"{fmt('offset_r2')}")
    if all("erank_3d" in probe[name] for name in probe):  # probes of 2026-12-25 on
        line += f"; effective rank of backbone_3d's BEV map {fmt('erank_3d')}"
    return [line]


def card_meta(protocol: Protocol, init: str, maker: InitMaker, ckpt: Path, store: ResultStore, out: Path,
              probe: Optional[Dict], argv: Sequence[str]) -> Dict:
    from benchmarks.campaign.inits import PRETRAIN_CFGS

    run_log = maker.pretrained_dir(init) / "run.log"
    commands = [line[2:].strip() for line in run_log.read_text().splitlines() if line.startswith("$ ")] \
        if run_log.is_file() else []
    command = commands[0] if commands else None  # the log's first command line (`runner.run_logged`)
    cfg_dump = maker.pretrained_dir(init) / Path(PRETRAIN_CFGS[init]).name
    backbone = maker.pretrained_dir(init) / "backbone.pth"  # what the campaign's runs of this machine loaded
    block = benchmark_block(store, protocol, init,
                            backbone_sha256=file_sha256(backbone) if backbone.is_file() else None)
    summary = [f"pre-trained without labels by the campaign's init maker ({PRETRAIN_CFGS[init]}, "
               f"{protocol.pretrain_iters} steps of {PRETRAIN_BATCH} scene over the {protocol.pretrain_frames // 2} "
               f"train frames of simulator seed {protocol.pretrain_seed}); the init behind protocol "
               f"{protocol.name}'s `{init}` rows", gain_sentence(block, report.LABELS.get(init, init))] + probe_lines(probe)
    return {
        "made_by": [f"python -m benchmarks.campaign run --plan main --protocol {protocol.name} --inits {init} "
                    f"--ratios 0.2 --seeds ... --commit  (makes the init once, then fine-tunes)",
                    *( [command] if command else []),
                    f"python -m pcdet_trail.tools.export_pretrained --ckpt <work>/inits/{maker.pretrained_dir(init).name}"
                    f"/ckpt/{ckpt.name} --out {out}",
                    "python -m benchmarks.campaign.zoo " + " ".join(argv)],
        "pretraining": {"cfg_file": PRETRAIN_CFGS[init], "cfg_sets": pretrain_sets(init),
                        "cfg": cfg_dump.read_text() if cfg_dump.is_file() else None,
                        "fingerprint": maker.fingerprint(init),
                        "data": f"simulated KITTI-format frames, `python -m pcdet_trail.datasets.synthetic --format "
                                f"kitti --frames {protocol.pretrain_frames} --seed {protocol.pretrain_seed}` (the "
                                f"train half: {protocol.pretrain_frames // 2} frames), labels never read",
                        "seed": 0, "batch": PRETRAIN_BATCH, "steps": protocol.pretrain_iters, "threads": 1,
                        "cost": maker.cost(init)},  # wall / CPU seconds and peak memory of that training, or None
        "summary": summary,
        "probe": probe,
        "benchmark": block,
    }


def merged_probe(paths: Sequence[Path]) -> Dict:
    """The rows of several probe.json files in order (the entry's own probe first, then references measured on the
    same frames, e.g. the supervised and random rows of an earlier probe); a name seen before is skipped."""
    rows: Dict = {}
    for path in paths:
        for name, scores in json.loads(Path(path).read_text())["results"].items():
            rows.setdefault(name, scores)
    return rows


def make_entry(protocol_name: str, init: str, work: Path, results: Path, out: Path, probe_json: Sequence[Path],
               argv: Sequence[str] = ()) -> Dict:
    from benchmarks.campaign.runner import Runner
    from pcdet_trail.tools import export_pretrained

    if init not in PRETRAINED_INITS:
        raise SystemExit(f"zoo: error: --init {init}: not a self-supervised init ({', '.join(PRETRAINED_INITS)})")
    protocol = get_protocol(protocol_name)
    store = ResultStore(results)
    maker = Runner(protocol, work, store).inits
    ckpt = pretraining_checkpoint(maker, init)
    probe = merged_probe(probe_json) if probe_json else None
    meta = card_meta(protocol, init, maker, ckpt, store, out, probe, argv)
    with tempfile.TemporaryDirectory() as tmp:
        meta_file = Path(tmp) / "meta.json"
        meta_file.write_text(json.dumps(meta))
        if export_pretrained.main(["--ckpt", str(ckpt), "--out", str(out), "--meta", str(meta_file)]) != 0:
            raise SystemExit(f"zoo: error: exporting {ckpt} failed")
    return json.loads(export_pretrained.card_path(out).read_text())


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m benchmarks.campaign.zoo", description=__doc__.split("\n\n")[0])
    p.add_argument("--init", default="trail", choices=PRETRAINED_INITS)
    p.add_argument("--protocol", default="v2_s800", choices=sorted(PROTOCOLS))
    p.add_argument("--work", type=Path, default=Path("output/campaign"))
    p.add_argument("--results", type=Path, default=DEFAULT_RESULTS)
    p.add_argument("--probe", type=Path, nargs="+", default=None,
                   help="probe.json of `python -m pcdet_trail.tools.probe` (the entry's row first); more files add "
                        "their rows after it as references (same frames and settings)")
    p.add_argument("--out", type=Path, required=True, help="model_zoo/<name>.pth.xz")
    args = p.parse_args(argv)
    card = make_entry(args.protocol, args.init, args.work, args.results, args.out, args.probe, argv)
    for line in card["summary"]:
        print(line)
    print(f"per seed: {json.dumps(card['benchmark']['per_seed'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
