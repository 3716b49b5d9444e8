"""MeanVFE, VoxelBackBone8x, VoxelResBackBone8x, HeightCompression and BaseBEVBackbone.

Key/shape equality with OpenPCDet is checked on the full-size cfgs without a forward; forwards run on a
tiny grid ([X, Y, Z] = [64, 64, 40], sparse shape [41, 64, 64]) so the file takes seconds.
"""
import importlib.util
import os
import sys

import numpy as np
import pytest
import torch
from easydict import EasyDict

import pcdet_trail.ops
from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models import backbones_2d, backbones_3d
from pcdet_trail.models.backbones_2d import map_to_bev
from pcdet_trail.models.backbones_2d.base_bev_backbone import BaseBEVBackbone
from pcdet_trail.models.backbones_2d.map_to_bev.height_compression import HeightCompression
from pcdet_trail.models.backbones_3d import spconv_backbone, vfe
from pcdet_trail.models.backbones_3d.spconv_backbone import VoxelBackBone8x, VoxelResBackBone8x, post_act_block
from pcdet_trail.models.backbones_3d.vfe.mean_vfe import MeanVFE
from pcdet_trail.ops import spconv

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FULL_CFGS = ['cfgs/kitti_models/second.yaml', 'cfgs/waymo_models/centerpoint.yaml',
             'cfgs/waymo_models/centerpoint_without_resnet.yaml']
TINY_GRID = np.array([64, 64, 40])
SECOND_BEV_CFG = EasyDict(NAME='BaseBEVBackbone', LAYER_NUMS=[5, 5], LAYER_STRIDES=[1, 2], NUM_FILTERS=[128, 256],
                          UPSAMPLE_STRIDES=[1, 2], NUM_UPSAMPLE_FILTERS=[256, 256])


def load_cfg(name: str) -> EasyDict:
    return cfg_from_yaml_file(os.path.join(REPO_ROOT, name), EasyDict())


def grid_of(cfg: EasyDict) -> np.ndarray:
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel_size = np.asarray(cfg.DATA_CONFIG.DATA_PROCESSOR[-1].VOXEL_SIZE, dtype=np.float32)
    return np.round((pcr[3:6] - pcr[0:3]) / voxel_size).astype(np.int64)


def reference_keys(reference_dir: str, cfg_name: str, prefixes) -> list:
    """[(key, shape string)] of one model of openpcdet_state_dict_keys.txt, only the given prefixes."""
    rows, current = [], None
    with open(os.path.join(reference_dir, 'openpcdet_state_dict_keys.txt')) as f:
        for line in f:
            if line.startswith('====='):
                current = line.split()[1]
            elif current == cfg_name and line.strip() and not line.startswith('#'):
                key, rest = line.split(' ', 1)
                if key.startswith(prefixes):
                    rows.append((key, rest.rsplit(' ', 1)[0]))
    return rows


def build_modules(cfg: EasyDict, grid: np.ndarray):
    """vfe, backbone_3d, map_to_bev, backbone_2d through the registries, with OpenPCDet's kwargs."""
    m = cfg.MODEL
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    v = vfe.__all__[m.VFE.NAME](model_cfg=m.VFE, num_point_features=num_features)
    b3d = backbones_3d.__all__[m.BACKBONE_3D.NAME](model_cfg=m.BACKBONE_3D,
                                                   input_channels=v.get_output_feature_dim(), grid_size=grid)
    to_bev = map_to_bev.__all__[m.MAP_TO_BEV.NAME](model_cfg=m.MAP_TO_BEV, grid_size=grid)
    b2d = backbones_2d.__all__[m.BACKBONE_2D.NAME](model_cfg=m.BACKBONE_2D, input_channels=to_bev.num_bev_features)
    return v, b3d, to_bev, b2d


def random_batch(num_voxels: int = 300, batch_size: int = 2, num_features: int = 4, seed: int = 0) -> dict:
    """Voxels at distinct random sites of the tiny grid, as the dataloader gives them (float coords)."""
    gen = torch.Generator().manual_seed(seed)
    shape = (batch_size, 41, 64, 64)
    linear = torch.randperm(int(np.prod(shape)), generator=gen)[:num_voxels]
    coords = torch.stack(torch.unravel_index(linear, shape), dim=1)  # (N, 4) b, z, y, x
    counts = torch.randint(1, 6, (num_voxels,), generator=gen)
    voxels = torch.randn(num_voxels, 5, num_features, generator=gen)
    voxels[torch.arange(5)[None, :] >= counts[:, None]] = 0.0  # zero padding rows, as voxelizers do
    return {'batch_size': batch_size, 'voxels': voxels, 'voxel_coords': coords.float(),
            'voxel_num_points': counts.float()}


