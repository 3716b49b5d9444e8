"""glibc malloc tuning (pcdet_trail/utils/malloc_tuning.py): the freed memory of large tensors is reused instead of
faulted in again, and a training step is bit-identical with and without it."""
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from pcdet_trail.utils import malloc_tuning

REPO = Path(__file__).resolve().parents[2]
GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
needs_glibc = pytest.mark.skipif(not GLIBC, reason="mallopt tuning applies to Linux glibc only")

FAULTS = r'''
import resource, sys, torch
from pcdet_trail.utils.malloc_tuning import tune_malloc
note = tune_malloc()
def step():  # a training step in small: a few large tensors, filled, then all freed
    tensors = [torch.empty(n).fill_(1.0) for n in (4 << 20, 2 << 20, 3 << 20, 1 << 20)]  # 16 + 8 + 12 + 4 MiB
    return sum(float(t[0]) for t in tensors)
for _ in range(2):  # warm: the heap grows to the step's size once
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    step()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(note)
'''

STEPS = r'''
import json, resource, sys, torch
sys.path.insert(0, sys.argv[1])
from pathlib import Path
from collections import defaultdict
from benchmarks.profile_step import build, load_batches, simulated, train_step, _null
from pcdet_trail.utils.malloc_tuning import tune_malloc
tune_malloc()
torch.set_num_threads(1)
model, optimizer, loader, cfg = build("pointrcnn", simulated(Path(sys.argv[2]), 4))
faults = []
for batch in load_batches(loader, 3)[0]:
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    train_step(model, optimizer, batch, cfg, lambda m: _null(), defaultdict(list))
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
state = {k: v.double().sum().item() for k, v in model.state_dict().items() if v.is_floating_point()}
print(json.dumps({"faults": faults[-1], "state": state}))
'''


def _run(code: str, *args: str, tuning: str, **extra_env: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", **{malloc_tuning.ENV: tuning}, **extra_env)
    proc = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, cwd=str(REPO))
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@needs_glibc
def test_freed_large_tensors_are_reused_not_faulted_again():
    tuned = _run(FAULTS, tuning="1").splitlines()
    # the control: every large block mmapped afresh, as glibc's default does until its dynamic threshold has grown
    # past the block (how far it has grown depends on the process's history, so the default itself is no control)
    mapped = _run(FAULTS, tuning="0", MALLOC_MMAP_THRESHOLD_="65536").splitlines()
    pages = 5 * (40 << 20) // 4096  # what five steps of fresh mappings cost
    assert int(tuned[0]) < 0.5 * pages, tuned  # (posix_memalign's padding lets some requests miss a freed block)
    assert int(mapped[0]) > 0.8 * pages, mapped  # the counter sees fresh mappings: the cost the tuning removes
    assert tuned[1].startswith("malloc: freed memory kept for reuse") and "=0" in mapped[1]


@needs_glibc
@pytest.mark.slow
def test_training_steps_are_bit_identical_and_fault_less(tmp_path):
    """Three PointRCNN-tiny steps: the same weights bit for bit, and the last step's page faults (55 000 a step
    with glibc's defaults on an AMD EPYC VM) mostly gone."""
    data = tmp_path / "kitti"
    tuned = json.loads(_run(STEPS, str(REPO), str(data), tuning="1").splitlines()[-1])
    default = json.loads(_run(STEPS, str(REPO), str(data), tuning="0").splitlines()[-1])
    assert tuned["state"] == default["state"] and len(tuned["state"]) > 50
    assert tuned["faults"] < 0.25 * default["faults"], (tuned["faults"], default["faults"])


def test_off_switch_and_the_note_once_per_process(monkeypatch):
    assert not malloc_tuning.enabled({malloc_tuning.ENV: "0"}) and malloc_tuning.enabled({})
    monkeypatch.setattr(malloc_tuning, "_STATE", {})
    assert malloc_tuning.tune_malloc({malloc_tuning.ENV: "off"}) == f"malloc: glibc defaults ({malloc_tuning.ENV}=0)"
    assert malloc_tuning.tune_malloc({}) == f"malloc: glibc defaults ({malloc_tuning.ENV}=0)"  # once per process
    monkeypatch.setattr(malloc_tuning, "_STATE", {})
    monkeypatch.setattr(malloc_tuning, "_libc", lambda: None)
    assert malloc_tuning.tune_malloc({}).startswith("malloc: defaults (not Linux glibc")
