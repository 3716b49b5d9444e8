"""benchmarks/bench_detectors.py on a few simulated frames: a row per detector with positive timings, the
reference measured first and last, ratios against it in the table."""
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import bench_detectors  # noqa: E402


def test_two_detectors_against_the_reference(tmp_path, capsys):
    out = tmp_path / "speed.json"
    bench_detectors.main(["--eval_frames", "1", "--train_steps", "1", "--only", "Part-A2-Anchor",
                          "--work_dir", str(tmp_path), "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert list(rows) == ["SECOND", "Part-A2-Anchor"]
    for row in rows.values():
        assert row["eval_ms_per_frame"] > 0 and row["train_ms_per_step"] > 0
    ref = rows["SECOND"]
    assert len(ref["eval_ms_per_frame_first_last"]) == 2
    assert ref["train_ms_per_step"] == sum(ref["train_ms_per_step_first_last"]) / 2
    table = capsys.readouterr().out
    ratio = rows["Part-A2-Anchor"]["train_ms_per_step"] / ref["train_ms_per_step"]
    assert f"| {ratio:.2f} |" in table and "| 1.00 | 1.00 |" in table
