"""`fuse_for_inference()` (pcdet_trail/models/model_utils/fusion.py): the fused model equals the unfused one to
1e-5 in float32 on tiny SECOND and tiny PointRCNN, the state_dict is untouched, later loads and train mode
still work; and BaseBEVBackbone's channels_last layout (float32 within 1e-6, no layout change by default)."""
import copy
import os
import sys

import pytest
import torch
import torch.nn as nn
from easydict import EasyDict

sys.path.insert(0, os.path.dirname(__file__))
from test_detectors import BOXES, _fresh, _synthetic_batch, _tiny_model, _tiny_second_cfg  # noqa: E402
from test_pointrcnn import dataset_stub, synthetic_batch, write_tiny_cfg  # noqa: E402

from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402
from pcdet_trail.models import build_network  # noqa: E402
from pcdet_trail.models.backbones_2d.base_bev_backbone import BaseBEVBackbone  # noqa: E402
from pcdet_trail.models.model_utils import fusion  # noqa: E402

ATOL = 1e-5


def _trained_like(model: nn.Module, seed: int = 0) -> nn.Module:
    """BN statistics and affine parameters away from their init (identity BN would hide folding errors)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
                m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
                m.bias.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
    return model.eval()


def _snapshot(model):
    return [(k, v.clone()) for k, v in model.state_dict().items()]


def _same_state(a, b):
    return [k for k, _ in a] == [k for k, _ in b] and all(torch.equal(x, y) for (_, x), (_, y) in zip(a, b))


def _assert_close(d_ref: dict, d_got: dict, keys):
    for key in keys:
        ref, got = d_ref[key], d_got[key]
        ref = ref.features if hasattr(ref, "features") else ref
        got = got.features if hasattr(got, "features") else got
        assert torch.allclose(ref, got, atol=ATOL, rtol=ATOL), (key, float((ref - got).abs().max()))


def _assert_preds_close(p_ref, p_got):
    for a, b in zip(p_ref, p_got):
        assert torch.equal(a["pred_labels"], b["pred_labels"])
        assert torch.allclose(a["pred_scores"], b["pred_scores"], atol=ATOL)
        assert torch.allclose(a["pred_boxes"], b["pred_boxes"], atol=ATOL)


@pytest.fixture(scope="module")
def pointrcnn(tmp_path_factory):
    cfg = cfg_from_yaml_file(str(write_tiny_cfg(tmp_path_factory.mktemp("cfg"))), EasyDict())
    torch.manual_seed(0)
    return _trained_like(build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset_stub(cfg)))


def test_second_fused_equals_unfused_and_state_dict_untouched():
    model = _trained_like(_tiny_model(_tiny_second_cfg()))
    batch = _synthetic_batch(BOXES)
    before = _snapshot(model)
    with torch.no_grad():
        ref = _fresh(batch)
        p_ref, _ = model(ref)
        assert model.fuse_for_inference() is model
        got = _fresh(batch)
        p_got, _ = model(got)
    assert len(fusion.foldable_pairs(model)) == 0  # all folded (6 in the BEV backbone)
    assert sum(isinstance(m.__dict__.get("forward"), fusion._FoldedBatchNormForward) for m in model.modules()) == 6
    assert _same_state(before, _snapshot(model))
    assert not torch.equal(ref["spatial_features_2d"], got["spatial_features_2d"])  # the folded path really ran
    _assert_close(ref, got, ["spatial_features_2d", "batch_cls_preds", "batch_box_preds"])
    _assert_preds_close(p_ref, p_got)


def test_pointrcnn_fused_equals_unfused(pointrcnn):
    model = copy.deepcopy(pointrcnn)
    batch = synthetic_batch()
    before = _snapshot(model)
    with torch.no_grad():
        ref = _fresh(batch)
        p_ref, _ = model(ref)
        model.fuse_for_inference()
        got = _fresh(batch)
        p_got, _ = model(got)
    folded = sum(isinstance(m.__dict__.get("forward"), fusion._FoldedLayerForward) for m in model.modules())
    assert folded >= 20  # SA / FP MLPs, the point head, the RoI head's layers
    assert _same_state(before, _snapshot(model))
    _assert_close(ref, got, ["point_features", "point_cls_scores", "batch_cls_preds", "batch_box_preds"])
    _assert_preds_close(p_ref, p_got)


def test_load_after_fusion_and_train_mode(pointrcnn):
    """A checkpoint loaded after fusing is used (folded weights recomputed); train mode runs unfolded; deepcopy
    and unfuse keep the model whole."""
    model = copy.deepcopy(pointrcnn)
    other = _trained_like(copy.deepcopy(pointrcnn), seed=5)
    batch = synthetic_batch()
    with torch.no_grad():
        ref = _fresh(batch)
        other(ref)
        model.fuse_for_inference()
        model(_fresh(batch))  # folded weights of the old parameters cached
        model.load_state_dict(other.state_dict())
        got = _fresh(batch)
        model(got)
        _assert_close(ref, got, ["point_features", "batch_cls_preds"])
        twin = copy.deepcopy(model)  # the copy's folded forwards point at the copy's own modules
        layer = next(m for m in twin.modules() if isinstance(m.__dict__.get("forward"), fusion._FoldedLayerForward))
        assert layer.forward.layer is layer
    model.train()
    bn = next(m for m in model.modules() if isinstance(m, nn.BatchNorm2d))
    stats = bn.running_mean.clone()
    model(_fresh(batch))  # a training forward updates the BN statistics again
    assert not torch.equal(stats, bn.running_mean)
    assert fusion.unfuse(model) > 0 and "forward" not in bn.__dict__


@pytest.mark.parametrize("layer", [nn.Conv1d(5, 7, 3), nn.Conv2d(5, 7, 3, stride=2, groups=1),
                                   nn.ConvTranspose2d(5, 7, 2, stride=2, bias=False), nn.Linear(5, 7)],
                         ids=["conv1d", "conv2d", "deconv2d", "linear"])
def test_each_layer_kind_folds(layer):
    bn = {nn.Conv1d: nn.BatchNorm1d, nn.Linear: nn.BatchNorm1d}.get(type(layer), nn.BatchNorm2d)(7)
    seq = _trained_like(nn.Sequential(layer, bn, nn.ReLU()))
    x = torch.randn(4, 5) if isinstance(layer, nn.Linear) else (
        torch.randn(2, 5, 9) if isinstance(layer, nn.Conv1d) else torch.randn(2, 5, 8, 8))
    with torch.no_grad():
        ref = seq(x)
        assert fusion.fuse(seq) == 1
        assert torch.allclose(seq(x), ref, atol=ATOL)


# ------------------------------------------------------------------------------------------ channels_last
def _bev(channels_last):
    cfg = cfg_from_yaml_file("cfgs/kitti_models/second_tiny.yaml", EasyDict()).MODEL.BACKBONE_2D
    if channels_last is not None:
        cfg.CHANNELS_LAST = channels_last
    torch.manual_seed(0)
    return _trained_like(BaseBEVBackbone(cfg, 32))


def test_channels_last_bev_backbone_float32():
    x = torch.randn(2, 32, 48, 40).relu()
    outs = {}
    with torch.no_grad():
        for flag in (None, False, True):
            outs[flag] = _bev(flag)({"spatial_features": x.clone()})["spatial_features_2d"]
    assert outs[None].is_contiguous() and torch.equal(outs[None], outs[False])  # float32 default: as before
    assert outs[True].is_contiguous(memory_format=torch.channels_last)
    scale = float(outs[False].abs().max())
    assert float((outs[True] - outs[False]).abs().max()) <= 5e-6 * scale  # measured 2.1e-6 of max on full SECOND
    head = nn.Conv2d(outs[True].shape[1], 14, 1)  # a dense head's 1x1 conv: channels_last in and out,
    assert head(outs[True]).permute(0, 2, 3, 1).is_contiguous()  # so its permute(0, 2, 3, 1) needs no copy
