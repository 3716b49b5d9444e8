"""`python -m pcdet_trail.tools.export_pretrained`: a pre-training checkpoint cut to the detector's weights, xz-compressed,
with a card; fine-tuning from it loads exactly what fine-tuning from the full checkpoint loads."""
import json

import pytest
import torch

from pcdet_trail.models import build_network
from pcdet_trail.tools import export_pretrained
from pcdet_trail.utils.checkpoint import checkpoint_state, load_checkpoint, save_checkpoint
from pcdet_trail.utils.errors import CheckpointError, UsageError
from test_trail_transfer import _pretrain_model
from trail_helpers import LOGGER, kitti_root, load_cfg, make_dataset  # noqa: F401
from pcdet_trail.datasets.dataset import ROOT_DIR

FINETUNE = ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml"


@pytest.fixture(scope="module")
def exported(kitti_root, tmp_path_factory):
    """(full pre-training checkpoint, its export, the fine-tuning cfg, a dataset to build detectors on)."""
    root = tmp_path_factory.mktemp("export")
    cfg = load_cfg(FINETUNE)
    dataset, _ = make_dataset(cfg.DATA_CONFIG, kitti_root, cfg.CLASS_NAMES, training=False)
    pretrained = _pretrain_model(cfg, dataset)
    pretrained.global_step.fill_(8)  # the pre-training's step counter: not the detector's
    optimizer = torch.optim.Adam(pretrained.parameters())
    full = save_checkpoint(checkpoint_state(pretrained, optimizer, epoch=3, it=150), root / "checkpoint_epoch_3")
    meta = root / "meta.json"
    meta.write_text(json.dumps({"command": "python scripts/train.py ...", "data_seed": 7}))
    out = root / "zoo" / "second_tiny_trail.pth.xz"
    assert export_pretrained.main(["--ckpt", str(full), "--out", str(out), "--meta", str(meta)]) == 0
    return full, out, cfg, dataset


def _fine_tuning_state(cfg, dataset, ckpt) -> dict:
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    model.load_params_from_file(ckpt, logger=LOGGER, to_cpu=True)
    return model.state_dict()


def test_export_keeps_the_detector_weights_and_drops_the_heads_and_the_optimizer(exported):
    full, out, _, _ = exported
    source, small = load_checkpoint(full), load_checkpoint(out)
    assert "optimizer_state" not in small and (small["epoch"], small["it"]) == (3, 150)
    assert any(k.startswith("trail_") for k in source["model_state"])
    assert not any(k.startswith("trail_") for k in small["model_state"])
    kept = [k for k in source["model_state"] if "." in k and not k.startswith("trail_")]
    assert list(small["model_state"]) == kept
    assert all(torch.equal(small["model_state"][k], source["model_state"][k]) for k in kept)
    assert out.stat().st_size < full.stat().st_size


def test_fine_tuning_from_the_export_loads_what_the_full_checkpoint_loads(exported):
    full, out, cfg, dataset = exported
    from_full, from_export = _fine_tuning_state(cfg, dataset, full), _fine_tuning_state(cfg, dataset, out)
    assert from_full.keys() == from_export.keys()
    assert all(torch.equal(from_full[k], from_export[k]) for k in from_full if k != "global_step")
    assert from_full["global_step"].item() == 8 and from_export["global_step"].item() == 0  # counts its own steps
    torch.manual_seed(0)
    untouched = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).state_dict()
    assert any(not torch.equal(untouched[k], from_export[k]) for k in untouched if k.startswith("backbone_3d."))


def test_card_describes_the_file_and_verify_refuses_a_changed_one(exported, tmp_path):
    _, out, _, _ = exported
    card = export_pretrained.verify(out)
    assert card["sha256"] == export_pretrained.sha256_of(out) and card["bytes"] == out.stat().st_size
    assert card["modules"] == ["backbone_3d", "backbone_2d"] and card["data_seed"] == 7
    changed = tmp_path / out.name
    changed.write_bytes(out.read_bytes()[:-10])
    (tmp_path / export_pretrained.card_path(out).name).write_text(export_pretrained.card_path(out).read_text())
    with pytest.raises(UsageError, match="sha256"):
        export_pretrained.verify(changed)
    with pytest.raises(CheckpointError, match="xz"):
        load_checkpoint(changed)


def test_bad_arguments_are_one_line(exported, tmp_path, capsys):
    full, _, _, _ = exported
    assert export_pretrained.main(["--ckpt", str(full), "--out", str(tmp_path / "x.pt")]) == 2
    assert "expected a name ending in .pth or .pth.xz" in capsys.readouterr().err
    assert export_pretrained.main(["--ckpt", str(tmp_path / "none.pth"), "--out", str(tmp_path / "x.pth")]) == 2
    assert "none.pth" in capsys.readouterr().err


def test_the_peer_methods_heads_are_dropped_too():
    """PointContrast's projection, DepthContrast's momentum backbone and queue, Occupancy-MAE's decoder: none is a
    detector's module, and DepthContrast's key encoder alone would double the file."""
    import torch

    from pcdet_trail.tools.export_pretrained import detector_state

    w = torch.zeros(1)
    state = {"backbone_3d.conv1.weight": w, "backbone_2d.blocks.0.weight": w, "vfe.x": w, "global_step": w,
             "point_contrast_head.weight": w, "depth_contrast_head.net.0.weight": w,
             "depth_contrast_key.backbone.1.conv1.weight": w, "depth_contrast_queue.keys": w,
             "occupancy_decoder.up.0.weight": w, "trail_mae.layers.0.weight": w}
    assert sorted(detector_state(state)) == ["backbone_2d.blocks.0.weight", "backbone_3d.conv1.weight", "vfe.x"]
