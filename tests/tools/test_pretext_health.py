"""`python -m pcdet_trail.tools.pretext_health`: the shortcut measures of a run's scalar log, and its verdict."""
import json

from pcdet_trail.tools import pretext_health


def _write_run(run_dir, geometry_cost: float, steps=200, interval=20):
    log = run_dir / "tensorboard"
    log.mkdir(parents=True)
    lines = []
    for step in range(1, steps + 1):
        acc = min(95.0, step * 0.4)
        lines.append({"tag": "train/loss", "step": step, "value": 5.0 - step / 100})
        lines.append({"tag": "train/ipd_acc", "step": step, "value": acc})
        if step == 1 or step % interval == 0:
            lines.append({"tag": "train/ipd_acc_geometry_permuted", "step": step, "value": max(acc - geometry_cost, 0)})
            lines.append({"tag": "train/ipd_acc_features_permuted", "step": step, "value": 0.5})
            lines.append({"tag": "train/ipd_acc_chance", "step": step, "value": 0.39})
    (log / "scalars.jsonl").write_text("".join(json.dumps(dict(r, wall_time=0.0)) + "\n" for r in lines))


def test_a_run_that_uses_its_descriptor_passes(tmp_path, capsys):
    _write_run(tmp_path / "used", geometry_cost=30.0)
    assert pretext_health.main([str(tmp_path / "used")]) == 0
    out = capsys.readouterr().out
    assert "| 200 | 80.0 | 50.0 | 0.5 | 0.39 |" in out and "pretext health: PASSED" in out
    assert "backbone used: yes" in out
    records = pretext_health.shortcut_records(tmp_path / "used" / "tensorboard")
    assert [r["step"] for r in records] == [1] + list(range(20, 201, 20))


def test_a_run_solved_by_the_backbone_alone_fails(tmp_path, capsys):
    _write_run(tmp_path / "ignored", geometry_cost=1.0)
    assert pretext_health.main([str(tmp_path / "ignored")]) == 1
    out = capsys.readouterr().out
    assert "descriptor used: NO" in out and "pretext health: FAILED" in out


def test_a_run_without_measures_is_a_clear_error(tmp_path, capsys):
    assert pretext_health.main([str(tmp_path)]) == 2
    assert "pretext_health: error:" in capsys.readouterr().err
