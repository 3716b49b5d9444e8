"""Checkpoint format (OpenPCDet's dict), atomic writes, safe loading and the numpy-scalar opt-in."""
import os
import zipfile

import numpy as np
import pytest
import torch

from pcdet_trail.utils import checkpoint as ckpt_mod
from pcdet_trail.utils.checkpoint import CheckpointError, checkpoint_state, load_checkpoint, save_checkpoint


class Payload:
    """Stands for an arbitrary pickled object."""


def _model_and_optimizer():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.randn(5, 3)).sum().backward()
    optimizer.step()
    # an OpenPCDet-style scheduler writes numpy scalars into the param groups
    optimizer.param_groups[0]["lr"] = np.float64(3e-4)
    optimizer.param_groups[0]["betas"] = (np.float64(0.95), 0.99)
    return model, optimizer


def test_checkpoint_dict_has_openpcdet_keys_and_loads_weights_only(tmp_path):
    model, optimizer = _model_and_optimizer()
    state = checkpoint_state(model, optimizer, epoch=3, it=120)
    assert list(state) == ["epoch", "it", "model_state", "optimizer_state", "version"]
    path = save_checkpoint(state, tmp_path / "checkpoint_epoch_3")
    assert path.name == "checkpoint_epoch_3.pth" and not zipfile.is_zipfile(path)  # legacy format, as OpenPCDet
    loaded = torch.load(path, weights_only=True)
    assert loaded["epoch"] == 3 and loaded["it"] == 120 and loaded["version"].startswith("pcdet_trail+")
    assert isinstance(loaded["optimizer_state"]["param_groups"][0]["lr"], float)
    for key, val in model.state_dict().items():
        assert torch.equal(loaded["model_state"][key], val)
    assert not [p for p in tmp_path.iterdir() if p.name != "checkpoint_epoch_3.pth"]  # no temp file left


def test_ddp_prefix_is_never_written(tmp_path):
    model, _ = _model_and_optimizer()

    class FakeDDP(torch.nn.parallel.DistributedDataParallel):
        def __init__(self, module):  # no process group needed to test the unwrap
            torch.nn.Module.__init__(self)
            self.module = module

    state = checkpoint_state(FakeDDP(model))
    assert all(not k.startswith("module.") for k in state["model_state"])


def test_interrupted_write_keeps_the_previous_file_intact(tmp_path, monkeypatch):
    model, optimizer = _model_and_optimizer()
    path = save_checkpoint(checkpoint_state(model, optimizer, epoch=1, it=1), tmp_path / "latest_model")
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("killed during rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(checkpoint_state(model, optimizer, epoch=2, it=2), tmp_path / "latest_model")
    assert path.read_bytes() == before
    assert load_checkpoint(path)["epoch"] == 1


def test_openpcdet_checkpoint_with_numpy_scalars_needs_explicit_opt_in(tmp_path):
    model, optimizer = _model_and_optimizer()
    raw = {"epoch": 80, "it": 8000, "model_state": model.state_dict(), "optimizer_state": optimizer.state_dict(),
           "version": "pcdet+0.6.0+8caccce"}
    path = tmp_path / "openpcdet.pth"
    torch.save(raw, path, _use_new_zipfile_serialization=False)
    with pytest.raises(CheckpointError, match="allow_numpy_scalars=True") as err:
        load_checkpoint(path)
    assert "\n" not in str(err.value)
    loaded = load_checkpoint(path, allow_numpy_scalars=True)
    assert float(loaded["optimizer_state"]["param_groups"][0]["lr"]) == pytest.approx(3e-4)


def test_arbitrary_objects_are_refused_even_with_the_opt_in(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"model_state": {}, "x": Payload()}, path)  # any class outside the allowlist
    with pytest.raises(CheckpointError, match="cannot be loaded safely: it pickles .*Payload"):
        load_checkpoint(path, allow_numpy_scalars=True)


