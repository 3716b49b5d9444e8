"""The default arithmetic of the quickstart and the campaign (issue 36 item 4): bf16 where the CPU has native bf16
and it was measured, float32 elsewhere, each with its reason; a bf16 protocol refuses a CPU that would run it in
float32 under the bf16 name."""
import pytest

from benchmarks.campaign.protocols import (PROTOCOLS, check_precision, default_protocol, get_protocol,
                                           precision_line)
from pcdet_trail.engine.precision import choose
from pcdet_trail.utils.cpu_features import FORCE_BF16_ENV, Bf16Support

HAS = Bf16Support(True, ("avx512_bf16",), "", "/proc/cpuinfo")
HAS_NOT = Bf16Support(False, (), "amx_bf16+amx_tile or avx512_bf16", "/proc/cpuinfo")


def test_auto_is_bf16_only_on_a_cpu_with_bf16_instructions(monkeypatch):
    monkeypatch.delenv(FORCE_BF16_ENV, raising=False)
    fast = choose("auto", "cpu", HAS)
    assert fast.use_amp and fast.name == "bf16" and "avx512_bf16" in fast.reason and "--precision fp32" in fast.reason
    slow = choose("auto", "cpu", HAS_NOT)
    assert not slow.use_amp and slow.name == "float32" and "no amx_bf16+amx_tile or avx512_bf16" in slow.reason
    cuda = choose("auto", "cuda", HAS)
    assert not cuda.use_amp and "not measured" in cuda.reason


def test_asked_for_precisions(monkeypatch):
    monkeypatch.delenv(FORCE_BF16_ENV, raising=False)
    assert choose("fp32", "cpu", HAS) == (False, "float32", "float32 (asked for)")
    assert choose("bf16", "cpu", HAS).name == "bf16" and "asked for" in choose("bf16", "cpu", HAS).reason
    refused = choose("bf16", "cpu", HAS_NOT)  # resolve_amp would run float32: say so, do not pass --use_amp
    assert not refused.use_amp and refused.name == "float32" and FORCE_BF16_ENV in refused.reason
    monkeypatch.setenv(FORCE_BF16_ENV, "1")
    emulated = choose("bf16", "cpu", HAS_NOT)
    assert emulated.use_amp and emulated.name == "bf16" and "emulated" in emulated.reason
    assert choose("bf16", "cuda", HAS_NOT)[:2] == (True, "float16")  # --use_amp on CUDA is OpenPCDet's fp16
    with pytest.raises(ValueError, match="'fp16' is not one of auto, fp32, bf16"):
        choose("fp16", "cpu", HAS)


def test_protocol_precision_default_and_line():
    assert get_protocol("v2_s800_bf16").precision == "bf16"
    assert {p.precision for n, p in PROTOCOLS.items() if n != "v2_s800_bf16"} == {"float32"}
    assert default_protocol(HAS) == "v2_s800_bf16" and default_protocol(HAS_NOT) == "v2_s800"
    assert precision_line(get_protocol("v2_s800_bf16"), HAS).startswith("bf16 autocast")
    line = precision_line(get_protocol("v2_s800"), HAS_NOT)
    assert line.startswith("float32 (protocol v2_s800; its bf16 runs are v2_s800_bf16") and "has no" in line


def test_a_bf16_protocol_refuses_a_cpu_without_bf16():
    with pytest.raises(SystemExit, match="fine-tunes in bf16, and this CPU has no .* Run 'v2_s800' instead"):
        check_precision(get_protocol("v2_s800_bf16"), HAS_NOT, force=False)
    check_precision(get_protocol("v2_s800_bf16"), HAS_NOT, force=True)  # emulated on purpose: allowed
    check_precision(get_protocol("v2_s800_bf16"), HAS, force=False)
    check_precision(get_protocol("v2_s800"), HAS_NOT, force=False)  # float32 runs anywhere
