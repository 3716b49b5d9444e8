"""benchmarks/finetune_drift.py: the per-block drift of crafted weights (none, a doubling, a sign flip), and a run
found through its result record and work folder."""
import json
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import finetune_drift  # noqa: E402


def _state(scale_3d=1.0, scale_2d=1.0):
    gen = torch.Generator().manual_seed(0)
    w3, w2 = torch.randn(16, 3, 3, 3, 4, generator=gen), torch.randn(64, 16, 3, 3, generator=gen)
    return {"backbone_3d.conv1.0.0.weight": w3 * scale_3d, "backbone_3d.conv1.0.1.weight": torch.ones(16),
            "backbone_2d.blocks.0.1.weight": w2 * scale_2d}


def test_block_drift_of_crafted_weights():
    same = finetune_drift.block_drift(_state(), _state())
    assert set(same) == {"backbone_3d.conv1", "backbone_2d.blocks.0"}  # BN weights (1-D) left out
    assert same["backbone_3d.conv1"] == {"relative": 0.0, "cosine": pytest.approx(1.0)}
    moved = finetune_drift.block_drift(_state(), _state(scale_3d=2.0, scale_2d=-1.0))
    assert moved["backbone_3d.conv1"]["relative"] == pytest.approx(1.0)
    assert moved["backbone_3d.conv1"]["cosine"] == pytest.approx(1.0)
    assert moved["backbone_2d.blocks.0"]["relative"] == pytest.approx(2.0)
    assert moved["backbone_2d.blocks.0"]["cosine"] == pytest.approx(-1.0)


def test_a_run_is_found_through_its_record(tmp_path, capsys):
    from pcdet_trail.utils.checkpoint import save_checkpoint

    work, results = tmp_path / "work", tmp_path / "results"
    save_checkpoint({"model_state": _state()}, work / "inits" / "x" / "backbone")
    run = work / "runs" / "v2" / "second_trail_r20_sub0_nui0" / "ckpt"
    save_checkpoint({"model_state": _state(scale_3d=3.0)}, run / "checkpoint_epoch_2")
    save_checkpoint({"model_state": _state()}, run / "checkpoint_epoch_10")  # the last one is read (10, not 2)
    (results / "v2").mkdir(parents=True)
    record = {"run_id": "second_trail_r20_sub0_nui0", "protocol": "v2", "init": "trail",
              "init_checkpoint": {"file": "<work>/inits/x/backbone.pth", "sha256": "0"}}
    (results / "v2" / "second_trail_r20_sub0_nui0.json").write_text(json.dumps(record))
    (results / "v2" / "second_scratch_r20_sub0_nui0.json").write_text(json.dumps(
        {**record, "run_id": "second_scratch_r20_sub0_nui0", "init": "scratch", "init_checkpoint": None}))
    out = tmp_path / "drift.json"
    finetune_drift.main(["--results", str(results), "--work", str(work), "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["run_id"] for r in rows] == ["second_trail_r20_sub0_nui0"] and rows[0]["checkpoint"] == \
        "checkpoint_epoch_10.pth"
    assert rows[0]["blocks"]["backbone_3d.conv1"]["relative"] == 0.0
    assert "| second_trail_r20_sub0_nui0 | trail | 0.00 (1.00) | 0.00 (1.00) |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no run of v9"):
        finetune_drift.main(["--protocol", "v9", "--results", str(results), "--work", str(work)])
