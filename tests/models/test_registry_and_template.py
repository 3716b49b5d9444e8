"""Registries, build_network, Detector3DTemplate's module chain and its checkpoint loading."""
import logging
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn as nn
from easydict import EasyDict

from pcdet_trail.models import backbones_2d, build_network, dense_heads, detectors, load_data_to_device
from pcdet_trail.models.backbones_3d import vfe
from pcdet_trail.models.detectors import Detector3DTemplate
from pcdet_trail.utils import checkpoint as checkpoint_io
from pcdet_trail.utils.checkpoint import CheckpointError, checkpoint_state, save_checkpoint
from pcdet_trail.utils.registry import UnknownNameError


# ----------------------------------------------------------------------------- a plugin, registered from outside
@vfe.register
class ToyVFE(nn.Module):
    def __init__(self, model_cfg, num_point_features, **kwargs):
        super().__init__()
        self.kwargs = kwargs
        self.linear = nn.Linear(num_point_features, 8)

    def get_output_feature_dim(self):
        return 8


@backbones_2d.register("ToyBEV")
class ToyBEVBackbone(nn.Module):
    def __init__(self, model_cfg, input_channels):
        super().__init__()
        self.input_channels = input_channels
        self.conv = nn.Conv2d(8, model_cfg.OUT, 1)
        self.bn = nn.BatchNorm1d(model_cfg.OUT)
        self.num_bev_features = model_cfg.OUT


@dense_heads.register
class ToyHead(nn.Module):
    def __init__(self, model_cfg, input_channels, num_class, **kwargs):
        super().__init__()
        self.kwargs = kwargs
        self.cls = nn.Linear(input_channels or 4, num_class)


@detectors.register
class ToyNet(Detector3DTemplate):
    def __init__(self, model_cfg, num_class, dataset):
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        self.module_list = self.build_networks()


def _dataset():
    return SimpleNamespace(class_names=["Car", "Pedestrian"], point_feature_encoder=SimpleNamespace(num_point_features=4),
                           grid_size=np.array([64, 64, 8]), point_cloud_range=np.array([0, -3.2, -3, 6.4, 3.2, 1.0]),
                           voxel_size=[0.1, 0.1, 0.5], depth_downsample_factor=None)


def _cfg(out=6):
    return EasyDict(NAME="ToyNet", VFE={"NAME": "ToyVFE"}, BACKBONE_2D={"NAME": "ToyBEV", "OUT": out},
                    DENSE_HEAD={"NAME": "ToyHead", "CLASS_AGNOSTIC": False})


def test_build_network_follows_topology_without_data_on_disk():
    model = build_network(_cfg(), num_class=2, dataset=_dataset())
    assert [type(m).__name__ for m in model.module_list] == ["ToyVFE", "ToyBEVBackbone", "ToyHead"]
    assert model.backbone_3d is None and model.roi_head is None and model.pfe is None
    assert next(iter(model.state_dict())) == "global_step"
    assert model.state_dict()["global_step"].dtype == torch.int64
    assert model.vfe.kwargs["grid_size"].tolist() == [64, 64, 8]
    head_kwargs = model.dense_head.kwargs
    assert head_kwargs["class_names"] == ["Car", "Pedestrian"] and head_kwargs["predict_boxes_when_training"] is False
    assert model.mode == "TRAIN"
    model.update_global_step()
    assert int(model.global_step) == 1
    assert not any(k.startswith("module_list") for k in model.state_dict())


@pytest.mark.parametrize("where, kind", [("NAME", "MODEL"), ("VFE", "MODEL.VFE"),
                                         ("BACKBONE_2D", "MODEL.BACKBONE_2D"), ("DENSE_HEAD", "MODEL.DENSE_HEAD")])
def test_unknown_name_lists_the_known_names(where, kind):
    cfg = _cfg()
    if where == "NAME":
        cfg.NAME = "Bogus"
    else:
        cfg[where].NAME = "Bogus"
    with pytest.raises(UnknownNameError) as err:
        build_network(cfg, num_class=2, dataset=_dataset())
    message = str(err.value)
    assert f"unknown {kind}.NAME 'Bogus'" in message and "known:" in message and "\n" not in message


def test_register_refuses_a_different_class_under_a_taken_name():
    with pytest.raises(ValueError, match="already has 'ToyVFE'"):
        vfe.register(type("ToyVFE", (nn.Module,), {}))
    assert vfe.register(ToyVFE) is ToyVFE  # the same class again is harmless


def _saved_model(tmp_path, name="m", **kw):
    torch.manual_seed(1)
    model = build_network(_cfg(**kw), num_class=2, dataset=_dataset())
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    path = save_checkpoint(checkpoint_state(model, optimizer, epoch=4, it=40), tmp_path / name)
    return model, optimizer, path


