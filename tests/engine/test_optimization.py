"""Optimizers and LR schedules against OpenPCDet's numbers (`tools/train_utils/optimization/__init__.py`,
`learning_schedules_fastai.py`)."""
import io
import math

import pytest
import torch
import torch.nn as nn
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.engine.optimization import (CosineWarmupLR, LambdaStepLR, OneCycle, OptimWrapper, build_optimizer,
                                             build_scheduler, flatten_leaf_modules, split_bn_param_groups)
from pcdet_trail.utils.checkpoint import checkpoint_state, load_checkpoint, save_checkpoint


def kitti_optim_cfg() -> EasyDict:
    return cfg_from_yaml_file("cfgs/kitti_models/second.yaml", EasyDict()).OPTIMIZATION


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(3, 4, 3, bias=False), nn.BatchNorm2d(4), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8), nn.Linear(8, 2))
        self.scale = nn.Parameter(torch.ones(1))  # held by a module with children

    def forward(self, x):
        return self.head(self.conv(x).mean(dim=(2, 3))) * self.scale


# OpenPCDet's OneCycle (learning_schedules_fastai.py) traced for SECOND, 100 it/epoch x 80 epochs = 8000 steps
ONECYCLE_TRACE = [(0, 3e-4, 0.95), (1600, 1.65e-3, 0.90), (3199, 3e-3, 0.85), (3200, 3e-3, 0.85),
                  (4000, 2.79904e-3, 0.8567), (7999, 3.03213e-8, 0.95)]


def test_onecycle_trace_matches_openpcdet_kitti_cfg():
    torch.manual_seed(0)
    optim_cfg = kitti_optim_cfg()
    optimizer = build_optimizer(Net(), optim_cfg)
    scheduler, warmup = build_scheduler(optimizer, total_iters_each_epoch=100, total_epochs=80, last_epoch=-1,
                                        optim_cfg=optim_cfg)
    assert isinstance(scheduler, OneCycle) and warmup is None
    assert optimizer.lr == pytest.approx(3e-4)  # set at construction, before any step
    for step, lr, mom in ONECYCLE_TRACE:
        scheduler.step(step)
        assert optimizer.lr == pytest.approx(lr, rel=1e-5), step
        assert optimizer.mom == pytest.approx(mom, abs=1e-4), step
        for group in optimizer.param_groups:
            assert group["lr"] == optimizer.lr and group["betas"] == (optimizer.mom, 0.99)
            assert group["weight_decay"] == 0.0


def test_bn_and_non_bn_groups_follow_leaf_order():
    net = Net()
    non_bn, bn = split_bn_param_groups(net)
    assert [id(p) for p in bn] == [id(p) for p in (*net.conv[1].parameters(), *net.head[1].parameters())]
    expected_non_bn = [net.conv[0].weight, net.head[0].weight, net.head[0].bias, net.head[2].weight,
                       net.head[2].bias, net.scale]
    assert [id(p) for p in non_bn] == [id(p) for p in expected_non_bn]
    assert [type(m).__name__ for m in flatten_leaf_modules(net)] == [
        "Conv2d", "BatchNorm2d", "ReLU", "Linear", "BatchNorm1d", "Linear"]
    optimizer = build_optimizer(net, kitti_optim_cfg())
    assert [len(g["params"]) for g in optimizer.param_groups] == [6, 4]


def test_frozen_parameters_are_left_out():
    net = Net()
    net.conv[0].weight.requires_grad_(False)
    non_bn, _ = split_bn_param_groups(net)
    assert all(p is not net.conv[0].weight for p in non_bn)