def randomize_bn_(module: torch.nn.Module, seed: int = 0) -> None:
    gen = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen) * 0.1)


def sorted_sites(x):
    idx = x.indices.long()
    key = idx[:, 0]
    for axis, size in enumerate(x.spatial_shape):
        key = key * size + idx[:, axis + 1]
    order = torch.argsort(key)
    return key[order], x.features[order]


# ------------------------------------------------------------------------------------ registry and keys
def test_registries_hold_the_modules():
    assert vfe.__all__['MeanVFE'] is MeanVFE
    assert backbones_3d.__all__['VoxelBackBone8x'] is VoxelBackBone8x
    assert backbones_3d.__all__['VoxelResBackBone8x'] is VoxelResBackBone8x
    assert map_to_bev.__all__['HeightCompression'] is HeightCompression
    assert backbones_2d.__all__['BaseBEVBackbone'] is BaseBEVBackbone


@pytest.mark.parametrize('cfg_name', FULL_CFGS)
def test_state_dict_keys_and_shapes_match_openpcdet(cfg_name, reference_dir):
    cfg = load_cfg(cfg_name)
    v, b3d, to_bev, b2d = build_modules(cfg, grid_of(cfg))
    ours = [('backbone_3d.' + k, str(tuple(t.shape))) for k, t in b3d.state_dict().items()]
    ours += [('backbone_2d.' + k, str(tuple(t.shape))) for k, t in b2d.state_dict().items()]
    assert ours == reference_keys(reference_dir, cfg_name, ('backbone_3d.', 'backbone_2d.'))
    assert len(v.state_dict()) == 0 and len(to_bev.state_dict()) == 0  # no VFE / map_to_bev tensors in OpenPCDet
    assert b3d.num_point_features == 128 and to_bev.num_bev_features == 256 and b2d.num_bev_features == 512
    assert list(b3d.sparse_shape) == [41] + grid_of(cfg)[1::-1].tolist()
    x_conv4 = 128 if cfg.MODEL.BACKBONE_3D.NAME == 'VoxelResBackBone8x' else 64
    assert b3d.backbone_channels == {'x_conv1': 16, 'x_conv2': 32, 'x_conv3': 64, 'x_conv4': x_conv4}


def test_res_backbone_convs_are_biased_and_plain_ones_are_not():
    res = VoxelResBackBone8x(EasyDict(NAME='VoxelResBackBone8x'), 4, TINY_GRID)
    plain = VoxelBackBone8x(EasyDict(NAME='VoxelBackBone8x'), 4, TINY_GRID)
    assert res.conv1[0].conv1.bias is not None and res.conv4[2].conv2.bias is not None
    assert res.conv2[0][0].bias is None and res.conv_input[0].bias is None
    assert all(m.bias is None for m in plain.modules() if isinstance(m, spconv.SparseConvolution))
    unbiased = VoxelResBackBone8x(EasyDict(NAME='VoxelResBackBone8x', USE_BIAS=False), 4, TINY_GRID)
    assert unbiased.conv1[0].conv1.bias is None


# ------------------------------------------------------------------------------------------------- VFE
def test_mean_vfe_averages_the_valid_points_and_zeros_empty_voxels():
    voxels = torch.zeros(3, 4, 2)
    voxels[0, 0] = torch.tensor([1.0, 2.0])
    voxels[1, :3] = torch.tensor([[1.0, 0.0], [2.0, 3.0], [6.0, 3.0]])
    batch = MeanVFE(EasyDict(NAME='MeanVFE'), num_point_features=2)(
        {'voxels': voxels, 'voxel_num_points': torch.tensor([1, 3, 0])})
    expected = torch.tensor([[1.0, 2.0], [3.0, 2.0], [0.0, 0.0]])
    assert torch.allclose(batch['voxel_features'], expected)
    assert batch['voxel_features'].is_contiguous()


