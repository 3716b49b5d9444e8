"""benchmarks/bench_step_ab.py: a pinned commit unpacked beside this checkout, both timed by workers that import
their own code, the table's ratios from the medians."""
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import bench_step_ab  # noqa: E402


def _git_ok() -> bool:
    return subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _git_ok(), reason="needs the repository's git history (a source archive has none)")
def test_unpack_gives_the_commits_tree_and_refuses_unknown_refs(tmp_path):
    tree = bench_step_ab.unpack("HEAD", tmp_path / "ref")
    assert (tree / "pcdet_trail" / "__init__.py").is_file() and (tree / "cfgs" / "kitti_models").is_dir()
    assert not (tree / ".git").exists()
    with pytest.raises(SystemExit, match="cannot unpack commit 'no-such-ref'"):
        bench_step_ab.unpack("no-such-ref", tmp_path / "bad")


def test_table_gives_speed_ups_against_the_pinned_commit():
    result = {"ref": "abc", "ours": "def", "threads": 1,
              "machine": {"cpu": "CPU X", "cpu_flags": ["avx2"], "torch": "2.13.0"},
              "rows": [{"job": "second", "precision": "fp32", "ref_cpu_ms": 1200.0, "ours_cpu_ms": 1000.0,
                        "ref_wall_ms": 1300.0, "ours_wall_ms": 1300.0, "steps": 4},
                       {"job": "second", "precision": "bf16", "ref_cpu_ms": 900.0, "ours_cpu_ms": 600.0,
                        "ref_wall_ms": 1000.0, "ours_wall_ms": 500.0, "steps": 4}]}
    text = bench_step_ab.table(result)
    assert "CPU X [avx2]" in text
    assert "| second | fp32 | 1200 | 1000 | 1.20x | 1300 | 1300 | 1.00x | 1.20x |" in text
    assert "| second | bf16 | 900 | 600 | 1.50x | 1000 | 500 | 2.00x | 2.00x |" in text


@pytest.mark.slow
def test_a_worker_times_real_steps_of_this_checkout(tmp_path):
    from benchmarks.profile_step import simulated

    data = simulated(tmp_path / "kitti", 4)
    times = bench_step_ab.time_cell(REPO, "second", data, "fp32", steps=1, threads=1)
    assert len(times["cpu"]) == len(times["wall"]) == 1 and times["cpu"][0] > 0
    with pytest.raises(SystemExit, match="worker on"):
        bench_step_ab.time_cell(tmp_path, "second", data, "fp32", steps=1, threads=1)  # no code there
