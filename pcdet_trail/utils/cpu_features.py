"""What this CPU can do, and what the training/evaluation processes should take from it.

* bf16: whether the CPU has native bfloat16 matrix instructions (x86: AMX `amx_bf16` + `amx_tile`, or
  `avx512_bf16`; ARM64: `bf16`). Elsewhere oneDNN emulates bf16, which is correct but slower than float32,
  so `--use_amp` stays in float32 there unless forced (env `PCDET_TRAIL_FORCE_BF16=1`, for accuracy checks).
  The flags come from torch's own query (`torch.cpu.get_capabilities()`, cpuinfo) when it has one, else from
  the `flags` / `Features` line of /proc/cpuinfo on Linux.
* threads: physical cores among the CPUs this process may run on (`os.sched_getaffinity`), divided by the
  processes of this node (`LOCAL_WORLD_SIZE`, set by torchrun); respected as given when OMP_NUM_THREADS is set.
* dataloader workers: capped at the CPUs this process may run on, so PyTorch's "will create N worker
  processes ... suggested max number of worker" warning no longer appears.
"""
from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Dict, FrozenSet, Iterable, NamedTuple, Optional, Set, Tuple

import torch

FORCE_BF16_ENV = "PCDET_TRAIL_FORCE_BF16"
CPUINFO = Path("/proc/cpuinfo")
SYS_CPU = Path("/sys/devices/system/cpu")

# one of these sets, all present, means native bf16 GEMMs
_X86_BF16_SETS: Tuple[FrozenSet[str], ...] = (frozenset({"amx_bf16", "amx_tile"}), frozenset({"avx512_bf16"}))
_ARM_BF16_SETS: Tuple[FrozenSet[str], ...] = (frozenset({"bf16"}),)
_ALL_BF16_FLAGS = ("amx_bf16", "amx_tile", "avx512_bf16", "bf16")


class Bf16Support(NamedTuple):
    """`supported`: native bf16 instructions; `flags`: the bf16 flags found; `missing`: what would be needed;
    `source`: where the flags came from ('torch' / '/proc/cpuinfo' / 'none')."""
    supported: bool
    flags: Tuple[str, ...]
    missing: str
    source: str


def parse_cpuinfo_flags(text: str) -> Set[str]:
    """Flags of the first processor in a /proc/cpuinfo text (x86 `flags`, ARM64 `Features`), lower case."""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            return {flag.strip().lower() for flag in value.split() if flag.strip()}
    return set()


def _torch_flags() -> Optional[Set[str]]:
    """bf16-related flags as torch's cpuinfo sees them, or None when this torch has no such query."""
    query = getattr(getattr(torch, "cpu", None), "get_capabilities", None)
    if query is None:
        return None
    try:
        caps = dict(query())
    except (RuntimeError, AttributeError):
        return None
    return {name for name in _ALL_BF16_FLAGS if caps.get(name) is True}


def _arch(machine: Optional[str] = None) -> str:
    machine = (machine or platform.machine()).lower()
    return "arm64" if machine in ("aarch64", "arm64") else "x86" if machine in ("x86_64", "amd64", "i686") else machine


def bf16_support(cpuinfo_text: Optional[str] = None, machine: Optional[str] = None) -> Bf16Support:
    """Does this CPU have native bf16 GEMM instructions? `cpuinfo_text` / `machine` replace the live
    /proc/cpuinfo and `platform.machine()` (tests mock them); without them torch's query is tried first."""
    flags, source = None, "none"
    if cpuinfo_text is None:
        flags = _torch_flags()
        source = "torch" if flags is not None else source
        if flags is None and CPUINFO.is_file():
            cpuinfo_text = CPUINFO.read_text(errors="replace")
    if flags is None and cpuinfo_text is not None:
        flags, source = parse_cpuinfo_flags(cpuinfo_text) & set(_ALL_BF16_FLAGS), "/proc/cpuinfo"
    flags = flags or set()
    arch = _arch(machine)
    needed = _ARM_BF16_SETS if arch == "arm64" else _X86_BF16_SETS
    supported = any(group <= flags for group in needed)
    missing = " or ".join("+".join(sorted(group)) for group in needed)
    return Bf16Support(supported, tuple(sorted(flags)), "" if supported else missing, source)


def force_bf16_requested(environ: Optional[Dict[str, str]] = None) -> bool:
    """PCDET_TRAIL_FORCE_BF16=1 (any value but '', '0', 'false', 'no'): bf16 autocast even without the flags."""
    value = (os.environ if environ is None else environ).get(FORCE_BF16_ENV, "")
    return value.strip().lower() not in ("", "0", "false", "no", "off")


# ------------------------------------------------------------------------------------------------ cores
def available_cpus() -> Set[int]:
    """Logical CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return set(os.sched_getaffinity(0))
    return set(range(os.cpu_count() or 1))


def physical_core_count(cpus: Iterable[int], sys_cpu: Path = SYS_CPU) -> int:
    """Physical cores behind the logical CPUs `cpus` (sysfs package/core ids; each CPU its own core when
    the topology is not readable)."""
    cores = set()
    for cpu in cpus:
        topo = sys_cpu / f"cpu{cpu}" / "topology"
        try:
            cores.add((topo.joinpath("physical_package_id").read_text().strip(),
                       topo.joinpath("core_id").read_text().strip()))
        except OSError:
            cores.add(("cpu", str(cpu)))
    return max(len(cores), 1)


def local_world_size(environ: Optional[Dict[str, str]] = None) -> int:
    env = os.environ if environ is None else environ
    try:
        return max(int(env.get("LOCAL_WORLD_SIZE", "1")), 1)
    except ValueError:
        return 1


def default_num_threads(cpus: Optional[Iterable[int]] = None, processes: Optional[int] = None,
                        sys_cpu: Path = SYS_CPU) -> int:
    """Physical cores available to this process / processes on this node, at least 1."""
    cpus = available_cpus() if cpus is None else set(cpus)
    processes = local_world_size() if processes is None else max(int(processes), 1)
    return max(physical_core_count(cpus, sys_cpu) // processes, 1)


def configure_threads(processes: Optional[int] = None, environ: Optional[Dict[str, str]] = None) -> Tuple[int, str]:
    """Set torch's intra-op threads to `default_num_threads` unless OMP_NUM_THREADS is set;
    returns (threads, one line saying why)."""
    env = os.environ if environ is None else environ
    if env.get("OMP_NUM_THREADS", "").strip():
        return torch.get_num_threads(), f"torch threads: {torch.get_num_threads()} (OMP_NUM_THREADS is set)"
    processes = local_world_size(env) if processes is None else processes
    threads = default_num_threads(processes=processes)
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return threads, (f"torch threads: {threads} (physical cores available / {processes} process(es) on this node; "
                     f"set OMP_NUM_THREADS to override)")


def cap_workers(requested: int, cpus: Optional[Iterable[int]] = None) -> Tuple[int, Optional[str]]:
    """(workers, note): at most the CPUs this process may use (PyTorch's own suggestion); note is None when
    nothing was capped."""
    limit = len(available_cpus() if cpus is None else set(cpus))
    requested = int(requested)
    if requested <= limit:
        return requested, None
    return limit, (f"--workers {requested} capped to {limit}: this process may use {limit} CPU(s) "
                   f"(os.sched_getaffinity)")
