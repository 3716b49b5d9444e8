"""The campaign's tables and plot, rebuilt from the result files alone (`python -m benchmarks.campaign report`).

* Noise: the spread of scratch at 20 % with one seed varied at a time (nuisance: subset 0 fixed; subset:
  nuisance 0 fixed), both together (seeds k = (k, k)), and the val-frame bootstrap of single runs; for the
  last-epoch weights and for their average (EMA), per class and for the mAP.
* Controls and inits: mean ± std per init, the difference to scratch paired by seed with its 95 % interval, and
  the share of the positive control's gain an init recovers (scratch 0 %, supervised 100 %).
* Power: the paired std of two inits that must be equal (scratch against the re-seeded random init), what it
  lets N seeds resolve, and how much of it is the choice of val frames (the paired val-frame bootstrap).
Runs of different CPUs are never pooled silently: each table names the machines behind it (CPU model and
vector ISA, since one model name covers VMs with and without AVX-512), and a paired difference only pairs two runs
of one machine: the same seed on another ISA rounds differently, and the pair would carry that noise too.
"""
from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from benchmarks.campaign import stats
from benchmarks.campaign.endpoints import car_error_table, endpoint_table, endpoint_value, null_pool_endpoint_table
from benchmarks.campaign.plan import INITS
from benchmarks.campaign.protocols import PRECISION_SIBLING, PROTOCOLS, SCHEDULE_FAMILY
from benchmarks.campaign.store import REPO, ResultStore

WEIGHTS = ("final", "ema", "final_pbn", "ema_pbn", "last3")  # the evaluations a record may hold, in table order
WEIGHT_LABELS = {"final": "last-epoch weights", "ema": "weight average (EMA)",
                 "final_pbn": "last-epoch weights, precise BN", "ema_pbn": "EMA, precise BN",
                 "last3": "mean of the last 3 checkpoints' evaluations"}


def readout_of(protocol: str) -> str:
    return PROTOCOLS[protocol].readout if protocol in PROTOCOLS else "final"


def present(records: Sequence[Dict]) -> List[str]:
    """The evaluations some record holds, in table order."""
    return [w for w in WEIGHTS if any(w in r["metrics"] for r in records)]
CLASSES = ("Car", "Pedestrian", "Cyclist")
LABELS = {"scratch": "Scratch", "supervised": "Positive control: backbone trained with labels",
          "random_reseed": "Negative control: re-seeded random backbone",
          "trail": "TraIL-Det", "trail_pc_views": "TraIL-Det, ProposalContrast's views (flips, any yaw)",
          "proposalcontrast": "ProposalContrast", "pointcontrast": "PointContrast",
          "depthcontrast": "DepthContrast", "occupancy_mae": "Occupancy-MAE",
          "trail_3d": "TraIL-Det's backbone_3d only", "trail_2d": "TraIL-Det's backbone_2d only",
          "scratch_jitter": "Chaos control: scratch's own backbone nudged by 1e-6",
          "trail_renorm": "TraIL-Det, conv weights rescaled to scratch's norms",
          "trail_lr3e4": "TraIL-Det, pre-trained at a tenth of the LR (3e-4)"}


def value(record: Dict, weights: str = "final", cls: Optional[str] = None) -> Optional[float]:
    """The run's moderate 3D R40 mAP (or `cls`'s moderate 3D R40 AP) for `weights`."""
    m = record["metrics"].get(weights)
    if m is None:
        return None
    if cls is None:
        return m["mAP_3d_R40"]
    return m["ap"].get(cls, {}).get("3d_R40", [None, None, None])[1]


def select(records: Sequence[Dict], init: str, ratio: float, subset: Optional[int] = None,
           nuisance: Optional[int] = None, same_seeds: bool = False) -> List[Dict]:
    out = [r for r in records if r["init"] == init and abs(r["ratio"] - ratio) < 1e-9]
    if subset is not None:
        out = [r for r in out if r["subset_seed"] == subset]
    if nuisance is not None:
        out = [r for r in out if r["nuisance_seed"] == nuisance]
    if same_seeds:
        out = [r for r in out if r["subset_seed"] == r["nuisance_seed"]]
    return out


def machine(record: Dict) -> str:
    """The run's machine as far as its numerics go: CPU model and vector ISA (records without flags: model only)."""
    flags = record.get("cpu_flags")
    if not flags:
        return record["cpu"]
    isa = "avx512_bf16" if "avx512_bf16" in flags else "avx512" if "avx512f" in flags else \
        "avx2" if "avx2" in flags else "no avx2"
    return f"{record['cpu']} [{isa}]"


def machines(records: Sequence[Dict]) -> str:
    return ", ".join(sorted({machine(r) for r in records})) or "none"