def test_decoupled_weight_decay_equals_manual_adam():
    torch.manual_seed(0)
    net = Net()
    reference = Net()
    reference.load_state_dict(net.state_dict())
    optim_cfg = kitti_optim_cfg()
    optimizer = build_optimizer(net, optim_cfg)
    scheduler, _ = build_scheduler(optimizer, 10, 2, -1, optim_cfg)
    ref_groups = [{"params": g} for g in split_bn_param_groups(reference)]
    ref_adam = torch.optim.Adam(ref_groups, lr=1.0, betas=(0.9, 0.99), weight_decay=0.0)
    x = torch.randn(4, 3, 6, 6)
    for step in range(3):
        scheduler.step(step)
        for g in ref_adam.param_groups:
            g["lr"], g["betas"] = optimizer.lr, (optimizer.mom, 0.99)
        for model, opt in ((net, optimizer), (reference, ref_adam)):
            opt.zero_grad()
            model(x).pow(2).sum().backward()
        with torch.no_grad():
            for p in reference.parameters():
                p.mul_(1 - optim_cfg.WEIGHT_DECAY * optimizer.lr)
        optimizer.step()
        ref_adam.step()
    for a, b in zip(net.parameters(), reference.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_weight_decay_reaches_bn_group_without_gradient():
    net = Net()
    optimizer = build_optimizer(net, kitti_optim_cfg())
    optimizer.lr = 0.5
    bn_weight = net.conv[1].weight.detach().clone()
    optimizer.step()  # no gradients: Adam leaves the params alone, the decay does not
    torch.testing.assert_close(net.conv[1].weight.detach(), bn_weight * (1 - 0.01 * 0.5))


def test_state_dict_has_only_plain_floats_and_loads_weights_only(tmp_path):
    net = Net()
    optim_cfg = kitti_optim_cfg()
    optimizer = build_optimizer(net, optim_cfg)
    scheduler, _ = build_scheduler(optimizer, 10, 2, -1, optim_cfg)
    scheduler.step(7)
    net(torch.randn(4, 3, 6, 6)).sum().backward()
    optimizer.step()
    for group in optimizer.state_dict()["param_groups"]:
        assert type(group["lr"]) is float
        assert all(type(b) is float for b in group["betas"])
    path = save_checkpoint(checkpoint_state(net, optimizer, epoch=1, it=8), tmp_path / "ckpt")
    loaded = torch.load(path, weights_only=True)
    fresh = build_optimizer(Net(), optim_cfg)
    fresh.load_state_dict(loaded["optimizer_state"])
    assert fresh.lr == optimizer.lr and fresh.param_groups[0]["weight_decay"] == 0.0
    assert load_checkpoint(path)["it"] == 8


def test_lambda_lr_decay_steps_and_clip():
    net = Net()
    optim_cfg = EasyDict(OPTIMIZER="adam", LR=0.01, WEIGHT_DECAY=0.001, DECAY_STEP_LIST=[35, 45], LR_DECAY=0.1,
                         LR_CLIP=2e-4, LR_WARMUP=False, DIV_FACTOR=10, WARMUP_EPOCH=1)
    optimizer = build_optimizer(net, optim_cfg)
    assert isinstance(optimizer, torch.optim.Adam) and optimizer.param_groups[0]["weight_decay"] == 0.001
    scheduler, warmup = build_scheduler(optimizer, 10, 80, -1, optim_cfg)
    assert isinstance(scheduler, LambdaStepLR) and warmup is None
    for it, lr in ((0, 0.01), (349, 0.01), (350, 0.001), (449, 0.001), (450, 2e-4), (799, 2e-4)):
        scheduler.step(it)
        assert optimizer.param_groups[0]["lr"] == pytest.approx(lr), it
        assert type(optimizer.param_groups[0]["lr"]) is float


def test_sgd_and_cosine_warmup():
    optim_cfg = EasyDict(OPTIMIZER="sgd", LR=0.02, WEIGHT_DECAY=0.0, MOMENTUM=0.9, DECAY_STEP_LIST=[5],
                         LR_DECAY=0.1, LR_CLIP=1e-7, LR_WARMUP=True, WARMUP_EPOCH=2, DIV_FACTOR=10)
    optimizer = build_optimizer(Net(), optim_cfg)
    assert isinstance(optimizer, torch.optim.SGD) and optimizer.param_groups[0]["momentum"] == 0.9
    _, warmup = build_scheduler(optimizer, 4, 10, -1, optim_cfg)
    assert isinstance(warmup, CosineWarmupLR) and warmup.t_max == 8
    expected = {0: 0.002, 4: 0.002 + (0.02 - 0.002) * 0.5, 8: 0.02}
    for it, lr in expected.items():
        warmup.step(it)
        assert optimizer.param_groups[0]["lr"] == pytest.approx(lr)
    assert math.isclose(warmup.get_last_lr()[0], 0.02)


def test_grad_scaler_drives_the_wrapper():
    net = Net()
    optimizer = build_optimizer(net, kitti_optim_cfg())
    optimizer.lr = 1e-3
    scaler = torch.amp.GradScaler("cpu", init_scale=1024.0)
    before = [p.detach().clone() for p in net.parameters()]
    scaler.scale(net(torch.randn(4, 3, 6, 6)).sum()).backward()
    scaler.unscale_(optimizer)
    torch.nn.utils.clip_grad_norm_(net.parameters(), 10)
    scaler.step(optimizer)
    scaler.update()
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, net.parameters()))


@pytest.mark.parametrize("cfg, message", [
    (EasyDict(OPTIMIZER="lamb", LR=0.1), "OPTIMIZATION.OPTIMIZER 'lamb' is not supported"),
    (EasyDict(OPTIMIZER="sgd", LR=0.1), "OPTIMIZATION.MOMENTUM is required"),
    (EasyDict(OPTIMIZER="adam"), "OPTIMIZATION.LR is required"),
])
def test_bad_optimizer_cfg_is_one_clear_line(cfg, message):
    with pytest.raises(ValueError, match=message):
        build_optimizer(Net(), cfg)


def test_onecycle_needs_steps():
    optimizer = build_optimizer(Net(), kitti_optim_cfg())
    with pytest.raises(ValueError, match="total_step > 0"):
        build_scheduler(optimizer, 0, 80, -1, kitti_optim_cfg())


def test_wrapper_repr_and_zero_grad():
    net = Net()
    optimizer = build_optimizer(net, kitti_optim_cfg())
    assert isinstance(optimizer, OptimWrapper) and "true_wd=True" in repr(optimizer)
    net(torch.randn(2, 3, 6, 6)).sum().backward()
    optimizer.zero_grad()
    assert all(p.grad is None for p in net.parameters())
    buffer = io.BytesIO()
    torch.save(optimizer.state_dict(), buffer)
    assert buffer.tell() > 0
