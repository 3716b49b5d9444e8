"""OPTIMIZATION.LR_SCALE: per-module LR factors on top of OpenPCDet's optimizers and schedules."""
import pytest
import torch
import torch.nn as nn
from easydict import EasyDict

from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file
from pcdet_trail.engine.optimization import build_optimizer, build_scheduler, freeze_zero_scaled, lr_scale_of
from pcdet_trail.utils.checkpoint import checkpoint_state, save_checkpoint
from pcdet_trail.utils.errors import ConfigError


class Detector(nn.Module):
    """A backbone (conv + BN), a neck and a head, named like a detector's top-level modules."""

    def __init__(self):
        super().__init__()
        self.backbone_3d = nn.Sequential(nn.Conv2d(3, 4, 3, bias=False), nn.BatchNorm2d(4), nn.ReLU())
        self.backbone_2d = nn.Sequential(nn.Conv2d(4, 4, 1), nn.BatchNorm2d(4))
        self.dense_head = nn.Linear(4, 2)

    def forward(self, x):
        return self.dense_head(self.backbone_2d(self.backbone_3d(x)).mean(dim=(2, 3)))


def onecycle_cfg(**scales) -> EasyDict:
    optim_cfg = cfg_from_yaml_file("cfgs/kitti_models/second.yaml", EasyDict()).OPTIMIZATION
    if scales:
        optim_cfg.LR_SCALE = EasyDict(scales)
    return optim_cfg


def group_of(optimizer, param) -> dict:
    return next(g for g in optimizer.param_groups if any(p is param for p in g["params"]))


def test_longest_prefix_wins_and_names_must_match_whole_parts():
    scales = {"backbone_3d": 0.1, "backbone_3d.1": 0.0}
    assert lr_scale_of("backbone_3d.0.weight", scales) == 0.1
    assert lr_scale_of("backbone_3d.1.weight", scales) == 0.0
    assert lr_scale_of("backbone_3d_extra.weight", scales) == 1.0  # a prefix ends at a dot
    assert lr_scale_of("dense_head.weight", scales) == 1.0


def test_onecycle_groups_keep_openpcdet_layout_first_and_scale_the_lr():
    net = Detector()
    optimizer = build_optimizer(net, onecycle_cfg(backbone_3d=0.1, backbone_2d=0.0))
    groups = optimizer.param_groups
    # groups 0 / 1: factor 1 (non-BN, BN) as OpenPCDet's; then (non-BN, BN) for 0.1 and for 0.0
    assert [g.get("lr_scale", 1.0) for g in groups] == [1.0, 1.0, 0.1, 0.1, 0.0, 0.0]
    assert [len(g["params"]) for g in groups] == [2, 0, 1, 2, 2, 2]
    scheduler, _ = build_scheduler(optimizer, 10, 4, -1, onecycle_cfg())
    for step in (0, 13, 39):
        scheduler.step(step)
        assert group_of(optimizer, net.dense_head.weight)["lr"] == optimizer.lr > 0
        assert group_of(optimizer, net.backbone_3d[0].weight)["lr"] == pytest.approx(0.1 * optimizer.lr, rel=1e-12)
        assert group_of(optimizer, net.backbone_3d[1].weight)["lr"] == pytest.approx(0.1 * optimizer.lr, rel=1e-12)
        assert group_of(optimizer, net.backbone_2d[1].bias)["lr"] == 0.0


def test_without_the_key_the_groups_are_unchanged():
    optimizer = build_optimizer(Detector(), onecycle_cfg())
    assert len(optimizer.param_groups) == 2 and all("lr_scale" not in g for g in optimizer.param_groups)