def seed_pairs(first: Sequence[Dict], second: Sequence[Dict], weights: str) -> Tuple[Dict[int, Tuple[Dict, Dict]], int]:
    """({k: (first's run, second's run)} for the seeds (k, k) both ran on one machine, how many shared seeds ran on
    two machines and are left out)."""
    def seeded(runs: Sequence[Dict]) -> Dict[int, Dict]:
        return {r["subset_seed"]: r for r in runs
                if r["subset_seed"] == r["nuisance_seed"] and value(r, weights) is not None}

    a, b = seeded(first), seeded(second)
    shared = sorted(set(a) & set(b))
    same = {k: (a[k], b[k]) for k in shared if machine(a[k]) == machine(b[k])}
    return same, len(shared) - len(same)


def paired_runs(first: Sequence[Dict], second: Sequence[Dict], weights: str) -> Optional[Dict]:
    """first - second over the seeds (k, k) both ran on one machine (`stats.paired`), with `cross_machine`: the
    seeds both ran, but on two machines, left out. None when no seed is shared."""
    same, cross = seed_pairs(first, second, weights)
    if not same and not cross:
        return None
    out = stats.paired({k: value(x, weights) for k, (x, _) in same.items()},
                       {k: value(y, weights) for k, (_, y) in same.items()}) or {"n": 0}
    out["cross_machine"] = cross
    return out


def pooled_runs(first: Sequence[Dict], scratch: Sequence[Dict], weights: str,
                value_of: Optional[Callable[[Dict, str], Optional[float]]] = None) -> Optional[Dict]:
    """first's runs against every scratch run of the same machine (any seeds), unpaired (`stats.welch`): where a
    random start spreads far more than a pre-trained one, a scratch pool shared by every init beats pairing by seed.
    The machine is the one holding most of first's runs (`machine`), so no mean mixes two ISAs' rounding."""
    value_of = value_of or value  # (record, weights) -> the number compared (default: the mAP)
    mine = [r for r in first if value_of(r, weights) is not None]
    if not mine:
        return None
    counts: Dict[str, int] = {}
    for r in mine:
        counts[machine(r)] = counts.get(machine(r), 0) + 1
    where = max(sorted(counts), key=lambda m: counts[m])
    pool = [value_of(r, weights) for r in scratch if machine(r) == where and value_of(r, weights) is not None]
    out = stats.welch([value_of(r, weights) for r in mine if machine(r) == where], pool)
    if out is not None:
        out["machine"] = where
    return out


def format_pair(p: Optional[Dict]) -> str:
    """`stats.format_paired`, saying how many cross-machine pairs were left out."""
    if p is None:
        return "n/a"
    text = "n/a" if p["n"] == 0 else stats.format_paired(p)
    if p.get("cross_machine"):
        text += f" ({p['cross_machine']} pair{'s' if p['cross_machine'] > 1 else ''} across machines left out)"
    return text


def by_seed(records: Sequence[Dict], weights: str) -> Dict[int, float]:
    """{k: value} for runs at seeds (k, k)."""
    return {r["subset_seed"]: value(r, weights) for r in records
            if r["subset_seed"] == r["nuisance_seed"] and value(r, weights) is not None}


