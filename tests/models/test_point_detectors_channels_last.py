"""The channels-last eval paths of PointRCNN and PV-RCNN equal the (B, C, N, 1) convolution paths they replace:
PointNet2MSG against OpenPCDet's call pattern of the same SA/FP modules, PointRCNNHead's point net and
PVRCNNHead's FC heads (eval: rows; training: OpenPCDet's Conv layouts) on random weights and BN statistics."""
from pathlib import Path

import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models.backbones_3d.pointnet2_backbone import PointNet2MSG
from pcdet_trail.models.roi_heads.pointrcnn_head import PointRCNNHead
from pcdet_trail.models.roi_heads.pvrcnn_head import PVRCNNHead

REPO = Path(__file__).resolve().parents[2]
TOL = 1e-5


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).norm() / b.norm().clamp(min=1e-30))


def randomize(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Fan-in scaled weights, random BN statistics (so eval BN is not the identity)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in module.state_dict().items():
            if not tensor.is_floating_point():
                continue
            if name.endswith("running_var"):
                tensor.copy_(torch.rand(tensor.shape, generator=gen) + 0.5)
            elif name.endswith(("running_mean", "bias")):
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * 0.1)
            elif tensor.dim() == 1:
                tensor.copy_(torch.rand(tensor.shape, generator=gen) + 0.5)
            else:
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * (2.0 / tensor[0].numel()) ** 0.5)
    return module


def openpcdet_pointnet2msg(backbone: PointNet2MSG, points: torch.Tensor, batch_size: int) -> torch.Tensor:
    """OpenPCDet's PointNet2MSG.forward: (B, C, N) features through the modules' (B, C, N) interfaces."""
    xyz = points[:, 1:4].contiguous().view(batch_size, -1, 3)
    features = points[:, 4:].view(batch_size, -1, points.shape[1] - 4).permute(0, 2, 1).contiguous()
    l_xyz, l_features = [xyz], [features]
    for sa in backbone.SA_modules:
        li_xyz, li_features = sa(l_xyz[-1], l_features[-1])
        l_xyz.append(li_xyz), l_features.append(li_features)
    for i in range(-1, -(len(backbone.FP_modules) + 1), -1):
        l_features[i - 1] = backbone.FP_modules[i](l_xyz[i - 1], l_xyz[i], l_features[i - 1], l_features[i])
    return l_features[0].permute(0, 2, 1).reshape(-1, l_features[0].shape[1])


def frame_points(batch_size: int, num_points: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    xyz = torch.rand(batch_size * num_points, 3, generator=gen) * torch.tensor([30.0, 30.0, 3.0])
    xyz -= torch.tensor([0.0, 15.0, 2.0])
    frame = torch.arange(batch_size).repeat_interleave(num_points)[:, None].float()
    return torch.cat([frame, xyz, torch.rand(batch_size * num_points, 1, generator=gen)], dim=1)


def test_pointnet2msg_channels_last_equals_openpcdet_call_pattern():
    cfg = cfg_from_yaml_file(str(REPO / "cfgs/kitti_models/pointrcnn_tiny.yaml"), EasyDict()).MODEL.BACKBONE_3D
    cfg.SA_CONFIG.NPOINTS = [128, 32, 16, 8]
    backbone = randomize(PointNet2MSG(cfg, input_channels=4), 0)
    points = frame_points(2, 512, 1)
    for train in (False, True):
        backbone.train(train)
        with torch.set_grad_enabled(train):
            ours = backbone({"points": points, "batch_size": 2})["point_features"]
            theirs = openpcdet_pointnet2msg(backbone, points, 2)
        assert ours.shape == theirs.shape == (1024, cfg.FP_MLPS[0][-1]) and rel(ours, theirs) < TOL


def test_pointrcnn_point_net_rows_equal_conv_layout():
    cfg = cfg_from_yaml_file(str(REPO / "cfgs/kitti_models/pointrcnn_tiny.yaml"), EasyDict()).MODEL.ROI_HEAD
    cfg.ROI_POINT_POOL.NUM_SAMPLED_POINTS = 64
    cfg.SA_CONFIG.NPOINTS = [16, 4, -1]
    head = randomize(PointRCNNHead(input_channels=cfg.XYZ_UP_LAYER[-1], model_cfg=cfg, num_class=1), 2).eval()
    gen = torch.Generator().manual_seed(3)
    pooled = torch.randn(12, 64, 5 + cfg.XYZ_UP_LAYER[-1], generator=gen)
    pooled[..., 0:3] *= 0.5
    pooled[3] = 0.0  # an empty RoI
    with torch.no_grad():
        rows = head._point_net(pooled)  # eval: channels-last, chunked
    conv = head._point_net(pooled)  # gradients wanted: OpenPCDet's (BM, C, S, 1) convolutions
    assert rows.shape == conv.shape == (12, cfg.SA_CONFIG.MLPS[-1][-1], 1) and rel(rows, conv) < TOL


def test_pvrcnn_fc_heads_rows_equal_conv1d():
    cfg = cfg_from_yaml_file(str(REPO / "cfgs/kitti_models/pv_rcnn_tiny.yaml"), EasyDict()).MODEL.ROI_HEAD
    head = randomize(PVRCNNHead(input_channels=32, model_cfg=cfg, num_class=1), 4).eval()
    grid = cfg.ROI_GRID_POOL.GRID_SIZE ** 3
    channels = sum(spec[-1] for spec in cfg.ROI_GRID_POOL.MLPS)
    pooled = torch.randn(10, grid, channels, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        cls_rows, reg_rows = head.fc_heads(pooled)
    cls_conv, reg_conv = head.fc_heads(pooled)  # gradients wanted: the Conv1d modules
    assert cls_rows.shape == cls_conv.shape == (10, 1) and reg_rows.shape == reg_conv.shape == (10, 7)
    assert rel(cls_rows, cls_conv) < TOL and rel(reg_rows, reg_conv) < TOL
    head.train()
    torch.manual_seed(0)
    cls_train, _ = head.fc_heads(pooled)
    torch.manual_seed(0)
    flat = pooled.permute(0, 2, 1).reshape(10, -1, 1)
    expected = head.cls_layers(head.shared_fc_layer(flat)).squeeze(-1)  # dropout draws as in OpenPCDet
    assert torch.equal(cls_train, expected)
