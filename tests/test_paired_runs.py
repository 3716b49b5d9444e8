"""benchmarks/paired_runs.py: scores read from each run's newest result.txt, differences paired by seed against the
first group (mean ± standard error, seeds above), the table and the plot; a group without runs is one error line."""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("paired_runs", REPO / "benchmarks" / "paired_runs.py")
pr = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = pr
spec.loader.exec_module(pr)


def _result_text(car: float, ped: float, cyc: float) -> str:
    """A KITTI result string with the strict R40 sets (moderate = the middle value)."""
    rows = []
    for name, thresh, ap in (("Car", "0.70, 0.70, 0.70", car), ("Pedestrian", "0.50, 0.50, 0.50", ped),
                             ("Cyclist", "0.50, 0.50, 0.50", cyc)):
        rows += [f"{name} AP_R40@{thresh}:", f"bbox AP:{ap + 9:.4f}, {ap + 5:.4f}, {ap + 1:.4f}",
                 f"bev  AP:{ap + 8:.4f}, {ap + 4:.4f}, {ap:.4f}", f"3d   AP:{ap + 7:.4f}, {ap:.4f}, {ap - 1:.4f}"]
    return "\n".join(rows) + "\n"


def _run(root: Path, name: str, seed: int, car: float, ped: float, cyc: float = 0.0, epoch: int = 100) -> None:
    folder = root / f"{name}_s{seed}" / "eval" / "eval_with_train" / f"epoch_{epoch}" / "val"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "result.txt").write_text(_result_text(car, ped, cyc))


def test_table_pairs_by_seed_against_the_first_group(tmp_path, capsys):
    for seed, (car, ped) in enumerate([(30.0, 9.0), (36.0, 15.0), (33.0, 3.0)]):
        _run(tmp_path, "scratch", seed, car, ped)
    for seed, (car, ped) in enumerate([(33.0, 12.0), (36.0, 21.0)]):  # seed 2 not finished
        _run(tmp_path, "trail", seed, car, ped)
    old = tmp_path / "trail_s0" / "eval" / "eval_with_train" / "epoch_50" / "val"  # an older evaluation
    old.mkdir(parents=True)
    (old / "result.txt").write_text(_result_text(0.0, 0.0, 0.0))
    os.utime(old / "result.txt", (1, 1))
    png = tmp_path / "bars.png"
    assert pr.main(["--seeds", "0", "1", "2", "--png", str(png),
                    "--group", "scratch", str(tmp_path / "scratch_s{seed}"),
                    "--group", "TraIL-Det", str(tmp_path / "trail_s{seed}")]) == 0
    text = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in text.splitlines() if line.startswith("| ") and "setting" not in line}
    assert rows["scratch"][:3] == ["13.00", "17.00", "12.00"]  # (car + ped + 0) / 3
    assert rows["TraIL-Det"][:3] == ["15.00", "19.00", "—"]
    # per-seed differences +2 and +2 (seeds 0, 1): mean +2.00, standard error 0, above in 2 of 2
    assert rows["TraIL-Det"][-2] == "+2.00 ± 0.00 (above in 2/2)"
    assert rows["TraIL-Det"][-1] == "[+2.00, +2.00]" and rows["scratch"][-1] == "—"  # SE 0: a point interval
    assert rows["TraIL-Det"][4:7] == ["34.50", "16.50", "0.00"]  # per-class means
    assert png.is_file() and png.stat().st_size > 1000 and not list(tmp_path.glob("*.tmp.png"))


def test_standard_error_of_the_paired_differences():
    ref = {0: {"mAP": 10.0}, 1: {"mAP": 10.0}, 2: {"mAP": 10.0}}
    group = {0: {"mAP": 11.0}, 1: {"mAP": 13.0}, 2: {"mAP": 9.0}}
    mean, se, above, n = pr.paired_difference(group, ref)
    assert (mean, above, n) == (1.0, 2, 3)
    assert se == pytest.approx(2.0 / 3 ** 0.5)  # std (ddof 1) of +1, +3, -1 is 2
    lo, hi = pr.interval95(mean, se, n)
    assert hi - mean == pytest.approx(4.302653 * se, rel=1e-5) and mean - lo == pytest.approx(hi - mean)  # t(0.975, 2)


def test_a_group_without_runs_or_without_seed_placeholder_is_one_error(tmp_path):
    _run(tmp_path, "scratch", 0, 30.0, 9.0)
    with pytest.raises(SystemExit, match="no finished run .* for missing"):
        pr.main(["--seeds", "0", "--group", "scratch", str(tmp_path / "scratch_s{seed}"),
                 "--group", "missing", str(tmp_path / "nothing_s{seed}")])
    with pytest.raises(SystemExit, match="has no {seed}"):
        pr.main(["--group", "scratch", str(tmp_path / "scratch_s0")])
