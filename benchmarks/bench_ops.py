"""All 3D-op benchmarks in one table: ours vs a reference measured in the same run, the ratio, the target.

    python benchmarks/bench_ops.py [--threads 2]

Rows come from `bench_sparse_ops.run` (sparse conv, voxelization; reference spconv 2.3.8 CPU, 'n/a'
when it is not installed) and `bench_point_ops.run` (point and box ops). Both follow one contract:
`run(threads: int) -> list[dict(op=str, ours_ms=float, ref_name=str, ref_ms=float | None)]`, with the
optional keys ours_cpu_ms / ref_cpu_ms (process CPU time) and the issue's target for the row:
`target_ratio` (ours / reference at most this) or `target_ms` (ours at most this many ms).
A verdict is given on wall time and on CPU time (the machine may be shared: CPU time is the steadier).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Dict, List, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

SOURCES = ["bench_sparse_ops", "bench_point_ops"]


def collect(threads: int) -> List[Dict]:
    rows: List[Dict] = []
    for name in SOURCES:
        try:
            module = importlib.import_module(name)
        except ImportError as err:
            print(f"# {name} skipped: {err}", file=sys.stderr)
            continue
        rows.extend(module.run(threads))
    return rows


def _ms(value: Optional[float]) -> str:
    return f"{value:.2f}" if value is not None else "n/a"


def _target_text(row: Dict) -> str:
    if row.get("target_ratio") is not None:
        return f"<= {row['target_ratio']:.1f}x ref"
    if row.get("target_ms") is not None:
        return f"<= {row['target_ms']:g} ms"
    return "-"


def _verdict(row: Dict, ours: Optional[float], ref: Optional[float]) -> str:
    """'pass' / 'FAIL' of one timing against the row's target; 'n/a' when it cannot be judged."""
    if row.get("target_ratio") is not None:
        if ours is None or not ref:
            return "n/a"
        return "pass" if ours / ref <= row["target_ratio"] else "FAIL"
    if row.get("target_ms") is not None:
        return "n/a" if ours is None else ("pass" if ours <= row["target_ms"] else "FAIL")
    return "-"


def format_table(rows: List[Dict], threads: int) -> str:
    lines = [f"| op ({threads} CPU threads) | ours ms | ours CPU ms | reference | ref ms | ref CPU ms | ours / ref "
             f"| target | wall | CPU |",
             "|---|---:|---:|---|---:|---:|---:|---|---|---|"]
    for row in rows:
        ref_ms = row.get("ref_ms")
        ratio = f"{row['ours_ms'] / ref_ms:.2f}x" if ref_ms else "n/a"
        verdicts = [_verdict(row, row["ours_ms"], ref_ms),
                    _verdict(row, row.get("ours_cpu_ms"), row.get("ref_cpu_ms"))]
        lines.append(f"| {row['op']} | {_ms(row['ours_ms'])} | {_ms(row.get('ours_cpu_ms'))} | {row['ref_name']} | "
                     f"{_ms(ref_ms)} | {_ms(row.get('ref_cpu_ms'))} | {ratio} | {_target_text(row)} | "
                     f"{verdicts[0]} | {verdicts[1]} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch threads for ours and the references")
    args = parser.parse_args()
    import torch

    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"# torch {torch.__version__}, {os.cpu_count()} CPU cores, load average {load} (1/5/15 min)")
    print(format_table(collect(args.threads), args.threads))


if __name__ == "__main__":
    main()