def test_mean_vfe_rejects_wrong_shapes():
    mean_vfe = MeanVFE(EasyDict(NAME='MeanVFE'), num_point_features=4)
    with pytest.raises(ValueError, match="voxels"):
        mean_vfe({'voxels': torch.zeros(3, 5, 5), 'voxel_num_points': torch.ones(3)})
    with pytest.raises(ValueError, match="voxel_num_points"):
        mean_vfe({'voxels': torch.zeros(3, 5, 4), 'voxel_num_points': torch.ones(2)})


# ---------------------------------------------------------------------------------------- 3D backbones
@pytest.mark.parametrize('backbone_cls', [VoxelBackBone8x, VoxelResBackBone8x])
@pytest.mark.parametrize('training', [False, True])
def test_backbone_chain_forward_on_tiny_grid(backbone_cls, training):
    torch.manual_seed(0)
    mean_vfe = MeanVFE(EasyDict(NAME='MeanVFE'), 4)
    backbone = backbone_cls(EasyDict(NAME=backbone_cls.__name__), 4, TINY_GRID)
    to_bev = HeightCompression(EasyDict(NAME='HeightCompression', NUM_BEV_FEATURES=256))
    bev = BaseBEVBackbone(SECOND_BEV_CFG, 256)
    for m in (backbone, bev):
        m.train(training)
    batch = bev(to_bev(backbone(mean_vfe(random_batch()))))

    expected = {'x_conv1': ([41, 64, 64], 16), 'x_conv2': ([21, 32, 32], 32), 'x_conv3': ([11, 16, 16], 64),
                'x_conv4': ([5, 8, 8], backbone.backbone_channels['x_conv4'])}
    for name, (shape, channels) in expected.items():
        x = batch['multi_scale_3d_features'][name]
        assert x.spatial_shape == shape and x.features.shape[1] == channels, name
        assert (x.indices[:, 1:] >= 0).all() and (x.indices[:, 1:] < torch.tensor(shape)).all()
    assert batch['multi_scale_3d_features']['x_conv1'].indices.shape[0] == 300  # SubM keeps the sites
    out = batch['encoded_spconv_tensor']
    assert out.spatial_shape == [2, 8, 8] and out.features.shape[1] == 128
    assert batch['encoded_spconv_tensor_stride'] == 8 and batch['spatial_features_stride'] == 8
    assert batch['multi_scale_3d_strides'] == {'x_conv1': 1, 'x_conv2': 2, 'x_conv3': 4, 'x_conv4': 8}
    assert batch['spatial_features'].shape == (2, 256, 8, 8)
    assert batch['spatial_features_2d'].shape == (2, 512, 8, 8)
    assert torch.isfinite(batch['spatial_features_2d']).all()
    if training:
        batch['spatial_features_2d'].square().mean().backward()
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in backbone.parameters())
        assert any(p.grad.abs().sum() > 0 for p in backbone.conv_input.parameters())


def _load_backbone_module_on_real_spconv(monkeypatch, real_spconv):
    """spconv_backbone.py executed a second time with `pcdet_trail.ops.spconv` = the real spconv.pytorch."""
    monkeypatch.setitem(sys.modules, 'pcdet_trail.ops.spconv', real_spconv)
    monkeypatch.setattr(pcdet_trail.ops, 'spconv', real_spconv)
    spec = importlib.util.spec_from_file_location('spconv_backbone_on_real_spconv', spconv_backbone.__file__)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.undo()
    return module


