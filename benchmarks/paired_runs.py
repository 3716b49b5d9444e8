"""Fine-tuning runs of several settings side by side, paired by seed: a markdown table and a bar plot.

The label-efficiency driver tabulates the variants of one invocation (one `--out`); the settings compared while
searching (view augmentation, frozen backbones, ...) live in several folders. Each `--group` names a setting and a
run-folder pattern with `{seed}`; the moderate mAP (3D AP R40 over Car / Pedestrian / Cyclist, as the driver's) and
the per-class moderate 3D AP are read from the newest `eval/**/result.txt` of each folder. Differences are paired
by seed against the first group (the reference): mean ± standard error of the per-seed differences, and in how
many seeds the group is above.

    python benchmarks/paired_runs.py --seeds 0 1 2 --png out.png \\
        --group scratch '/work/le_tr/runs/second/finetune_scratch_r20_s{seed}' \\
        --group "TraIL-Det, translation views" '/work/le_tr/runs/second/finetune_trail_r20_s{seed}'
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CLASSES = ("Car", "Pedestrian", "Cyclist")


def newest_result(run_dir: Path) -> Optional[Path]:
    """The most recently written `result.txt` under the run's `eval/` folder (None if it has none)."""
    found = sorted((run_dir / "eval").glob("**/result.txt"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def read_scores(result_file: Path) -> Dict[str, float]:
    """{'mAP': moderate mAP, 'Car': ..., 'Pedestrian': ..., 'Cyclist': ...} (3D AP R40, moderate)."""
    from pcdet_trail.engine.eval_utils import moderate_map

    text = result_file.read_text()
    scores = {"mAP": moderate_map(text, metric="3d", recall="R40", class_names=list(CLASSES))}
    for name in CLASSES:
        scores[name] = moderate_map(text, metric="3d", recall="R40", class_names=[name])
    return scores


def collect(groups: Sequence[Tuple[str, str]], seeds: Sequence[int]) -> Dict[str, Dict[int, Dict[str, float]]]:
    """{group label: {seed: scores}} for the seeds whose run has a result."""
    out: Dict[str, Dict[int, Dict[str, float]]] = {}
    for label, pattern in groups:
        if "{seed}" not in pattern:
            raise SystemExit(f"paired_runs: error: --group {label!r}: the pattern {pattern!r} has no {{seed}}")
        out[label] = {}
        for seed in seeds:
            result = newest_result(Path(pattern.format(seed=seed)))
            if result is not None:
                out[label][seed] = read_scores(result)
    return out


def paired_difference(group: Dict[int, Dict[str, float]], reference: Dict[int, Dict[str, float]],
                      key: str = "mAP") -> Optional[Tuple[float, float, int, int]]:
    """(mean, standard error, seeds above, seeds paired) of group − reference over the seeds both have."""
    seeds = sorted(set(group) & set(reference))
    if not seeds:
        return None
    diffs = np.array([group[s][key] - reference[s][key] for s in seeds])
    se = float(diffs.std(ddof=1) / np.sqrt(len(diffs))) if len(diffs) > 1 else float("nan")
    return float(diffs.mean()), se, int((diffs > 0).sum()), len(diffs)


def interval95(mean: float, se: float, n: int) -> Tuple[float, float]:
    """The two-sided 95 % Student-t interval of a mean of n paired differences with standard error se."""
    from scipy.stats import t

    half = float(t.ppf(0.975, n - 1)) * se
    return mean - half, mean + half


def _interval(diff: Optional[Tuple[float, float, int, int]]) -> str:
    if diff is None or diff[3] < 2:
        return "—"
    lo, hi = interval95(diff[0], diff[1], diff[3])
    return f"[{lo:+.2f}, {hi:+.2f}]"


def _mean_std(values: List[float]) -> str:
    if not values:
        return "n/a"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f}"


def table(results: Dict[str, Dict[int, Dict[str, float]]], seeds: Sequence[int]) -> str:
    labels = list(results)
    reference = results[labels[0]]
    lines = ["| setting | " + " | ".join(f"seed {s}" for s in seeds) + " | mean ± std | Car | Ped | Cyc | "
             f"− {labels[0]} (paired, ± SE) | 95 % interval |", "|---|" + "---:|" * (len(seeds) + 6)]
    for label in labels:
        runs = results[label]
        cells = [f"{runs[s]['mAP']:.2f}" if s in runs else "—" for s in seeds]
        per_class = [_mean_std([r[c] for r in runs.values()]).split(" ±")[0] for c in CLASSES]
        diff = paired_difference(runs, reference) if label != labels[0] else None
        diff_text = "—" if diff is None else (f"{diff[0]:+.2f} ± {diff[1]:.2f} (above in {diff[2]}/{diff[3]})"
                                               if diff[3] > 1 else f"{diff[0]:+.2f} (n=1)")
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_mean_std([r['mAP'] for r in runs.values()])} | "
                     + " | ".join(per_class) + f" | {diff_text} | {_interval(diff)} |")
    return "\n".join(lines)


def plot(results: Dict[str, Dict[int, Dict[str, float]]], seeds: Sequence[int], path: Path, title: str) -> None:
    """Bars: mean ± std per setting; one line per seed (the pairing); written through a temp file."""
    import textwrap

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(results)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.4 * len(labels)), 4.2))
    try:
        for x, label in enumerate(labels):
            values = [r["mAP"] for r in results[label].values()]
            if values:
                ax.bar(x, np.mean(values), yerr=np.std(values, ddof=1) if len(values) > 1 else 0, capsize=3,
                       alpha=0.6, color="0.6" if x == 0 else "tab:blue")
        for seed in seeds:
            xs = [x for x, label in enumerate(labels) if seed in results[label]]
            ax.plot(xs, [results[labels[x]][seed]["mAP"] for x in xs], ".-", lw=0.8, markersize=6, label=f"seed {seed}")
        ax.legend(fontsize=7)
        ax.set_xticks(range(len(labels)))
        ax.set_xticklabels([textwrap.fill(label, 14, break_long_words=False) for label in labels], fontsize=7)
        ax.set_ylabel("moderate mAP, 3D R40 (%)")
        ax.set_title(textwrap.fill(title, 75), fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.png")
        fig.savefig(tmp, dpi=110)
        tmp.replace(path)
    finally:
        plt.close(fig)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--group", nargs=2, action="append", metavar=("LABEL", "PATTERN"), required=True,
                   help="a setting and its run folders, with {seed} (the first group is the reference)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--png", default=None, help="bar plot written here")
    p.add_argument("--title", default="SECOND-tiny, 20 % labels: moderate mAP (bars: mean ± std, lines: seeds)")
    args = p.parse_args(argv)
    results = collect([tuple(g) for g in args.group], args.seeds)
    empty = [label for label, runs in results.items() if not runs]
    if empty:
        raise SystemExit(f"paired_runs: error: no finished run (eval/**/result.txt) for {', '.join(empty)}")
    print(table(results, args.seeds))
    if args.png:
        plot(results, args.seeds, Path(args.png), args.title)
        print(f"\nplot: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
