"""numba is optional: with it hidden (an import hook) or disabled (PCDET_TRAIL_NO_NUMBA=1), every op runs its
torch path in a subprocess and gives the numba path's results.

Integer outputs (voxels, rule books, neighbour and FPS indices, NMS keep lists) and the IoU / KITTI AP
values are identical; sparse-conv features and gradients equal to float32 rounding (the torch path sums
in a different order).
"""
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from pcdet_trail.ops import _numba

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
CASES = os.path.join(HERE, "no_numba_cases.py")
FLOAT_SUMS = ("conv_features", "conv_grad_input", "conv_grad_weight")  # summation order differs

pytestmark = pytest.mark.skipif(not _numba.AVAILABLE, reason="numba is not importable here: nothing to compare")


def run_cases(tmp_path, part: str, hide: bool = True):
    """Run no_numba_cases.py for `part` in a fresh interpreter: (returncode, results dict or None, stderr)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([REPO, os.environ.get("PYTHONPATH", "")]), OMP_NUM_THREADS="1")
    path = tmp_path / f"{part}.npz"
    args = [sys.executable, CASES, str(path), part] + (["--hide"] if hide else [])
    proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        return proc.returncode, None, proc.stderr
    with np.load(path) as data:
        return 0, {k: data[k] for k in data.files}, proc.stderr


def numba_side(part: str):
    sys.path.insert(0, HERE)
    try:
        import no_numba_cases
    finally:
        sys.path.remove(HERE)
    return {"ops": no_numba_cases.compute_ops, "kitti_eval": no_numba_cases.compute_kitti_eval}[part]()


def fallback_lines(stderr: str):
    return [line for line in stderr.splitlines() if "run their torch paths" in line]


def assert_same(hidden: dict, expected: dict) -> None:
    assert not hidden.pop("numba_available") and not hidden.pop("numba_imported")
    assert set(hidden) == set(expected)
    for key, value in expected.items():
        got = hidden[key]
        assert got.shape == value.shape and got.dtype == value.dtype, key
        if key in FLOAT_SUMS:
            np.testing.assert_allclose(got, value, rtol=1e-5, atol=1e-5, err_msg=key)
        else:
            np.testing.assert_array_equal(got, value, err_msg=key)


def test_ops_without_numba_give_the_same_results(tmp_path):
    status, hidden, stderr = run_cases(tmp_path, "ops")
    assert status == 0, stderr[-3000:]
    lines = fallback_lines(stderr)
    assert len(lines) == 1 and "numba is not importable" in lines[0] and "slower" in lines[0], stderr[-2000:]
    expected = numba_side("ops")
    assert 0 < len(expected["nms"]) < 300 and (expected["ball_count"] > 0).mean() > 0.5  # non-trivial cases
    assert_same(hidden, expected)


def test_kitti_evaluator_without_numba_gives_the_same_results(tmp_path):
    status, hidden, stderr = run_cases(tmp_path, "kitti_eval")
    culprit = re.findall(r'File "([^"]*pcdet_trail/(?!ops/)[^"]*)", line \d+, in <module>\s+import numba', stderr)
    if status != 0 and culprit:
        pytest.fail(f"{os.path.relpath(culprit[-1], REPO)} imports numba at module top (use "
                    "pcdet_trail.ops._numba.njit / use_kernels), so pcdet_trail.datasets cannot import without it")
    assert status == 0, stderr[-3000:]
    expected = numba_side("kitti_eval")
    assert expected["kitti_values"].max() > 10  # the case really matches boxes
    assert_same(hidden, expected)


def test_env_switch_disables_numba_and_explicit_backend_is_a_clear_error():
    code = "\n".join([
        "import sys, torch",
        "from pcdet_trail.ops import _numba",
        "from pcdet_trail.ops.iou3d_nms.iou3d_nms_utils import nms_gpu",
        "from pcdet_trail.ops.spconv import rulebook",
        "nms_gpu(torch.rand(20, 7), torch.rand(20), 0.5)",
        "nms_gpu(torch.rand(20, 7), torch.rand(20), 0.5)",
        "print(_numba.AVAILABLE, 'numba' in sys.modules)",
        "try:",
        "    rulebook.build_subm_rulebook(torch.zeros((1, 4), dtype=torch.int32), [4, 4, 4], [3, 3, 3], [1, 1, 1],",
        "                                 backend='numba')",
        "except ValueError as err:",
        "    print(err)",
    ])
    env = dict(os.environ, PCDET_TRAIL_NO_NUMBA="1", PYTHONPATH=REPO)
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    flags, message = proc.stdout.splitlines()
    assert flags.split() == ["False", "False"]  # numba is not even imported
    assert message.startswith("rule book: backend 'numba' requested but PCDET_TRAIL_NO_NUMBA=1")
    lines = fallback_lines(proc.stderr)
    assert len(lines) == 1 and "PCDET_TRAIL_NO_NUMBA=1" in lines[0]  # one line, however many calls