@pytest.mark.filterwarnings('ignore:Using a non-tuple sequence:UserWarning')  # inside spconv's dense()
@pytest.mark.parametrize('name', ['VoxelBackBone8x', 'VoxelResBackBone8x'])
def test_backbone_equals_the_same_layers_on_real_spconv(name, monkeypatch):
    real_spconv = pytest.importorskip('spconv.pytorch')
    reference_module = _load_backbone_module_on_real_spconv(monkeypatch, real_spconv)
    torch.manual_seed(0)
    ours = getattr(spconv_backbone, name)(EasyDict(NAME=name), 4, TINY_GRID)
    randomize_bn_(ours)
    for m in ours.modules():  # non-zero biases so the biased SubM convs are really checked
        if isinstance(m, spconv.SparseConvolution) and m.bias is not None:
            m.bias.data.normal_(0, 0.1)
    reference = getattr(reference_module, name)(EasyDict(NAME=name), 4, TINY_GRID)
    reference.load_state_dict(ours.state_dict(), strict=True)
    ours.eval()
    reference.eval()
    for m in reference.modules():  # spconv's CPU build adds biases only on its training path (same math)
        if isinstance(m, real_spconv.conv.SparseConvolution):
            m.train()
    batch = MeanVFE(EasyDict(NAME='MeanVFE'), 4)(random_batch(num_voxels=600))
    with torch.no_grad():
        out_ours = ours(dict(batch))
        out_ref = reference(dict(batch))
    pairs = [(k, out_ours['multi_scale_3d_features'][k], out_ref['multi_scale_3d_features'][k])
             for k in ('x_conv1', 'x_conv2', 'x_conv3', 'x_conv4')]
    pairs.append(('encoded', out_ours['encoded_spconv_tensor'], out_ref['encoded_spconv_tensor']))
    for key, a, b in pairs:
        key_a, feat_a = sorted_sites(a)
        key_b, feat_b = sorted_sites(b)
        assert torch.equal(key_a, key_b), key
        assert torch.allclose(feat_a, feat_b, atol=1e-4, rtol=1e-4), key
    assert torch.allclose(out_ours['encoded_spconv_tensor'].dense(), out_ref['encoded_spconv_tensor'].dense(),
                          atol=1e-4, rtol=1e-4)


def test_backbone_rejects_bad_inputs():
    with pytest.raises(ValueError, match='grid_size'):
        VoxelBackBone8x(EasyDict(NAME='VoxelBackBone8x'), 4, [64, 64])
    backbone = VoxelBackBone8x(EasyDict(NAME='VoxelBackBone8x'), 4, TINY_GRID)
    batch = MeanVFE(EasyDict(NAME='MeanVFE'), 4)(random_batch(num_voxels=10))
    with pytest.raises(ValueError, match='voxel_features'):
        backbone(dict(batch, voxel_features=batch['voxel_features'][:, :3]))
    with pytest.raises(ValueError, match='voxel_coords'):
        backbone(dict(batch, voxel_coords=batch['voxel_coords'][:, 1:]))


def test_post_act_block_conv_types():
    norm_fn = torch.nn.BatchNorm1d
    assert isinstance(post_act_block(4, 8, 3, 'k', conv_type='subm', norm_fn=norm_fn)[0], spconv.SubMConv3d)
    assert isinstance(post_act_block(4, 8, 3, 'k', stride=2, conv_type='spconv', norm_fn=norm_fn)[0],
                      spconv.SparseConv3d)
    assert isinstance(post_act_block(8, 4, 3, 'k', conv_type='inverseconv', norm_fn=norm_fn)[0],
                      spconv.SparseInverseConv3d)
    with pytest.raises(ValueError, match='conv_type'):
        post_act_block(4, 8, 3, 'k', conv_type='dense', norm_fn=norm_fn)
    with pytest.raises(ValueError, match='norm_fn'):
        post_act_block(4, 8, 3, 'k')


# ----------------------------------------------------------------------------------- HeightCompression
def test_height_compression_stacks_z_into_channels_c_major():
    features = torch.tensor([[1.0, 10.0], [2.0, 20.0]])  # 2 sites, C = 2
    indices = torch.tensor([[0, 0, 1, 2], [1, 1, 0, 3]], dtype=torch.int32)  # [b, z, y, x], D = 2
    sparse = spconv.SparseConvTensor(features, indices, [2, 3, 4], batch_size=2)
    to_bev = HeightCompression(EasyDict(NAME='HeightCompression', NUM_BEV_FEATURES=4))
    out = to_bev({'encoded_spconv_tensor': sparse, 'encoded_spconv_tensor_stride': 8})
    bev = out['spatial_features']
    assert bev.shape == (2, 4, 3, 4) and out['spatial_features_stride'] == 8
    # channel index c * D + d
    assert bev[0, 0, 1, 2] == 1.0 and bev[0, 2, 1, 2] == 10.0
    assert bev[1, 1, 0, 3] == 2.0 and bev[1, 3, 0, 3] == 20.0
    assert bev.abs().sum() == 33.0


