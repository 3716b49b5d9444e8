"""`python -m benchmarks.campaign` (from the repository root): run a plan, list it, or rebuild its report.

    python -m benchmarks.campaign run --plan instrument --protocol v2 --seeds 0 1 2 3 4 --jobs 2 --commit
    python -m benchmarks.campaign list --plan instrument --protocol v2 --seeds 0 1 2 3 4
    python -m benchmarks.campaign report --protocol v2

`run` skips every run whose result file exists (`--results`, default benchmarks/results), runs the rest
`--jobs` at a time at one thread each, writes each result file as its run finishes and, with `--commit`, commits
that file alone (`git commit -- <file>`), so a campaign stopped anywhere resumes on any machine.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import List, Optional, Sequence

from benchmarks.campaign import report
from benchmarks.campaign.plan import INITS, PLANS, RunSpec, build_plan
from benchmarks.campaign.protocols import PROTOCOLS, check_precision, default_protocol, get_protocol, precision_line
from benchmarks.campaign.runner import REPO, Runner
from benchmarks.campaign.store import DEFAULT_RESULTS, ResultStore, spec_of


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("action", choices=("run", "list", "report", "posthoc"))
    p.add_argument("--protocol", default=None, choices=sorted(PROTOCOLS),
                   help="default: v2_s800, in bf16 (v2_s800_bf16) on a CPU with AMX or AVX512-BF16")
    p.add_argument("--plan", default="instrument", choices=PLANS)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--inits", nargs="+", default=["scratch", "supervised", "random_reseed"], choices=INITS,
                   help="--plan main: the inits")
    p.add_argument("--ratios", type=float, nargs="+", default=[0.2], help="--plan main: the label ratios")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time, one thread each")
    p.add_argument("--work", default="output/campaign", help="data, inits and run folders (not committed)")
    p.add_argument("--results", default=str(DEFAULT_RESULTS), help="result files (committed)")
    p.add_argument("--bootstrap", type=int, default=0, help="val-frame bootstrap replicates per evaluation")
    p.add_argument("--paired_bootstrap", type=int, default=0,
                   help="posthoc: val-frame bootstrap replicates of each paired difference to scratch")
    p.add_argument("--last_k", type=int, default=0, help="posthoc: the mean of the last K checkpoints' evaluations")
    p.add_argument("--precise_bn", action="store_true",
                   help="posthoc: evaluate the final and EMA weights with recomputed BatchNorm statistics")
    p.add_argument("--commit", action="store_true", help="git-commit each result file as it lands")
    p.add_argument("--max_runs", type=int, default=None, help="stop after this many new runs")
    p.add_argument("--md", default=None, help="report: also write the tables to this markdown file")
    p.add_argument("--png", default=None, help="report: also save the per-run plot (PNG) here")
    p.add_argument("--readme", default=None, help="report: rewrite the rows between this file's campaign markers")
    p.add_argument("--benchmarks_md", default=None,
                   help="report: rewrite the generated tables between this file's campaign-report markers")
    args = p.parse_args(argv)
    if args.protocol is None:
        args.protocol = default_protocol()
    for r in args.ratios:
        if not 0.0 < r <= 1.0:
            p.error(f"--ratios: {r} is not in (0, 1]")
    if args.jobs < 1:
        p.error("--jobs: expected a positive integer")
    return args


def plan_of(args: argparse.Namespace) -> List[RunSpec]:
    return build_plan(args.plan, args.protocol, args.seeds, args.inits, args.ratios)


def commit_result(path: Path, spec: RunSpec, record: dict, lock: threading.Lock, what: str = "") -> None:
    m = record["metrics"]
    ema = m.get("ema", {}).get("mAP_3d_R40")
    message = (f"campaign {spec.protocol}: {spec.run_id} {what}mAP {m['final']['mAP_3d_R40']:.2f}"
               + (f" (EMA {ema:.2f})" if ema is not None else "") + f", {record['cpu']}")
    with lock:
        for attempt in range(5):  # another process (a second campaign, a post-hoc pass) may hold git's index lock
            try:
                subprocess.run(["git", "add", "-f", str(path)], cwd=str(REPO), check=True)
                staged = subprocess.run(["git", "diff", "--cached", "--quiet", "--", str(path)], cwd=str(REPO))
                if staged.returncode != 0:  # something to commit (not committed by another process already)
                    subprocess.run(["git", "commit", "-q", "-m", message, "--", str(path)], cwd=str(REPO),
                                   check=True)
                return
            except subprocess.CalledProcessError:
                if attempt == 4:
                    raise
                time.sleep(2.0 * (attempt + 1))


def run(args: argparse.Namespace) -> int:
    protocol = get_protocol(args.protocol)
    check_precision(protocol)
    store = ResultStore(Path(args.results))
    runner = Runner(protocol, Path(args.work), store, bootstrap=args.bootstrap)
    plan = plan_of(args)
    for spec in plan:
        if store.has(spec):  # a result of a self-supervised init counts only for the cfg it was made with
            runner.check_fingerprint(spec, store.load(spec))
    todo = [s for s in plan if not store.has(s)]
    if args.max_runs is not None:
        todo = todo[:args.max_runs]
    print(f"[campaign] {args.plan} on {args.protocol}: {len(todo)} runs to go; {precision_line(protocol)}", flush=True)
    lock, counter = threading.Lock(), iter(range(1, len(todo) + 1))

    def one(spec: RunSpec) -> None:
        with lock:
            print(f"[campaign {next(counter)}/{len(todo)}] {spec.run_id}", flush=True)
        if store.has(spec):  # finished by another process since the plan was read
            print(f"[campaign] {spec.run_id}: already done", flush=True)
            return
        record = runner.run(spec)
        if record is None:
            print(f"[campaign] {spec.run_id}: skipped, another process is running it", flush=True)
            return
        m = record["metrics"]
        print(f"[campaign] {spec.run_id}: final {m['final']['mAP_3d_R40']:.2f}, EMA "
              f"{m.get('ema', {}).get('mAP_3d_R40', float('nan')):.2f} ({record['wall_s'] / 60:.1f} min)", flush=True)
        if args.commit:
            commit_result(store.path(spec), spec, record, lock)

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for future in [pool.submit(one, s) for s in todo]:
            future.result()
    print(report.build(store, args.protocol), flush=True)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    if args.action == "run":
        return run(args)
    store = ResultStore(Path(args.results))
    if args.action == "posthoc":
        from benchmarks.campaign.posthoc import posthoc

        runner = Runner(get_protocol(args.protocol), Path(args.work), store)
        lock = threading.Lock()
        on_change = (lambda spec, rec: commit_result(store.path(spec), spec, rec, lock, "post-hoc evaluations, ")) \
            if args.commit else None
        specs = [spec_of(r) for r in store.records(args.protocol)]
        changed = posthoc(runner, specs, args.last_k, args.bootstrap, on_change, args.precise_bn,
                          args.paired_bootstrap)
        print(f"[campaign] posthoc: {changed} records updated", flush=True)
        return 0
    if args.action == "list":
        for spec in plan_of(args):
            print(f"{'done' if store.has(spec) else 'todo'}  {spec.run_id}")
        return 0
    text = report.build(store, args.protocol)
    print(text)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(text)
    if args.readme:
        if not report.update_readme(Path(args.readme), store, args.protocol):
            raise SystemExit(f"campaign: error: {args.readme} has no {report.README_BEGIN} ... {report.README_END} "
                             f"markers")
    if args.benchmarks_md:
        if not report.update_benchmarks_md(Path(args.benchmarks_md), store, args.protocol):
            raise SystemExit(f"campaign: error: {args.benchmarks_md} has no {report.REPORT_BEGIN} ... "
                             f"{report.REPORT_END} markers")
    if args.png:
        saved = report.plot(store, args.protocol, Path(args.png))
        print(f"[campaign] plot: {saved}" if saved else "[campaign] plot: no runs at 20 % yet")
    return 0


if __name__ == "__main__":
    sys.exit(main())
