"""Timing helper shared by the op benchmarks (bench_sparse_ops.py, bench_point_ops.py).

Wall time is the headline number; the process CPU time is reported next to it because it moves much
less when other jobs share the cores (with several threads it adds up every thread's time, spinning
OpenMP workers included).
"""
from __future__ import annotations

import statistics
import sys
import time
from typing import Callable, List, NamedTuple, Optional, Tuple


class Timing(NamedTuple):
    wall_ms: float  # median wall-clock time
    cpu_ms: float  # median CPU time of this process


def timed(fn: Callable[[], object], repeats: int, warmup: int = 1,
          budget_s: float = 3.0) -> Tuple[Timing, object]:
    """(median times of up to `repeats` calls after `warmup` calls, last result).

    A slow case stops repeating once its timed calls add up to `budget_s` (at least one is timed).
    """
    result = None
    for _ in range(warmup):  # also compiles the numba kernels / fills caches
        result = fn()
    wall: List[float] = []
    cpu: List[float] = []
    while len(wall) < repeats and (not wall or sum(wall) < budget_s * 1e3):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = fn()
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return Timing(statistics.median(wall), statistics.median(cpu)), result


def timed_or_none(fn: Callable[[], object], repeats: int, warmup: int = 1,
                  budget_s: float = 3.0) -> Optional[Timing]:
    """`timed` for a reference that may not run here (e.g. spconv's CPU backward): None, and a note, if it fails."""
    try:
        return timed(fn, repeats, warmup, budget_s)[0]
    except (AssertionError, RuntimeError, ValueError) as err:
        print(f"# {getattr(fn, '__name__', 'case')} failed: {str(err).splitlines()[0]}", file=sys.stderr)
        return None