def test_height_compression_errors_name_the_key():
    with pytest.raises(ValueError, match='NUM_BEV_FEATURES'):
        HeightCompression(EasyDict(NAME='HeightCompression'))
    sparse = spconv.SparseConvTensor(torch.ones(1, 2), torch.zeros(1, 4, dtype=torch.int32), [3, 2, 2], 1)
    to_bev = HeightCompression(EasyDict(NAME='HeightCompression', NUM_BEV_FEATURES=4))
    with pytest.raises(ValueError, match='NUM_BEV_FEATURES'):
        to_bev({'encoded_spconv_tensor': sparse, 'encoded_spconv_tensor_stride': 8})


# ------------------------------------------------------------------------------------- BaseBEVBackbone
def test_bev_backbone_fractional_upsample_uses_a_strided_conv():
    cfg = EasyDict(LAYER_NUMS=[1, 1], LAYER_STRIDES=[1, 2], NUM_FILTERS=[8, 16],
                   UPSAMPLE_STRIDES=[0.5, 1], NUM_UPSAMPLE_FILTERS=[4, 4])
    bev = BaseBEVBackbone(cfg, input_channels=6)
    down = bev.deblocks[0][0]
    assert isinstance(down, torch.nn.Conv2d) and down.kernel_size == (2, 2) and down.stride == (2, 2)
    assert isinstance(bev.deblocks[1][0], torch.nn.ConvTranspose2d)
    out = bev({'spatial_features': torch.randn(2, 6, 16, 12)})['spatial_features_2d']
    assert out.shape == (2, 8, 8, 6) and bev.num_bev_features == 8


def test_bev_backbone_conv_for_no_stride_and_extra_deblock():
    cfg = EasyDict(LAYER_NUMS=[1], LAYER_STRIDES=[2], NUM_FILTERS=[8], UPSAMPLE_STRIDES=[1],
                   NUM_UPSAMPLE_FILTERS=[8], USE_CONV_FOR_NO_STRIDE=True)
    bev = BaseBEVBackbone(cfg, input_channels=3)
    assert isinstance(bev.deblocks[0][0], torch.nn.Conv2d) and bev.deblocks[0][0].kernel_size == (1, 1)
    assert bev({'spatial_features': torch.randn(1, 3, 8, 8)})['spatial_features_2d'].shape == (1, 8, 4, 4)
    plain = BaseBEVBackbone(EasyDict(LAYER_NUMS=[1], LAYER_STRIDES=[1], NUM_FILTERS=[8]), input_channels=3)
    assert len(plain.deblocks) == 0 and plain.num_bev_features == 8
    assert plain({'spatial_features': torch.randn(1, 3, 5, 5)})['spatial_features_2d'].shape == (1, 8, 5, 5)


def test_bev_backbone_rejects_inconsistent_cfg():
    with pytest.raises(ValueError, match='LAYER_NUMS'):
        BaseBEVBackbone(EasyDict(LAYER_NUMS=[1, 1], LAYER_STRIDES=[1], NUM_FILTERS=[8, 8]), 3)
    with pytest.raises(ValueError, match='UPSAMPLE_STRIDES'):
        BaseBEVBackbone(EasyDict(LAYER_NUMS=[1], LAYER_STRIDES=[1], NUM_FILTERS=[8],
                                 UPSAMPLE_STRIDES=[1, 2], NUM_UPSAMPLE_FILTERS=[8]), 3)


# ------------------------------------------------------------------------------------------------ CUDA
@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason='needs a CUDA GPU; the CPU path is tested above')
@pytest.mark.parametrize('backbone_cls', [VoxelBackBone8x, VoxelResBackBone8x])
def test_backbone_chain_cuda_equals_cpu(backbone_cls):
    torch.manual_seed(0)
    chain = torch.nn.ModuleList([MeanVFE(EasyDict(NAME='MeanVFE'), 4),
                                 backbone_cls(EasyDict(NAME=backbone_cls.__name__), 4, TINY_GRID),
                                 HeightCompression(EasyDict(NAME='HeightCompression', NUM_BEV_FEATURES=256)),
                                 BaseBEVBackbone(SECOND_BEV_CFG, 256)]).eval()
    randomize_bn_(chain)
    outputs = []
    for device in ('cpu', 'cuda'):
        batch = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in random_batch().items()}
        chain.to(device)
        with torch.no_grad():
            for m in chain:
                batch = m(batch)
        outputs.append(batch['spatial_features_2d'].cpu())
    assert torch.allclose(outputs[0], outputs[1], atol=1e-4, rtol=1e-4)
