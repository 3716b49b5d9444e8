"""The two step-time changes that keep OpenPCDet's modules: BaseBEVBackbone runs ZeroPad2d + Conv2d(padding=0) as
one padded conv, and AnchorHeadSingle runs its three 1x1 convs as one. Both give the unchanged modules' results
(to float32 rounding) and keep the state_dict keys; benchmarks/compare_openpcdet*.py check them against
OpenPCDet's own modules."""
import pytest
import torch
import torch.nn as nn
from easydict import EasyDict

from pcdet_trail.models.backbones_2d import base_bev_backbone as bev
from pcdet_trail.models.dense_heads.anchor_head_single import AnchorHeadSingle


def _close(a: torch.Tensor, b: torch.Tensor) -> bool:
    return torch.allclose(a, b, rtol=1e-5, atol=1e-6 * float(b.detach().abs().max()))


def test_padded_conv_fold_equals_the_explicit_pad():
    torch.manual_seed(0)
    block = bev._down_block(8, 16, stride=2, num_layers=1).train()
    x = torch.randn(2, 8, 21, 17, requires_grad=True)
    plain = block(x)
    g = torch.randn_like(plain)
    gx_plain, gw_plain = torch.autograd.grad(plain, [x, block[1].weight], g)
    folded = bev.run_block(block, x)
    gx_fold, gw_fold = torch.autograd.grad(folded, [x, block[1].weight], g)
    assert folded.shape == plain.shape == (2, 16, 11, 9)
    assert _close(folded, plain) and _close(gx_fold, gx_plain) and _close(gw_fold, gw_plain)


def test_only_symmetric_zero_pads_before_unpadded_convs_fold():
    conv = nn.Conv2d(4, 4, 3, bias=False)
    assert bev._folded_padding(nn.ZeroPad2d(1), conv) == (1, 1)
    assert bev._folded_padding(nn.ZeroPad2d((1, 1, 2, 2)), conv) == (2, 1)
    assert bev._folded_padding(nn.ZeroPad2d((0, 1, 0, 1)), conv) is None  # asymmetric: kept as two ops
    assert bev._folded_padding(nn.ZeroPad2d(1), nn.Conv2d(4, 4, 3, padding=1)) is None
    assert bev._folded_padding(nn.ReflectionPad2d(1), conv) is None
    hooked = nn.Conv2d(4, 4, 3, bias=False)
    hooked.register_forward_hook(lambda m, a, o: None)
    assert bev._folded_padding(nn.ZeroPad2d(1), hooked) is None  # hooks see the modules run as they are
    patched = nn.Conv2d(4, 4, 3, bias=False)
    patched.forward = lambda x: x  # e.g. fuse_for_inference's Conv+BN folding replaces the conv's forward
    assert bev._folded_padding(nn.ZeroPad2d(1), patched) is None
    block = nn.Sequential(nn.ZeroPad2d((0, 1, 0, 1)), conv)
    x = torch.randn(1, 4, 6, 6)
    assert torch.equal(bev.run_block(block, x), block(x))


def _head() -> AnchorHeadSingle:
    cfg = EasyDict({
        "NAME": "AnchorHeadSingle", "CLASS_AGNOSTIC": False, "USE_DIRECTION_CLASSIFIER": True,
        "DIR_OFFSET": 0.78539, "DIR_LIMIT_OFFSET": 0.0, "NUM_DIR_BINS": 2,
        "ANCHOR_GENERATOR_CONFIG": [
            {"class_name": "Car", "anchor_sizes": [[3.9, 1.6, 1.56]], "anchor_rotations": [0, 1.57],
             "anchor_bottom_heights": [-1.78], "align_center": False, "feature_map_stride": 8,
             "matched_threshold": 0.6, "unmatched_threshold": 0.45}],
        "TARGET_ASSIGNER_CONFIG": {"NAME": "AxisAlignedTargetAssigner", "POS_FRACTION": -1.0, "SAMPLE_SIZE": 512,
                                   "NORM_BY_NUM_EXAMPLES": False, "MATCH_HEIGHT": False,
                                   "BOX_CODER": "ResidualCoder"},
        "LOSS_CONFIG": {"LOSS_WEIGHTS": {"cls_weight": 1.0, "loc_weight": 2.0, "dir_weight": 0.2,
                                         "code_weights": [1.0] * 7}}})
    return AnchorHeadSingle(cfg, input_channels=16, num_class=1, class_names=["Car"],
                            grid_size=torch.tensor([80, 80, 40]).numpy(),
                            point_cloud_range=[0, -16, -3, 32, 16, 1], predict_boxes_when_training=False)


def _check_against_the_three_convs(head: AnchorHeadSingle, x: torch.Tensor, shapes) -> None:
    """head.predict_maps(x) against the three convs run one by one (on a contiguous copy): maps and gradients."""
    ours = head.predict_maps(x)
    separate = [c(x.contiguous()).permute(0, 2, 3, 1).contiguous() for c in head._head_convs()]
    assert [m.shape for m in ours] == shapes and all(m.is_contiguous() for m in ours)
    weights = [torch.randn_like(m) for m in ours]
    params = [x] + [p for c in head._head_convs() for p in (c.weight, c.bias)]
    g_ours = torch.autograd.grad(sum((m * w).sum() for m, w in zip(ours, weights)), params)
    g_sep = torch.autograd.grad(sum((m * w).sum() for m, w in zip(separate, weights)), params)
    assert all(_close(a, b) for a, b in zip(ours, separate))
    assert all(_close(a, b) for a, b in zip(g_ours, g_sep))


def _head_with_weights() -> AnchorHeadSingle:
    torch.manual_seed(0)
    head = _head()
    for conv in head._head_convs():
        nn.init.normal_(conv.weight, std=0.1)
    return head


def test_fused_head_convs_equal_the_three_convs_and_keep_keys():
    head = _head_with_weights()
    assert {k.split(".")[0] for k in head.state_dict()} >= {"conv_cls", "conv_box", "conv_dir_cls"}
    x = torch.randn(2, 16, 10, 10, requires_grad=True)
    _check_against_the_three_convs(head, x, [(2, 10, 10, 2), (2, 10, 10, 14), (2, 10, 10, 4)])


def test_a_hooked_head_conv_runs_as_itself():
    head = _head()
    seen = []
    head.conv_box.register_forward_hook(lambda m, a, o: seen.append(o.shape))
    maps = head.predict_maps(torch.randn(1, 16, 4, 4))
    assert seen == [(1, 14, 4, 4)] and maps[1].shape == (1, 4, 4, 14)


def test_a_channels_last_map_takes_the_gemm_and_gives_the_convs_results(monkeypatch):
    head = _head_with_weights()
    x = torch.randn(2, 16, 10, 12).contiguous(memory_format=torch.channels_last).requires_grad_(True)
    assert not x.is_contiguous()
    import pcdet_trail.models.dense_heads.anchor_head_single as module

    with monkeypatch.context() as patch:  # the GEMM path, not a conv
        patch.setattr(module.F, "conv2d", lambda *a, **k: pytest.fail("a channels_last map ran a conv"))
        head.predict_maps(x)
    _check_against_the_three_convs(head, x, [(2, 10, 12, 2), (2, 10, 12, 14), (2, 10, 12, 4)])
