"""CPU capability detection with mocked /proc/cpuinfo texts, thread defaults and dataloader-worker capping."""
import os

import pytest
import torch

from pcdet_trail.utils import cpu_features
from pcdet_trail.utils.cpu_features import (bf16_support, cap_workers, configure_threads, default_num_threads,
                                            force_bf16_requested, parse_cpuinfo_flags, physical_core_count)

SAPPHIRE_RAPIDS = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu vme sse sse2 avx avx2 avx512f avx512bw avx512_bf16 amx_bf16 amx_tile amx_int8

processor\t: 1
flags\t\t: fpu vme sse sse2 avx avx2 avx512f avx512bw avx512_bf16 amx_bf16 amx_tile amx_int8
"""
COOPER_LAKE = "processor : 0\nflags : fpu sse avx2 avx512f avx512_bf16 avx512_vnni\n"
AMX_WITHOUT_TILE = "processor : 0\nflags : fpu sse avx2 avx512f amx_bf16\n"
EPYC_ZEN3 = "processor : 0\nvendor_id : AuthenticAMD\nflags : fpu sse sse2 avx avx2 fma\n"
GRAVITON3 = "processor : 0\nBogoMIPS : 2100.00\nFeatures : fp asimd evtstrm aes sha1 sha2 crc32 atomics bf16 i8mm sve\n"
GRAVITON2 = "processor : 0\nFeatures : fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics\n"


def test_flags_parsed_from_cpuinfo_lines():
    assert {"amx_bf16", "amx_tile", "avx512_bf16"} <= parse_cpuinfo_flags(SAPPHIRE_RAPIDS)
    assert "bf16" in parse_cpuinfo_flags(GRAVITON3)
    assert parse_cpuinfo_flags("no flags here\n") == set()


@pytest.mark.parametrize("text, machine, supported", [
    (SAPPHIRE_RAPIDS, "x86_64", True), (COOPER_LAKE, "x86_64", True), (AMX_WITHOUT_TILE, "x86_64", False),
    (EPYC_ZEN3, "x86_64", False), (GRAVITON3, "aarch64", True), (GRAVITON2, "aarch64", False),
], ids=["amx", "avx512_bf16", "amx-without-tile", "avx2-only", "arm-bf16", "arm-without-bf16"])
def test_bf16_support_from_mocked_flags(text, machine, supported):
    got = bf16_support(cpuinfo_text=text, machine=machine)
    assert got.supported is supported and got.source == "/proc/cpuinfo"
    if supported:
        assert got.missing == "" and got.flags
    else:
        assert got.missing == ("bf16" if machine == "aarch64" else "amx_bf16+amx_tile or avx512_bf16")


def test_live_detection_agrees_with_torch():
    got = bf16_support()
    caps = dict(torch.cpu.get_capabilities()) if hasattr(torch.cpu, "get_capabilities") else None
    if caps is not None and caps.get("architecture", "").startswith("x86"):
        expected = bool(caps.get("avx512_bf16") or (caps.get("amx_bf16") and caps.get("amx_tile")))
        assert got.supported is expected and got.source == "torch"


def test_live_detection_falls_back_to_proc_cpuinfo(monkeypatch, tmp_path):
    monkeypatch.setattr(cpu_features, "_torch_flags", lambda: None)
    fake = tmp_path / "cpuinfo"
    fake.write_text(COOPER_LAKE)
    monkeypatch.setattr(cpu_features, "CPUINFO", fake)
    got = bf16_support(machine="x86_64")
    assert got.supported and got.flags == ("avx512_bf16",) and got.source == "/proc/cpuinfo"


def test_force_env_values():
    assert force_bf16_requested({"PCDET_TRAIL_FORCE_BF16": "1"})
    assert force_bf16_requested({"PCDET_TRAIL_FORCE_BF16": "yes"})
    for value in ("", "0", "false", "off"):
        assert not force_bf16_requested({"PCDET_TRAIL_FORCE_BF16": value})
    assert not force_bf16_requested({})


def _fake_topology(root, cores_of_cpu):
    for cpu, (package, core) in cores_of_cpu.items():
        topo = root / f"cpu{cpu}" / "topology"
        topo.mkdir(parents=True)
        (topo / "physical_package_id").write_text(f"{package}\n")
        (topo / "core_id").write_text(f"{core}\n")
    return root


def test_physical_cores_and_threads_per_process(tmp_path):
    # 8 logical CPUs = 4 cores with 2 hyper-threads each
    root = _fake_topology(tmp_path, {cpu: (0, cpu % 4) for cpu in range(8)})
    assert physical_core_count(range(8), root) == 4
    assert physical_core_count([0, 4], root) == 1  # two siblings of one core
    assert default_num_threads(range(8), processes=1, sys_cpu=root) == 4
    assert default_num_threads(range(8), processes=2, sys_cpu=root) == 2
    assert default_num_threads(range(8), processes=8, sys_cpu=root) == 1
    assert physical_core_count([0, 1], tmp_path / "missing") == 2  # unreadable topology: one core per CPU


def test_configure_threads_respects_omp_num_threads():
    before = torch.get_num_threads()
    threads, note = configure_threads(environ={"OMP_NUM_THREADS": "1"})
    assert threads == before and "OMP_NUM_THREADS" in note and torch.get_num_threads() == before
    try:
        threads, note = configure_threads(processes=10 ** 6, environ={})
        assert threads == 1 == torch.get_num_threads() and "physical cores" in note
    finally:
        torch.set_num_threads(before)


def test_workers_capped_at_available_cpus():
    assert cap_workers(4, cpus={0, 1}) == (2, "--workers 4 capped to 2: this process may use 2 CPU(s) "
                                               "(os.sched_getaffinity)")
    assert cap_workers(2, cpus={0, 1}) == (2, None)
    assert cap_workers(0, cpus={0}) == (0, None)
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert cap_workers(n + 3)[0] == n


def test_capped_loader_prints_no_worker_warning():
    """PyTorch warns when num_workers exceeds the CPUs of the process; the capped count does not."""
    import warnings

    for requested, expect_warning in ((64, True), (cap_workers(64)[0], False)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            loader = torch.utils.data.DataLoader(list(range(4)), batch_size=2, num_workers=requested)
            loader.check_worker_number_rationality()
        assert any("worker" in str(w.message) for w in caught) is expect_warning, requested