def test_missing_empty_and_truncated_files_are_one_line_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pth")
    (tmp_path / "empty.pth").write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty"):
        load_checkpoint(tmp_path / "empty.pth")
    model, optimizer = _model_and_optimizer()
    good = save_checkpoint(checkpoint_state(model, optimizer, 0, 0), tmp_path / "good").read_bytes()
    (tmp_path / "cut.pth").write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="cut.pth") as err:
        load_checkpoint(tmp_path / "cut.pth")
    assert "\n" not in str(err.value)
    (tmp_path / "junk.pth").write_text("these are not the weights you are looking for")
    with pytest.raises(CheckpointError, match="junk.pth is not a torch checkpoint"):
        load_checkpoint(tmp_path / "junk.pth")
    (tmp_path / "junk2.pth").write_bytes(b"hello world junk")
    with pytest.raises(CheckpointError, match="junk2.pth"):
        load_checkpoint(tmp_path / "junk2.pth")


def test_unstorable_values_are_rejected_before_writing(tmp_path):
    with pytest.raises(CheckpointError, match="cannot store a set"):
        save_checkpoint({"epoch": 0, "x": {1, 2}}, tmp_path / "bad")
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ transfer rules, loading and checking
class _Net(torch.nn.Module):
    def __init__(self, width=4):
        super().__init__()
        self.backbone = torch.nn.Linear(3, width)
        self.head = torch.nn.Linear(width, 2)


def _prefix_rule(disk_state, model_state):
    """A pre-training checkpoint stored its backbone under `encoder.`; the detector calls it `backbone.`."""
    return {("backbone." + k[len("encoder."):] if k.startswith("encoder.") else k): v for k, v in disk_state.items()}


def test_transfer_rules_apply_to_pretrained_loads_only(tmp_path, monkeypatch):
    monkeypatch.setattr(ckpt_mod, "_TRANSFER_RULES", [])
    torch.manual_seed(0)
    source = _Net()
    pre = {"encoder." + k: v for k, v in source.backbone.state_dict().items()}
    path = save_checkpoint({"model_state": pre}, tmp_path / "pre")
    target = _Net()
    with pytest.raises(CheckpointError, match="shares no tensor"):
        ckpt_mod.check_pretrained_overlap(target, path)
    assert ckpt_mod.register_transfer_rule(_prefix_rule) is _prefix_rule
    ckpt_mod.register_transfer_rule(_prefix_rule)
    assert ckpt_mod._TRANSFER_RULES == [_prefix_rule]
    ckpt_mod.check_pretrained_overlap(target, path)
    head_before = target.head.weight.clone()
    _, loaded = ckpt_mod.load_params_from_file(target, path, to_cpu=True)
    assert sorted(loaded) == ["backbone.bias", "backbone.weight"]
    assert torch.equal(target.backbone.weight, source.backbone.weight) and torch.equal(target.head.weight, head_before)
    with pytest.raises(CheckpointError, match="does not match the model of the cfg"):  # strict checks: no rules
        ckpt_mod.check_checkpoint_matches(target, path, what="--ckpt")
    with pytest.raises(CheckpointError, match="does not match the model built from the cfg"):
        ckpt_mod.load_params_with_optimizer(target, path, to_cpu=True)


def test_resume_load_names_the_file_for_model_and_optimizer_mismatch(tmp_path):
    torch.manual_seed(0)
    model = _Net()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    model.head(model.backbone(torch.randn(2, 3))).sum().backward()
    optimizer.step()
    path = save_checkpoint(checkpoint_state(model, optimizer, epoch=2, it=7), tmp_path / "ckpt")
    other = _Net()
    it, epoch = ckpt_mod.load_params_with_optimizer(other, path, to_cpu=True,
                                                    optimizer=torch.optim.SGD(other.parameters(), lr=0.1))
    assert (it, epoch) == (7, 2) and torch.equal(other.head.weight, model.head.weight)
    one_group = torch.optim.SGD([{"params": [other.backbone.weight]}, {"params": [other.backbone.bias]}], lr=0.1)
    with pytest.raises(CheckpointError, match=r"ckpt.pth: optimizer state does not fit OPTIMIZATION") as err:
        ckpt_mod.load_params_with_optimizer(other, path, to_cpu=True, optimizer=one_group)
    assert "\n" not in str(err.value)
    with pytest.raises(CheckpointError, match="does not match the model built from the cfg"):
        ckpt_mod.load_params_with_optimizer(_Net(width=5), path, to_cpu=True)