def test_factor_zero_freezes_under_decoupled_weight_decay_and_factor_one_trains():
    torch.manual_seed(0)
    net = Detector()
    optim_cfg = onecycle_cfg(backbone_3d=0.0)
    optimizer = build_optimizer(net, optim_cfg)
    scheduler, _ = build_scheduler(optimizer, 5, 1, -1, optim_cfg)
    frozen = {k: v.clone() for k, v in net.backbone_3d.named_parameters()}
    trained = {k: v.clone() for k, v in net.backbone_2d.named_parameters()}
    for step in range(5):
        scheduler.step(step)
        optimizer.zero_grad()
        net(torch.randn(2, 3, 6, 6)).pow(2).sum().backward()
        optimizer.step()
    for name, value in net.backbone_3d.named_parameters():
        assert torch.equal(value, frozen[name]), name
    assert all(not torch.equal(v, trained[k]) for k, v in net.backbone_2d.named_parameters())


def _five_steps(net: "Detector", optimizer, optim_cfg, after_backward=None) -> None:
    """Five one-cycle steps on the same random batches (seed 1); `after_backward()` runs before each step."""
    scheduler, _ = build_scheduler(optimizer, 5, 1, -1, optim_cfg)
    torch.manual_seed(1)
    for step in range(5):
        scheduler.step(step)
        optimizer.zero_grad()
        net(torch.randn(2, 3, 6, 6)).pow(2).sum().backward()
        if after_backward is not None:
            after_backward()
        optimizer.step()


def _train_five_steps(freeze: bool) -> Detector:
    torch.manual_seed(0)
    net = Detector()
    optim_cfg = onecycle_cfg(backbone_3d=0.0, backbone_2d=0.0)
    optimizer = build_optimizer(net, optim_cfg)
    if freeze:
        assert freeze_zero_scaled(optimizer) == 7  # conv w, BN w / b; conv w / b, BN w / b

    def no_backbone_grads():
        assert all(p.grad is None for p in [*net.backbone_3d.parameters(), *net.backbone_2d.parameters()])
        assert net.dense_head.weight.grad is not None

    _five_steps(net, optimizer, optim_cfg, no_backbone_grads if freeze else None)
    return net


def test_freezing_factor_zero_skips_their_backward_and_keeps_the_trajectory():
    frozen, at_lr_zero = _train_five_steps(freeze=True), _train_five_steps(freeze=False)
    for (name, a), b in zip(frozen.state_dict().items(), at_lr_zero.state_dict().values()):
        assert torch.allclose(a.float(), b.float(), atol=1e-7), name  # BN running statistics included
    torch.manual_seed(0)
    assert not torch.equal(frozen.dense_head.weight, Detector().dense_head.weight)  # the head trained


def test_freezing_everything_is_an_error():
    net = Detector()
    optimizer = build_optimizer(net, onecycle_cfg(backbone_3d=0.0, backbone_2d=0.0, dense_head=0.0))
    with pytest.raises(ConfigError, match="sets every parameter's factor to 0: nothing would train"):
        freeze_zero_scaled(optimizer)


def test_a_lower_factor_moves_the_weights_less():
    torch.manual_seed(0)
    runs = {}
    for factor in (1.0, 0.1):
        torch.manual_seed(0)
        net = Detector()
        start = net.backbone_3d[0].weight.detach().clone()
        optim_cfg = onecycle_cfg(backbone_3d=factor)
        optimizer = build_optimizer(net, optim_cfg)
        _five_steps(net, optimizer, optim_cfg)
        runs[factor] = (net.backbone_3d[0].weight.detach() - start).abs().sum().item()
    assert 0 < runs[0.1] < 0.5 * runs[1.0]


@pytest.mark.parametrize("name", ["adam", "sgd"])
def test_plain_optimizers_scale_the_step_decay_and_the_warmup(name):
    optim_cfg = EasyDict(OPTIMIZER=name, LR=0.02, WEIGHT_DECAY=0.0, MOMENTUM=0.9, DECAY_STEP_LIST=[5],
                         LR_DECAY=0.1, LR_CLIP=1e-7, LR_WARMUP=True, WARMUP_EPOCH=2, DIV_FACTOR=10,
                         LR_SCALE=EasyDict(backbone_3d=0.5))
    net = Detector()
    optimizer = build_optimizer(net, optim_cfg)
    scheduler, warmup = build_scheduler(optimizer, 4, 10, -1, optim_cfg)
    head, backbone = group_of(optimizer, net.dense_head.weight), group_of(optimizer, net.backbone_3d[0].weight)
    assert optimizer.param_groups[0] is head
    for it in (0, 4, 8):  # warm-up: LR/DIV -> LR for the head, half of both for the backbone
        warmup.step(it)
        assert backbone["lr"] == pytest.approx(0.5 * head["lr"])
    assert head["lr"] == pytest.approx(0.02)
    scheduler.step(30)  # past the decay step
    assert head["lr"] == pytest.approx(0.002) and backbone["lr"] == pytest.approx(0.001)