def _fmt(x: Optional[float], digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _spread_row(name: str, runs: Sequence[Dict], weights: str) -> str:
    cells = [stats.std([v for v in (value(r, weights, c) for r in runs) if v is not None]) for c in CLASSES]
    maps = [value(r, weights) for r in runs if value(r, weights) is not None]
    return (f"| {name} | {len(maps)} | {_fmt(stats.mean(maps))} | **{_fmt(stats.std(maps))}** | "
            + " | ".join(_fmt(c) for c in cells) + " |")


def noise_table(records: Sequence[Dict]) -> List[str]:
    md = ["| what varies (scratch, 20 %) | runs | mean mAP | std mAP | std Car | std Ped. | std Cyc. |",
          "|---|---:|---:|---:|---:|---:|---:|"]
    for weights in present(records):
        tag = WEIGHT_LABELS[weights]
        md.append(_spread_row(f"nuisance seed (subset 0), {tag}", select(records, "scratch", 0.2, subset=0), weights))
        md.append(_spread_row(f"labelled subset (nuisance 0), {tag}", select(records, "scratch", 0.2, nuisance=0),
                              weights))
        md.append(_spread_row(f"both (seeds k, k), {tag}", select(records, "scratch", 0.2, same_seeds=True),
                              weights))
    boots = {w: [r["metrics"][w]["bootstrap"]["std"] for r in records
                 if "bootstrap" in r["metrics"].get(w, {}) and r["init"] == "scratch"] for w in present(records)}
    for weights in present(records):
        if boots[weights]:
            md.append(f"| val frames (bootstrap of one run's predictions, mean over runs), {WEIGHT_LABELS[weights]} | "
                      f"{len(boots[weights])} | | **{_fmt(stats.mean(boots[weights]))}** | | | |")
    for weights in present(records):
        boot, n = paired_val_bootstrap_std(records, "random_reseed", weights)
        if boot is not None:
            md.append(f"| val frames (bootstrap of the paired difference re-seeded random − scratch, both runs on the "
                      f"same resampled frames), {WEIGHT_LABELS[weights]} | {n} | | **{_fmt(boot)}** | | | |")
    return md


def equal_init_pairs(records: Sequence[Dict], weights: str, ratio: float = 0.2) -> Optional[Dict]:
    """Scratch against the re-seeded random init, paired by seed: two inits that must be equal."""
    return paired_runs(select(records, "random_reseed", ratio), select(records, "scratch", ratio), weights)


def init_table(records: Sequence[Dict], ratio: float, readout: str) -> List[str]:
    inits = [i for i in INITS if select(records, i, ratio, same_seeds=True)]
    if not inits:
        return []
    shown = present(records)
    md = [f"| init ({ratio:.0%} labels) | " + " | ".join(f"mAP, {WEIGHT_LABELS[w]}" for w in shown)
          + f" | − scratch ({WEIGHT_LABELS[readout]}), paired by seed | share of the positive control's gain "
          "| − scratch pool (its machine's scratch runs, unpaired, Welch) | pre-training cost |",
          "|---|" + "---:|" * len(shown) + "---|---:|---|---|"]
    scratch = select(records, "scratch", ratio)
    positive = paired_runs(select(records, "supervised", ratio), scratch, readout)
    for init in inits:
        runs = select(records, init, ratio, same_seeds=True)
        cells = []
        for w in shown:
            vals = [value(r, w) for r in runs if value(r, w) is not None]
            cells.append(f"{_fmt(stats.mean(vals))} ± {_fmt(stats.std(vals))} (n={len(vals)})" if len(vals) > 1
                         else f"{_fmt(stats.mean(vals))} (n={len(vals)})")
        diff = None if init == "scratch" else paired_runs(runs, scratch, readout)
        share = "0 %" if init == "scratch" else "n/a"
        if diff and diff["n"] and positive and positive["n"] and positive["mean"] > 0:
            share = f"{100 * diff['mean'] / positive['mean']:.0f} %"
        pooled = "—" if init == "scratch" else stats.format_welch(pooled_runs(select(records, init, ratio), scratch,
                                                                               readout))
        md.append(f"| {LABELS.get(init, init)} | " + " | ".join(cells) + " | "
                  + ("—" if init == "scratch" else format_pair(diff)) + f" | {share} | {pooled} | "
                  + f"{init_cost_cell(runs)} |")
    return md


def init_cost_cell(runs: Sequence[Dict]) -> str:
    """What the runs' init cost to make (`init_cost`, measured around its training command): CPU-minutes, peak
    resident memory, threads; several figures when the init was made more than once (on other machines)."""
    costs = {(c["cpu_s"], c["max_rss_mb"], c["threads"], c.get("cpu", "")): c for c in
             (r.get("init_cost") for r in runs) if c and "cpu_s" in c}
    if not costs:
        return "—"
    cells = []
    for c in costs.values():
        resumed = ", resumed: its last part only" if c.get("resumed") else ""
        cells.append(f"{c['cpu_s'] / 60:.1f} CPU-min, {c['max_rss_mb']:.0f} MB peak ({c['threads']} thread{resumed})")
    return "; ".join(cells)


def paired_val_bootstrap_std(records: Sequence[Dict], init: str, weights: str) -> Tuple[Optional[float], int]:
    """(root of the mean variance, pairs) of the val-frame bootstrap of `init` - scratch at 20 % (posthoc
    --paired_bootstrap): the part of a paired difference that is the choice of val frames."""
    boots = [r["metrics"][weights]["bootstrap_vs_scratch"]["std"] for r in select(records, init, 0.2, same_seeds=True)
             if "bootstrap_vs_scratch" in r["metrics"].get(weights, {})]
    return (math.sqrt(sum(b * b for b in boots) / len(boots)) if boots else None), len(boots)


def power_lines(records: Sequence[Dict], protocol: str) -> List[str]:
    out = []
    for weights in present(records):
        p = equal_init_pairs(records, weights)
        if p is None or p.get("std") is None:
            continue
        line = (f"- {WEIGHT_LABELS[weights]}: paired std **{p['std']:.2f}** mAP between scratch and the re-seeded "
                f"random init (n={p['n']} seeds, each pair on one machine; {machines(records)}): "
                f"protocol {protocol} resolves "
                f"±{stats.resolvable(p['std'], 5):.2f} mAP with 5 seeds and ±{stats.resolvable(p['std'], 10):.2f} "
                f"with 10 (2 standard errors); a +1 mAP effect needs {stats.seeds_needed(p['std'], 1.0)} seeds.")
        boot, n = paired_val_bootstrap_std(records, "random_reseed", weights)
        if boot is not None:
            share = min(1.0, (boot / p["std"]) ** 2)
            line += (f" Of it, the choice of val frames: a bootstrap std of {boot:.2f} (the paired difference "
                     f"re-scored on resampled val frames, {n} pair{'s' if n > 1 else ''}), {100 * share:.0f} % of the "
                     f"paired variance; the rest ({math.sqrt(max(0.0, p['std'] ** 2 - boot ** 2)):.2f} std) is training's.")
        out.append(line)
    readout = readout_of(protocol)
    chaos = chaos_line(records, readout)
    if chaos:
        out.append(chaos)
    for line in (null_pool_line(records, readout), pool_design_line(records, readout)):
        if line:
            out.append(line)
    for ratio in sorted({r["ratio"] for r in records} - {0.2}):
        p = equal_init_pairs(records, readout, ratio)
        if p is not None and p["n"]:
            spread = f"paired std **{p['std']:.2f}** mAP" if p.get("std") is not None else "one pair"
            out.append(f"- at {ratio:.0%} of the labels, {WEIGHT_LABELS[readout]}: {spread} between scratch and the "
                       f"re-seeded random init (n={p['n']}; differences "
                       f"{', '.join(f'{d:+.2f}' for d in p['diffs'])}).")
    return out


def _rms(diffs: Sequence[float]) -> float:
    return math.sqrt(sum(d * d for d in diffs) / len(diffs))


def chaos_line(records: Sequence[Dict], weights: str, ratio: float = 0.2) -> Optional[str]:
    """The chaos control beside the negative control: scratch against its own backbone nudged by 1e-6 (paired by
    seed). If a nudge that small spreads the runs as far as a new random backbone does, the spread is training's
    amplification of any difference, and no seed can be held fixed to cancel it."""
    jit = paired_runs(select(records, "scratch_jitter", ratio), select(records, "scratch", ratio), weights)
    if jit is None or not jit["n"]:
        return None
    rms = _rms(jit["diffs"])
    neg = equal_init_pairs(records, weights, ratio)
    neg_rms = _rms(neg["diffs"]) if neg is not None and neg["n"] else None
    versus = (f", against {neg_rms:.2f} for the re-seeded random backbone (n={neg['n']})" if neg_rms is not None
              else "")
    return (f"- chaos control at {ratio:.0%}, {WEIGHT_LABELS[weights]}: scratch's own backbone nudged by 1e-6 "
            f"(relative) moves a run by {', '.join(f'{d:+.2f}' for d in jit['diffs'])} mAP (n={jit['n']}; root "
            f"mean square {rms:.2f}{versus}): a perturbation at float32 rounding spreads the runs "
            f"{'as far as' if neg_rms is None or rms >= 0.5 * neg_rms else 'less than'} a new random draw.")


NULL_INITS = ("scratch", "scratch_jitter", "random_reseed")  # inits that must equal scratch


def null_pool_line(records: Sequence[Dict], weights: str, ratio: float = 0.2) -> Optional[str]:
    """Every run of an init that must equal scratch (scratch, its 1e-6 nudge, a re-seeded random backbone) on the
    machine of most positive-control runs, pooled: once the chaos control shows that any rounding-size change
    re-draws a run, these are all draws of one distribution, and the pooled mean is scratch's best estimate.
    Each other init measured there is given against it (unpaired, Welch)."""
    null = [r for init in NULL_INITS for r in select(records, init, ratio)]
    sup = pooled_runs(select(records, "supervised", ratio), null, weights)
    if sup is None:
        return None
    where = sup["machine"]
    vals = [value(r, weights) for r in null if machine(r) == where and value(r, weights) is not None]
    against = []
    for init in INITS:
        if init in NULL_INITS:
            continue
        diff = pooled_runs(select(records, init, ratio), null, weights)
        if diff is not None and diff["machine"] == where:
            against.append(f"{LABELS[init]} {stats.format_welch(diff)}")
    return (f"- the null pool at {ratio:.0%} ({WEIGHT_LABELS[weights]}, {where}): {len(vals)} runs of inits that must "
            f"equal scratch (scratch, its 1e-6 nudge, a re-seeded random backbone) read {stats.mean(vals):.2f} ± "
            f"{stats.std(vals):.2f} (std); against it: " + "; ".join(against) + ".")


def pool_design_line(records: Sequence[Dict], weights: str, ratio: float = 0.2, pool: int = 20,
                     per_init: int = 5) -> Optional[str]:
    """The unpaired design's power from the measured spreads of one machine: a scratch pool of `pool` runs, shared
    by every init, against `per_init` runs of a pre-trained init (spread: the positive control's)."""
    sup = pooled_runs(select(records, "supervised", ratio), select(records, "scratch", ratio), weights)
    if sup is None:
        return None
    where = sup["machine"]
    s_vals = [value(r, weights) for r in select(records, "scratch", ratio) if machine(r) == where]
    p_vals = [value(r, weights) for r in select(records, "supervised", ratio) if machine(r) == where]
    s_std, p_std = stats.std([v for v in s_vals if v is not None]), stats.std([v for v in p_vals if v is not None])
    if s_std is None or p_std is None:
        return None
    half = 2.0 * math.sqrt(s_std ** 2 / pool + p_std ** 2 / per_init)
    return (f"- unpaired, against a scratch pool ({WEIGHT_LABELS[weights]}, {where}): scratch spreads "
            f"{s_std:.2f} (n={len(s_vals)}), the positive control {p_std:.2f} (n={len(p_vals)}); a pool of {pool} "
            f"scratch runs, shared by every init, and {per_init} runs per pre-trained init would resolve "
            f"±{half:.2f} mAP (2 SE), if an init spreads like the positive control.")


def schedule_table(store: ResultStore, protocol: str) -> List[str]:
    """Scratch at 20 % (seeds k, k) under the protocols that differ from `protocol` in steps only: has it stopped
    rising?"""
    family = SCHEDULE_FAMILY.get(protocol, ())
    rows = []
    for name in family:
        records = store.records(name) if (store.root / name).is_dir() else []
        runs = by_seed(select(records, "scratch", 0.2), readout_of(name))
        if runs:
            vals = list(runs.values())
            rows.append(f"| {PROTOCOLS[name].finetune_iters} | {_fmt(stats.mean(vals))} | {_fmt(stats.std(vals))} | "
                        f"{len(vals)} (seeds {', '.join(map(str, sorted(runs)))}) |")
    if len(rows) < 2:
        return []
    return [f"Scratch at 20 % against the schedule ({WEIGHT_LABELS[readout_of(protocol)]}):", "",
            "| steps | mean mAP | std | runs |", "|---:|---:|---:|---|"] + rows + [""]


def precision_table(store: ResultStore, protocol: str) -> List[str]:
    """Each init's runs of `protocol` in bf16 (its PRECISION_SIBLING) against float32, paired by seed on one
    machine: is bf16 within the protocol's noise (issue 36 item 3)? bf16 is a rounding-size change of every
    step, so its yardstick is the chaos control (a 1e-6 nudge of the init) beside the negative control."""
    sibling = PRECISION_SIBLING.get(protocol)
    if sibling is None or not (store.root / sibling).is_dir():
        return []
    fp32, bf16 = store.records(protocol), store.records(sibling)
    readout = readout_of(protocol)
    rows = []
    for init in INITS:
        diff = paired_runs(select(bf16, init, 0.2), select(fp32, init, 0.2), readout)
        if diff is None or not diff["n"]:
            continue
        same, _ = seed_pairs(select(bf16, init, 0.2), select(fp32, init, 0.2), readout)
        walls = [(b["wall_s"], f["wall_s"]) for b, f in same.values() if b.get("wall_s") and f.get("wall_s")]
        speed = f"{sum(f for _, f in walls) / sum(b for b, _ in walls):.2f}x" if walls else "n/a"
        rows.append(f"| {LABELS.get(init, init)} | {format_pair(diff)} | {_rms(diff['diffs']):.2f} | {speed} |")
    if not rows:
        return []
    pools = pooled_runs([r for i in NULL_INITS for r in select(bf16, i, 0.2)],
                        [r for i in NULL_INITS for r in select(fp32, i, 0.2)], readout)
    if pools is not None:  # under chaos a seed cancels nothing: the two null pools, unpaired, are the sharper test
        rows.append(f"| the null pools (scratch, its 1e-6 nudge, re-seeded; unpaired, Welch) | "
                    f"{stats.format_welch(pools)} | — | — |")
    scale = []
    jit = paired_runs(select(fp32, "scratch_jitter", 0.2), select(fp32, "scratch", 0.2), readout)
    if jit is not None and jit["n"]:
        scale.append(f"a 1e-6 nudge of scratch's init moves a float32 run by {_rms(jit['diffs']):.2f} (rms, n={jit['n']})")
    equal = equal_init_pairs(fp32, readout)
    if equal is not None and equal["n"]:
        scale.append(f"a re-seeded random init by {_rms(equal['diffs']):.2f} (rms, n={equal['n']})")
    noise = f"; for scale, {' and '.join(scale)}" if scale else ""
    return [f"bf16 (`{sibling}`) − float32, paired by seed on one machine ({WEIGHT_LABELS[readout]}{noise}):", "",
            "| init (20 %) | bf16 − float32 | rms | wall-time speed-up of the whole run (same pairs) |",
            "|---|---|---:|---:|"] + rows + [""]


def fit_table(records: Sequence[Dict], readout: str, ratio: float = 0.2) -> List[str]:
    """How far each init's optimisation got (mean training loss over the last 10 % of the steps) beside its mAP,
    and the fit of mAP on that loss over every run: a strong slope says the schedule stops while the runs are still
    fitting, so the table ranks inits by how fast they train as much as by what they hold."""
    runs = [(r["init"], r["train_loss_end"], value(r, readout)) for r in records  # one label ratio: fewer labels
            if r["ratio"] == ratio and r.get("train_loss_end") is not None and value(r, readout) is not None]  # fit lower
    if len(runs) < 3:
        return []
    losses, maps = [x for _, x, _ in runs], [y for _, _, y in runs]
    mx, my = stats.mean(losses), stats.mean(maps)
    sxx = sum((x - mx) ** 2 for x in losses)
    sxy = sum((x - mx) * (y - my) for x, y in zip(losses, maps))
    syy = sum((y - my) ** 2 for y in maps)
    if sxx == 0 or syy == 0:
        return []
    corr, slope = sxy / (sxx * syy) ** 0.5, sxy / sxx
    lines = [f"Training loss at the end (mean of the last 10 % of the steps) against {WEIGHT_LABELS[readout]} mAP, "
             f"{ratio:.0%} labels, {len(runs)} runs: correlation **{corr:+.2f}**, {slope * 0.1:+.1f} mAP per +0.1 of loss.", "",
             "| init | runs | training loss at the end | mAP |", "|---|---:|---:|---:|"]
    for init in INITS:
        mine = [(x, y) for i, x, y in runs if i == init]
        if mine:
            lines.append(f"| {LABELS[init]} | {len(mine)} | {stats.mean([x for x, _ in mine]):.3f} | "
                         f"{stats.mean([y for _, y in mine]):.2f} |")
    return lines + [""]


def fit_pair_table(records: Sequence[Dict], readout: str, ratio: float = 0.2) -> List[str]:
    """Each init's training loss at the end minus scratch's at the same seeds (× 100, one machine). Unlike the mAP,
    this number is fixed by the labelled subset (the frames the run fits), so pairing by seed cancels most of its
    spread: the null inits' paired differences are the noise, and an init that fits the same frames slower or
    faster than scratch shows it here before it shows in the mAP."""
    mine = [r for r in records if r["ratio"] == ratio and r.get("train_loss_end") is not None]
    scratch = select(mine, "scratch", ratio)

    def pair(init: str) -> Optional[Dict]:
        same, _ = seed_pairs(select(mine, init, ratio), scratch, readout)
        return stats.paired({k: 100.0 * a["train_loss_end"] for k, (a, _) in same.items()},
                            {k: 100.0 * b["train_loss_end"] for k, (_, b) in same.items()}) if same else None

    rows, null_diffs = [], []
    for init in INITS[1:]:
        p = pair(init)
        if p is None:
            continue
        if init in NULL_INITS:
            null_diffs += p["diffs"]
        per_seed = " ".join(f"{d:+.1f}" for d in p["diffs"])
        rows.append(f"| {LABELS[init]} | {per_seed} | {stats.format_paired(p)} |")
    if not rows:
        return []
    noise = (f"; the inits that must equal scratch differ from it by {_rms(null_diffs):.1f} (rms, "
             f"{len(null_diffs)} pairs)") if null_diffs else ""
    return [f"How fast each init fits the labelled frames: training loss at the end (mean of the last 10 % of the "
            f"steps) × 100, minus scratch's at the same seeds, {ratio:.0%} labels, pairs of one machine{noise}; "
            f"below 0 fits faster:", "",
            "| init | per seed | paired (95 % interval) |", "|---|---|---|"] + rows + [""]


def build(store: ResultStore, protocol: str) -> str:
    records = store.records(protocol)
    p = PROTOCOLS.get(protocol)
    cpus = sorted({f"{machine(r)} (torch {r['torch']}, {r['threads']} thread)" for r in records})
    where = store.root / protocol
    where = where.relative_to(REPO) if where.is_relative_to(REPO) else where
    md = [f"### Protocol {protocol}: {p.summary if p else ''}", "",
          f"{len(records)} result files in `{where}`; machines: {'; '.join(cpus) or 'none'} (means pool them; "
          "paired differences pair runs of one machine only). "
          "Moderate mAP = 3D AP R40 over Car / Pedestrian / Cyclist on the val half; the protocol's read-out: "
          f"{WEIGHT_LABELS[readout_of(protocol)]}.", ""]
    if not records:
        return "\n".join(md) + "\n"
    power = power_lines(records, protocol)
    if power:
        md += ["Power:", ""] + power + [""]
    md += ["Where the noise comes from (standard deviations over runs):", ""] + noise_table(records) + [""]
    for ratio in sorted({r["ratio"] for r in records}):
        table = init_table(records, ratio, readout_of(protocol))
        if table:
            md += table + [""]
    for ratio in sorted({r["ratio"] for r in records}):
        md += endpoint_table(records, readout_of(protocol), ratio)
        md += null_pool_endpoint_table(records, readout_of(protocol), ratio)
        md += car_error_table(records, readout_of(protocol), ratio)
    md += schedule_table(store, protocol)
    md += precision_table(store, protocol)
    for ratio in sorted({r["ratio"] for r in records}):
        md += fit_table(records, readout_of(protocol), ratio)
        md += fit_pair_table(records, readout_of(protocol), ratio)
    return "\n".join(md) + "\n"


def plot(store: ResultStore, protocol: str, out: Path) -> Optional[Path]:
    """Each init's runs at 20 % (dots, both weights) and their means: `out` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = store.records(protocol)
    inits = [i for i in INITS if select(records, i, 0.2)]
    if not inits:
        return None
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(inits)), 4), dpi=110)
    try:
        for x, init in enumerate(inits):
            for dx, weights, color in ((-0.12, "final", "0.5"), (0.12, readout_of(protocol), "tab:blue")):
                vals = [value(r, weights) for r in select(records, init, 0.2) if value(r, weights) is not None]
                ax.scatter([x + dx] * len(vals), vals, s=14, color=color,
                           label=WEIGHT_LABELS[weights] if x == 0 else None)
                if vals:
                    ax.hlines(stats.mean(vals), x + dx - 0.1, x + dx + 0.1, color=color)
        ax.set_xticks(range(len(inits)))
        ax.set_xticklabels([textwrap.fill(LABELS.get(i, i).split(":")[0], 18) for i in inits], fontsize=7)
        ax.set_ylabel("moderate mAP, 3D R40 (%)")
        ax.set_title(f"protocol {protocol}, 20 % labels: every run (bars: means)")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, bbox_inches="tight")
    finally:
        plt.close(fig)
    return out



def headline(store: ResultStore, protocol: str = "v2", ratio: float = 0.2) -> List[str]:
    """A few lines for the quickstart: what the protocol has established so far, intervals included."""
    records = store.records(protocol) if (store.root / protocol).is_dir() else []
    if not records:
        return [f"Protocol {protocol} of the benchmark has no finished runs in {store.root / protocol} yet.",
                "One run is not the result: runs of the same settings spread by several mAP (BENCHMARKS.md)."]
    readout = readout_of(protocol)
    lines = [f"The benchmark's protocol {protocol} ({PROTOCOLS[protocol].summary}, {ratio:.0%} labels, "
             f"{WEIGHT_LABELS[readout]}; {len(records)} runs on {machines(records)}):"]
    scratch_runs = select(records, "scratch", ratio)
    scratch = by_seed(scratch_runs, readout)
    if scratch:
        lines.append(f"  scratch {stats.mean(list(scratch.values())):.2f} moderate mAP over {len(scratch)} seeds")
    for init in INITS[1:]:
        diff = paired_runs(select(records, init, ratio), scratch_runs, readout)
        if diff is not None:
            lines.append(f"  {LABELS[init]} − scratch: {format_pair(diff)}")
    if not (paired_runs(select(records, "trail", ratio), scratch_runs, readout) or {}).get("n"):
        lines.append(f"  TraIL-Det has not been measured on protocol {protocol} yet: no gain of it is established.")
    for extra in (null_pool_line(records, readout, ratio), car_pool_line(records, readout, ratio),
                  chaos_line(records, readout, ratio)):
        if extra is not None:  # "- the null pool ...": the pooled comparison; "- chaos control ...": why it is pooled
            lines.append("  " + extra[2:])
    equal = equal_init_pairs(records, readout)
    if equal is not None and equal.get("std") is not None:
        lines.append(f"One run is not the result: two inits that must be equal differ by {equal['std']:.2f} mAP "
                     f"(paired std over {equal['n']} seeds) on this protocol.")
    else:
        lines.append("One run is not the result: runs of the same settings spread by several mAP (BENCHMARKS.md).")
    return lines


README_BEGIN, README_END = "<!-- campaign-v2-rows -->", "<!-- /campaign-v2-rows -->"


CAR_IOU = "Car 3D AP, mean over IoU 0.5–0.8"  # the endpoint that separates the controls best (BENCHMARKS.md)


def car_iou_value(record: Dict, weights: str) -> Optional[float]:
    return endpoint_value(record, weights, CAR_IOU)


def car_pool_line(records: Sequence[Dict], weights: str, ratio: float = 0.2) -> Optional[str]:
    """`null_pool_line`'s comparisons on Car AP over IoU 0.5–0.8 (`CAR_IOU`), where the null pool spreads least."""
    null = [r for init in NULL_INITS for r in select(records, init, ratio)]
    against = []
    for init in INITS:
        if init in NULL_INITS:
            continue
        diff = pooled_runs(select(records, init, ratio), null, weights, car_iou_value)
        if diff is not None:
            against.append(f"{LABELS[init]} {stats.format_welch(diff)}")
    if not against:
        return None
    return (f"- on {CAR_IOU} ({ratio:.0%}, {WEIGHT_LABELS[weights]}), the endpoint whose null pool spreads least, "
            f"against the null pool: " + "; ".join(against) + ".")


def readme_rows(store: ResultStore, protocol: str = "v2", ratio: float = 0.2) -> List[str]:
    """The README's results rows: each init's mean (the protocol's read-out), its paired difference to scratch, its
    unpaired difference to the null pool (`null_pool_line`), and the same on Car AP over IoU 0.5–0.8 (`CAR_IOU`)."""
    records = store.records(protocol) if (store.root / protocol).is_dir() else []
    readout = readout_of(protocol)
    scratch = select(records, "scratch", ratio)
    null = [r for init in NULL_INITS for r in select(records, init, ratio)]
    rows = []
    for init in INITS:
        runs = by_seed(select(records, init, ratio), readout)
        if not runs:
            continue
        vals = list(runs.values())
        level = f"{stats.mean(vals):.2f}" + (f" ± {stats.std(vals):.2f}" if len(vals) > 1 else "")
        diff = "—" if init == "scratch" else format_pair(paired_runs(select(records, init, ratio), scratch, readout))
        pooled = (None if init in NULL_INITS else
                  pooled_runs(select(records, init, ratio), null, readout))
        car = (None if init in NULL_INITS else
               pooled_runs(select(records, init, ratio), null, readout, car_iou_value))
        rows.append(f"| {LABELS[init]} | {level} | {diff} | {stats.format_welch(pooled) if pooled else '—'} | "
                    f"{stats.format_welch(car) if car else '—'} | {len(vals)} |")
    return rows


METHODS_BEGIN, METHODS_END = "<!-- campaign-methods-rows -->", "<!-- /campaign-methods-rows -->"
# the README's methods table: init -> (what its pretext asks of the backbone, the cfg that trains it)
METHODS = {
    "supervised": ("3D boxes of labelled frames (the reference: what a pretext could reach)",
                   "cfgs/kitti_models/second_tiny.yaml"),
    "trail": ("match each proposal to its partner in a second view (IPD) and share prototypes (ICS), from backbone "
              "features and the rotation-invariant TraIL descriptor", "cfgs/trail_models/second_tiny_kitti.yaml"),
    "proposalcontrast": ("the same IPD + ICS matching, from backbone features through ProposalContrast's "
                         "vector-attention encoder, no TraIL descriptor",
                         "cfgs/trail_models/second_tiny_kitti.yaml with DESCRIPTOR.ENABLED False, ENCODER "
                         "proposalcontrast"),
    "pointcontrast": ("hardest-contrastive loss on the voxel features of matched points of two views",
                      "cfgs/peer_models/second_tiny_pointcontrast_kitti.yaml"),
    "depthcontrast": ("MoCo instance contrast of two cuboid-cropped views' pooled scene features",
                      "cfgs/peer_models/second_tiny_depthcontrast_kitti.yaml"),
    "occupancy_mae": ("mask voxels (more near the sensor) and predict occupancy through a light 3D decoder (BCE)",
                      "cfgs/peer_models/second_tiny_occupancy_mae_kitti.yaml"),
}


def pretrainings(runs: Sequence[Dict]) -> int:
    """How many different init files the runs loaded (sha256): a pre-training repeats bit for bit on one machine,
    not across machines, so runs of several sessions hold several draws of the same recipe."""
    return len({r["init_checkpoint"]["sha256"] for r in runs if r.get("init_checkpoint")})


def methods_rows(store: ResultStore, protocol: str, ratio: float = 0.2) -> List[str]:
    """The README's methods table: each pre-training method, its pretext, its cfg, and what the protocol measured
    for it (mean, − the null pool on mAP and on Car AP over IoU 0.5–0.8, runs, pre-training cost), or "not run
    yet"."""
    records = store.records(protocol) if (store.root / protocol).is_dir() else []
    readout = readout_of(protocol)
    null = [r for init in NULL_INITS for r in select(records, init, ratio)]
    rows = []
    for init, (pretext, cfg) in METHODS.items():
        runs = select(records, init, ratio)
        vals = [v for v in (value(r, readout) for r in runs) if v is not None]
        if not vals:
            rows.append(f"| {LABELS[init]} | {pretext} | `{cfg}` | not run yet | — | — | 0 | — |")
            continue
        level = f"{stats.mean(vals):.2f}" + (f" ± {stats.std(vals):.2f}" if len(vals) > 1 else "")
        pooled = pooled_runs(runs, null, readout)
        car = pooled_runs(runs, null, readout, car_iou_value)
        rows.append(f"| {LABELS[init]} | {pretext} | `{cfg}` | {level} | "
                    f"{stats.format_welch(pooled) if pooled else '—'} | {stats.format_welch(car) if car else '—'} | "
                    f"{len(vals)}{f' ({pretrainings(runs)} pre-trainings)' if pretrainings(runs) > 1 else ''} | "
                    f"{init_cost_cell(runs)} |")
    return rows


REPORT_BEGIN, REPORT_END = "<!-- campaign-v2-report -->", "<!-- /campaign-v2-report -->"


def replace_between(path: Path, begin: str, end: str, lines: Sequence[str]) -> bool:
    """Replace what lies between the markers `begin` and `end` of `path`; False when they are absent."""
    text = path.read_text()
    if begin not in text or end not in text:
        return False
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(head + "\n".join([begin, *lines, end]) + tail)
    return True


def update_readme(readme: Path, store: ResultStore, protocol: str = "v2") -> bool:
    """Replace the rows between the README's campaign markers (and its methods table's, where present); False when
    the results markers are absent."""
    if not replace_between(readme, README_BEGIN, README_END, readme_rows(store, protocol)):
        return False
    replace_between(readme, METHODS_BEGIN, METHODS_END, methods_rows(store, protocol))
    return True


def report_markers(protocol: str):
    """BENCHMARKS.md's markers around `protocol`'s generated report: `<!-- campaign-<protocol>-report -->`."""
    return f"<!-- campaign-{protocol}-report -->", f"<!-- /campaign-{protocol}-report -->"


def update_benchmarks_md(path: Path, store: ResultStore, protocol: str = "v2") -> bool:
    """Replace the generated tables between BENCHMARKS.md's markers of `protocol` (headings one level down)."""
    text = build(store, protocol).replace("### Protocol", "#### Protocol", 1)
    return replace_between(path, *report_markers(protocol), text.rstrip("\n").splitlines())
