"""All 3D-op benchmarks in one table: ours vs the reference measured in the same run, and the ratio.

    python benchmarks/bench_ops.py [--threads 2]

Rows come from `bench_sparse_ops.run` (sparse conv, voxelization; reference spconv 2.3.8 CPU) and,
when importable, `bench_point_ops.run` (point and box ops). Both follow one contract:
`run(threads: int) -> list[dict(op=str, ours_ms=float, ref_name=str, ref_ms=float | None)]`.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Dict, List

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


def format_table(rows: List[Dict], threads: int) -> str:
    lines = [f"| op ({threads} CPU threads) | ours ms | reference | ref ms | ours / ref |", "|---|---:|---|---:|---:|"]
    for row in rows:
        ref_ms = row.get("ref_ms")
        ratio = f"{row['ours_ms'] / ref_ms:.2f}x" if ref_ms else "-"
        ref_text = f"{ref_ms:.2f}" if ref_ms is not None else "n/a"
        lines.append(f"| {row['op']} | {row['ours_ms']:.2f} | {row['ref_name']} | {ref_text} | {ratio} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch threads for ours and the references")
    args = parser.parse_args()
    print(format_table(collect(args.threads), args.threads))


if __name__ == "__main__":
    main()
