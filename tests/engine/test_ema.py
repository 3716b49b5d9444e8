"""OPTIMIZATION.EMA_DECAY: the weight average's arithmetic, its checkpoints and its resume."""
import logging
import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))
from test_train_utils import LOGGER, run, setup  # noqa: E402  (the tiny plugin's training helpers)

from pcdet_trail.engine.ema import WeightEMA, build_ema, ema_decay, ema_dir_of  # noqa: E402
from pcdet_trail.utils.checkpoint import load_checkpoint  # noqa: E402


class _Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(2, 1, bias=False)
        self.bn = torch.nn.BatchNorm1d(1)


def test_average_follows_the_formula_with_warm_up():
    net = _Net()
    with torch.no_grad():
        net.lin.weight.fill_(0.0)
    ema = WeightEMA(net, decay=0.5)
    expected = torch.zeros(1, 2)
    for step, value in enumerate([1.0, 2.0, 3.0, 4.0], start=1):
        with torch.no_grad():
            net.lin.weight.fill_(value)
        net.bn.num_batches_tracked += 1
        ema.update(net)
        d = min(0.5, (1 + step) / (10 + step))  # the warm-up keeps d small at first
        expected = d * expected + (1 - d) * value
        torch.testing.assert_close(ema.state["lin.weight"], expected)
    assert int(ema.state["bn.num_batches_tracked"]) == 4  # integer buffers copied, not averaged
    assert ema.updates == 4


def test_decay_key_is_checked():
    assert ema_decay({}) == 0.0 and ema_decay({"EMA_DECAY": 0.99}) == 0.99
    for bad in (1.0, -0.1, "fast"):
        with pytest.raises(ValueError, match="OPTIMIZATION.EMA_DECAY"):
            ema_decay({"EMA_DECAY": bad})


def test_training_writes_ordinary_ema_checkpoints_and_resumes_them(tmp_path):
    overrides = {"OPTIMIZATION.EMA_DECAY": 0.9}
    cfg, loader, model, optimizer = setup(tmp_path, epochs=2, overrides=overrides)
    ema = build_ema(model, cfg.OPTIMIZATION, tmp_path / "ckpt", 0, LOGGER)
    run(cfg, loader, model, optimizer, tmp_path / "ckpt", ema=ema)
    ema_file = ema_dir_of(tmp_path / "ckpt") / "checkpoint_epoch_2.pth"
    saved = load_checkpoint(ema_file)
    assert (saved["epoch"], saved["it"], saved["ema_updates"]) == (2, 4, 4)
    assert set(saved["model_state"]) == set(model.state_dict())
    # the average is not the last weights, and loads into the model as any checkpoint does
    changed = [k for k, v in model.state_dict().items() if v.dtype.is_floating_point
               and not torch.equal(v, saved["model_state"][k])]
    assert changed
    model.load_params_from_file(filename=str(ema_file), logger=LOGGER)
    for key, val in model.state_dict().items():
        torch.testing.assert_close(val, saved["model_state"][key])

    resumed = build_ema(model, cfg.OPTIMIZATION, tmp_path / "ckpt", 2, LOGGER)
    assert resumed.updates == 4
    for key, val in resumed.state.items():
        torch.testing.assert_close(val, saved["model_state"][key])


def test_without_the_key_nothing_is_written(tmp_path):
    cfg, loader, model, optimizer = setup(tmp_path, epochs=1)
    assert build_ema(model, cfg.OPTIMIZATION, tmp_path / "ckpt", 0, logging.getLogger("x")) is None
    run(cfg, loader, model, optimizer, tmp_path / "ckpt")
    assert not ema_dir_of(tmp_path / "ckpt").exists()
