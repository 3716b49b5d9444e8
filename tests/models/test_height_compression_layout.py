"""HeightCompression scatters the sparse 3D output straight into the BEV layout the BEV backbone runs in:
contiguous by default (OpenPCDet's values and layout), channels_last when asked or under CPU low precision; the
values and gradients equal the old scatter-then-permute in both."""
import pytest
import torch
import torch.nn as nn
from easydict import EasyDict

from pcdet_trail.engine.amp import autocast_regions, low_precision_active
from pcdet_trail.models.backbones_2d.map_to_bev.height_compression import HeightCompression
from pcdet_trail.ops.spconv.sparse_tensor import SparseConvTensor
from pcdet_trail.utils.errors import ConfigError

B, D, H, W, C = 2, 2, 9, 11, 5


def _sparse():
    torch.manual_seed(0)
    cells = torch.stack(torch.meshgrid(torch.arange(B), torch.arange(D), torch.arange(H), torch.arange(W),
                                       indexing="ij"), -1).reshape(-1, 4)
    keep = torch.randperm(cells.shape[0])[:70]
    features = torch.randn(70, C, dtype=torch.float64, requires_grad=True)
    return SparseConvTensor(features, cells[keep].int(), [D, H, W], B), features


def _reference(sparse, features):
    """The scatter of OpenPCDet's HeightCompression: dense (B, C, D, H, W), then (B, C * D, H, W)."""
    dense = features.new_zeros(B, D, H, W, C)
    coords = sparse.indices.long()
    dense = dense.index_put((*coords.unbind(1),), features)
    return dense.permute(0, 4, 1, 2, 3).reshape(B, C * D, H, W)


@pytest.mark.parametrize("channels_last", [None, False, True])
def test_values_and_gradients_equal_the_scatter_then_permute(channels_last):
    sparse, features = _sparse()
    cfg = EasyDict(NUM_BEV_FEATURES=C * D)
    if channels_last is not None:
        cfg.CHANNELS_LAST = channels_last
    out = HeightCompression(cfg)({"encoded_spconv_tensor": sparse, "encoded_spconv_tensor_stride": 8})
    bev = out["spatial_features"]
    assert out["spatial_features_stride"] == 8
    assert bev.is_contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    ref = _reference(sparse, features)
    assert torch.equal(bev, ref)
    for layout in (torch.contiguous_format, torch.channels_last):  # whatever layout the gradient arrives in
        g = torch.randn(ref.shape, dtype=ref.dtype).contiguous(memory_format=layout)
        (ours,) = torch.autograd.grad(bev, features, g, retain_graph=True)
        (theirs,) = torch.autograd.grad(ref, features, g, retain_graph=True)
        assert torch.equal(ours, theirs)


def test_dense_keeps_spconvs_layouts_and_gradient():
    sparse, features = _sparse()
    ref = _reference(sparse, features).reshape(B, C, D, H, W)
    first, last = sparse.dense(), sparse.dense(channels_first=False)
    assert first.is_contiguous() and last.is_contiguous()
    assert torch.equal(first, ref) and torch.equal(last, ref.permute(0, 2, 3, 4, 1))
    g = torch.randn(ref.shape, dtype=ref.dtype)
    assert torch.equal(torch.autograd.grad(first, features, g)[0], torch.autograd.grad(ref, features, g)[0])


class _Detector(nn.Module):
    """backbone_3d -> map_to_bev_module -> backbone_2d, each recording what it saw."""

    def __init__(self):
        super().__init__()
        self.backbone_3d, self.backbone_2d = nn.Identity(), nn.Identity()
        self.map_to_bev_module = HeightCompression(EasyDict(NUM_BEV_FEATURES=C * D))

    def forward(self, sparse):
        self.seen = {"inside": low_precision_active("cpu"),
                     "autocast_here": torch.is_autocast_enabled("cpu")}
        return self.map_to_bev_module({"encoded_spconv_tensor": sparse, "encoded_spconv_tensor_stride": 8})


def test_between_autocast_regions_the_map_is_laid_out_for_the_bev_backbone():
    sparse, _ = _sparse()
    model = _Detector()
    assert not low_precision_active("cpu")
    with autocast_regions(model, "cpu", torch.bfloat16):
        bev = model(sparse)["spatial_features"]
    assert model.seen == {"inside": True, "autocast_here": False}  # map_to_bev itself runs in float32
    assert bev.dtype == torch.float64 and bev.is_contiguous(memory_format=torch.channels_last)
    assert not low_precision_active("cpu")  # the regions closed with the block
    bev = model(sparse)["spatial_features"]
    assert bev.is_contiguous()


def test_wrong_bev_channels_name_the_cfg_keys():
    sparse, _ = _sparse()
    with pytest.raises(ConfigError, match="NUM_BEV_FEATURES is 12"):
        HeightCompression(EasyDict(NUM_BEV_FEATURES=12))({"encoded_spconv_tensor": sparse,
                                                           "encoded_spconv_tensor_stride": 8})