def test_load_params_from_file_is_non_strict_and_logs(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(checkpoint_io, "_TRANSFER_RULES", [])  # OpenPCDet's rule alone (plugins may add rules)
    source, _, path = _saved_model(tmp_path, out=6)
    target = build_network(_cfg(out=5), num_class=2, dataset=_dataset())  # BEV shapes differ
    logger = logging.getLogger("test_template.load")  # propagates to caplog whatever the project logger's setup
    with caplog.at_level(logging.INFO, logger="test_template.load"):
        target.load_params_from_file(path, logger=logger, to_cpu=True)
    assert torch.equal(target.vfe.linear.weight, source.vfe.linear.weight)
    assert "Not updated weight backbone_2d.conv.weight: (5, 8, 1, 1)" in caplog.text
    total = len(target.state_dict())
    mismatched = sum(1 for k, v in target.state_dict().items() if v.shape != source.state_dict()[k].shape)
    assert mismatched == 7  # conv weight/bias, 4 BN tensors (not num_batches_tracked), head weight
    assert f"==> Done (loaded {total - mismatched}/{total})" in caplog.text
    assert "==> Checkpoint trained from version: pcdet_trail+" in caplog.text


def test_load_params_accepts_a_bare_state_dict_and_pretrained_overrides(tmp_path):
    source, _, _ = _saved_model(tmp_path)
    bare = tmp_path / "bare.pth"
    torch.save(source.state_dict(), bare)
    target = build_network(_cfg(), num_class=2, dataset=_dataset())
    target.load_params_from_file(bare, to_cpu=True)
    assert torch.equal(target.dense_head.cls.weight, source.dense_head.cls.weight)
    pretrained = {"vfe.linear.weight": torch.full_like(source.vfe.linear.weight, 7.0)}
    torch.save({"model_state": pretrained}, tmp_path / "pre.pth")
    target.load_params_from_file(bare, to_cpu=True, pre_trained_path=tmp_path / "pre.pth")
    assert torch.all(target.vfe.linear.weight == 7.0)
    assert torch.equal(target.dense_head.cls.weight, source.dense_head.cls.weight)


def test_load_params_errors_are_one_line(tmp_path):
    model = build_network(_cfg(), num_class=2, dataset=_dataset())
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        model.load_params_from_file(tmp_path / "missing.pth")
    torch.save({"something": "else"}, tmp_path / "odd.pth")
    with pytest.raises(CheckpointError, match="no 'model_state'"):
        model.load_params_from_file(tmp_path / "odd.pth")


def test_load_params_with_optimizer_resumes_and_rejects_mismatch(tmp_path):
    source, source_opt, path = _saved_model(tmp_path)
    target = build_network(_cfg(), num_class=2, dataset=_dataset())
    optimizer = torch.optim.Adam(target.parameters(), lr=0.5)
    it, epoch = target.load_params_with_optimizer(path, to_cpu=True, optimizer=optimizer)
    assert (it, epoch) == (40, 4)
    assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    other = build_network(_cfg(out=5), num_class=2, dataset=_dataset())
    with pytest.raises(CheckpointError, match="does not match the model") as err:
        other.load_params_with_optimizer(path, to_cpu=True)
    assert "\n" not in str(err.value)


def test_load_data_to_device_converts_arrays_and_keeps_metadata():
    batch = {"points": np.zeros((3, 5), dtype=np.float64), "frame_id": np.array(["000001"]),
             "image_shape": np.array([[375, 1242]]), "batch_size": 1, "calib": [object()]}
    out = load_data_to_device(batch, "cpu")
    assert out["points"].dtype == torch.float32 and out["image_shape"].dtype == torch.int32
    assert isinstance(out["frame_id"], np.ndarray) and out["batch_size"] == 1


# --------------------------------------------------------------------- spconv 1.x / 2.1 weight layouts on load
@vfe.register
class ToySparseVFE(nn.Module):
    """A VFE holding sparse convs, so the template's layout conversion has something to convert."""

    def __init__(self, model_cfg, num_point_features, **kwargs):
        super().__init__()
        from pcdet_trail.ops import spconv

        self.conv_in = spconv.SubMConv3d(num_point_features, 16, 3, bias=False, indice_key="subm1")
        self.conv_down = spconv.SparseConv3d(16, 32, (3, 1, 1), stride=(2, 1, 1), bias=False)

    def get_output_feature_dim(self):
        return 32


def _sparse_cfg():
    return EasyDict(NAME="ToyNet", VFE={"NAME": "ToySparseVFE"})


@pytest.mark.parametrize("layout", ["1.x", "2.1-native"])
def test_old_spconv_weight_layouts_load_exactly(tmp_path, layout, caplog):
    torch.manual_seed(3)
    source = build_network(_sparse_cfg(), num_class=2, dataset=_dataset())
    state = source.state_dict()
    assert state["vfe.conv_in.weight"].shape == (16, 3, 3, 3, 4)  # [out, kD, kH, kW, in]
    old = dict(state)
    for key in ["vfe.conv_in.weight", "vfe.conv_down.weight"]:
        w = state[key]  # (out, kD, kH, kW, in)
        old[key] = w.permute(1, 2, 3, 4, 0) if layout == "1.x" else w.permute(1, 2, 3, 0, 4)
    torch.save({"model_state": old}, tmp_path / "old.pth")
    target = build_network(_sparse_cfg(), num_class=2, dataset=_dataset())
    with caplog.at_level(logging.INFO, logger="test_template.spconv"):
        target.load_params_from_file(tmp_path / "old.pth", logger=logging.getLogger("test_template.spconv"), to_cpu=True)
    for key, val in state.items():
        assert torch.equal(target.state_dict()[key], val), key
    total = len(state)
    assert f"==> Done (loaded {total}/{total})" in caplog.text
