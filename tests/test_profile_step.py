"""benchmarks/profile_step.py on a handful of simulated frames: the three phases timed, every top-level module
of the detector in the forward table, op shares per phase that add up to at most the whole phase."""
import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import profile_step  # noqa: E402


@pytest.mark.parametrize("job,modules", [("second", {"MeanVFE", "VoxelBackBone8x", "HeightCompression",
                                                      "BaseBEVBackbone", "AnchorHeadSingle"})])
def test_profile_of_one_step(tmp_path, capsys, job, modules):
    out = tmp_path / "profile.json"
    profile_step.main(["--job", job, "--steps", "2", "--warmup", "1", "--frames", "4", "--top", "5",
                       "--work_dir", str(tmp_path), "--json", str(out)])
    result = json.loads(out.read_text())
    assert set(result["phases_ms"]) == {"data", "forward", "backward", "optimizer"}
    assert all(ms > 0 for ms in result["phases_ms"].values())
    assert set(result["modules_ms"]) == modules
    assert sum(result["modules_ms"].values()) <= result["phases_ms"]["forward"] * 1.05
    for phase in profile_step.PHASES:
        shares = [share for _, _, share in result["ops"][phase]]
        assert 0 < len(shares) <= 5 and 0 < sum(shares) <= 1.0 + 1e-9 and shares == sorted(shares, reverse=True)
    assert any(name == "aten::mm" for name, _, _ in result["ops"]["backward"])  # the sparse conv GEMMs
    printed = capsys.readouterr().out
    assert "| forward |" in printed and "| VoxelBackBone8x |" in printed and "(outside module_list" in printed


def test_bad_step_counts_are_refused():
    with pytest.raises(SystemExit):
        profile_step.main(["--steps", "0"])