def test_a_resume_keeps_the_factors_of_the_cfg(tmp_path):
    net = Detector()
    optim_cfg = onecycle_cfg(backbone_3d=0.1)
    optimizer = build_optimizer(net, optim_cfg)
    net(torch.randn(2, 3, 6, 6)).sum().backward()
    optimizer.step()
    path = save_checkpoint(checkpoint_state(net, optimizer, epoch=1, it=1), tmp_path / "ckpt")
    state = torch.load(path, weights_only=True)["optimizer_state"]
    fresh_net = Detector()
    fresh = build_optimizer(fresh_net, onecycle_cfg(backbone_3d=0.2))  # the cfg changed between runs
    fresh.load_state_dict(state)
    fresh.lr = 1e-3
    assert group_of(fresh, fresh_net.backbone_3d[0].weight)["lr"] == pytest.approx(2e-4)


@pytest.mark.parametrize("scales, message", [
    ({"backbone3d": 0.1}, "OPTIMIZATION.LR_SCALE.backbone3d matches no trainable parameter of the model "
                          r"\(its top-level modules: backbone_2d, backbone_3d, dense_head\)"),
    ({"backbone_3d": -0.1}, "OPTIMIZATION.LR_SCALE.backbone_3d must be a number >= 0, got -0.1"),
    ({"backbone_3d": "low"}, "OPTIMIZATION.LR_SCALE.backbone_3d must be a number >= 0, got 'low'"),
])
def test_bad_factors_are_one_clear_line(scales, message):
    with pytest.raises(ConfigError, match=message):
        build_optimizer(Detector(), onecycle_cfg(**scales))


def test_a_non_dict_is_one_clear_line():
    optim_cfg = onecycle_cfg()
    optim_cfg.LR_SCALE = 0.1
    with pytest.raises(ConfigError, match="OPTIMIZATION.LR_SCALE must map module prefixes to factors"):
        build_optimizer(Detector(), optim_cfg)


@pytest.mark.parametrize("raw", ["backbone_3d:0.1,backbone_2d:0", "{'backbone_3d': 0.1, 'backbone_2d': 0}"])
def test_set_adds_the_key_to_a_cfg_without_it(raw):
    cfg = cfg_from_yaml_file("cfgs/kitti_models/second.yaml", EasyDict())
    assert "LR_SCALE" not in cfg.OPTIMIZATION
    cfg_from_list(["OPTIMIZATION.LR_SCALE", raw], cfg)
    assert cfg.OPTIMIZATION.LR_SCALE == {"backbone_3d": 0.1, "backbone_2d": 0}
    optimizer = build_optimizer(Detector(), cfg.OPTIMIZATION)
    assert sorted({g.get("lr_scale", 1.0) for g in optimizer.param_groups}) == [0.0, 0.1, 1.0]


def test_set_with_a_malformed_dict_is_one_clear_line():
    cfg = cfg_from_yaml_file("cfgs/kitti_models/second.yaml", EasyDict())
    with pytest.raises(ConfigError, match="--set OPTIMIZATION.LR_SCALE: expected 'subkey:value"):
        cfg_from_list(["OPTIMIZATION.LR_SCALE", "backbone_3d=0.1"], cfg)


def test_the_log_line_counts_tensors_per_factor():
    from pcdet_trail.engine.optimization import describe_lr_scales

    optimizer = build_optimizer(Detector(), onecycle_cfg(backbone_3d=0.1))
    assert describe_lr_scales(optimizer) == ("OPTIMIZATION.LR_SCALE: 6 parameter tensors at 1 x LR, "
                                             "3 parameter tensors at 0.1 x LR")
