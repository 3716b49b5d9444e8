"""Compare pcdet-trail's backbone modules with OpenPCDet's own, intermediate by intermediate.

    python benchmarks/compare_openpcdet.py --openpcdet /path/to/OpenPCDet [--frames 2] [--points 20000]

For each of kitti_models/second.yaml, waymo_models/centerpoint.yaml and
waymo_models/centerpoint_without_resnet.yaml it builds MeanVFE, the 3D backbone, HeightCompression and
BaseBEVBackbone twice: ours (pcdet_trail, pure torch) and OpenPCDet's module files from the given checkout
running on the real `spconv.pytorch` (pip install spconv==2.3.8). Our random weights and BN statistics are
copied into OpenPCDet's modules with `load_state_dict(strict=True)`; both get the same voxels of synthetic
LiDAR-like frames (full-size grids) and every batch_dict intermediate is compared: in eval mode, then in
train mode (batch statistics) together with the gradients of every backbone parameter. Forward
intermediates pass at max|ours - OpenPCDet| / max|OpenPCDet| <= 1e-4 (sites must be identical); gradients,
which float32 noise moves far more in this deep random net, pass when they are within 3x of the distance
between ours and ours on voxels perturbed by 1e-6 (the columns then read: |d| and |floor|, norm-relative).

Only OpenPCDet's leaf module files are executed: its package `__init__` files (which import the CUDA
extensions) are replaced by empty packages pointing at the checkout's folders. spconv runs at 1 thread
because its CPU rulebook is racy at 2 (see /work/shared/reference/cpu_anchors.md). spconv's CPU build
cannot run biased sparse convs in inference mode ("cpu don't support act and bias"), so for
VoxelResBackBone8x OpenPCDet's sparse conv modules run with their training flag on: spconv then adds the
bias after the conv (the same arithmetic); its BatchNorms stay in eval mode. spconv's backward also needs a
small patch on a CPU-only torch (see `bench_second.patch_spconv_cpu_backward`).
Exit status 1 when a comparison exceeds the tolerance.
"""
import argparse
import copy
import importlib
import sys
import types
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_second import grid_size_of, kitti_like_points, patch_spconv_cpu_backward, voxelize  # noqa: E402
from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402
from easydict import EasyDict  # noqa: E402

CFGS = ['cfgs/kitti_models/second.yaml', 'cfgs/waymo_models/centerpoint.yaml',
        'cfgs/waymo_models/centerpoint_without_resnet.yaml']
PACKAGES = ['pcdet', 'pcdet.utils', 'pcdet.models', 'pcdet.models.backbones_3d', 'pcdet.models.backbones_3d.vfe',
            'pcdet.models.backbones_2d', 'pcdet.models.backbones_2d.map_to_bev']
REL_TOL = 1e-4  # max |ours - theirs| / max |theirs|, float32 through ~20 layers


def import_openpcdet_modules(openpcdet_dir: Path) -> Dict[str, types.ModuleType]:
    """OpenPCDet's four module files, imported without running its package `__init__` files."""
    if not (openpcdet_dir / 'pcdet' / 'models' / 'backbones_3d' / 'spconv_backbone.py').is_file():
        raise FileNotFoundError(f"--openpcdet {openpcdet_dir}: not an OpenPCDet checkout "
                                f"(pcdet/models/backbones_3d/spconv_backbone.py missing)")
    for name in PACKAGES:
        package = types.ModuleType(name)
        package.__path__ = [str(openpcdet_dir.joinpath(*name.split('.')))]
        sys.modules[name] = package
    return {
        'vfe': importlib.import_module('pcdet.models.backbones_3d.vfe.mean_vfe'),
        'backbone_3d': importlib.import_module('pcdet.models.backbones_3d.spconv_backbone'),
        'map_to_bev': importlib.import_module('pcdet.models.backbones_2d.map_to_bev.height_compression'),
        'backbone_2d': importlib.import_module('pcdet.models.backbones_2d.base_bev_backbone'),
    }


def build_chain(cfg: EasyDict, grid_size: np.ndarray, num_point_features: int, modules: Dict) -> torch.nn.ModuleDict:
    """vfe -> backbone_3d -> map_to_bev -> backbone_2d with OpenPCDet's constructor kwargs."""
    m = cfg.MODEL
    vfe = getattr(modules['vfe'], m.VFE.NAME)(model_cfg=m.VFE, num_point_features=num_point_features)
    b3d = getattr(modules['backbone_3d'], m.BACKBONE_3D.NAME)(
        model_cfg=m.BACKBONE_3D, input_channels=vfe.get_output_feature_dim(), grid_size=grid_size)
    to_bev = getattr(modules['map_to_bev'], m.MAP_TO_BEV.NAME)(model_cfg=m.MAP_TO_BEV, grid_size=grid_size)
    b2d = getattr(modules['backbone_2d'], m.BACKBONE_2D.NAME)(model_cfg=m.BACKBONE_2D,
                                                              input_channels=to_bev.num_bev_features)
    return torch.nn.ModuleDict({'vfe': vfe, 'backbone_3d': b3d, 'map_to_bev_module': to_bev, 'backbone_2d': b2d})


def randomize_(chain: torch.nn.Module, seed: int) -> None:
    """Random weights and BN running statistics, so eval mode exercises every parameter."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in chain.state_dict().items():
            if tensor.dtype != torch.float32:
                continue
            if name.endswith('running_var'):
                tensor.copy_(torch.rand(tensor.shape, generator=gen) + 0.5)
            elif name.endswith('running_mean') or name.endswith('bias'):
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * 0.1)
            elif name.endswith('weight') and tensor.dim() == 1:  # BN gamma
                tensor.copy_(torch.rand(tensor.shape, generator=gen) + 0.5)
            else:  # conv weights: keep activations O(1) through the depth
                fan_in = tensor[0].numel() if tensor.dim() == 5 else tensor.shape[1] * tensor[0, 0].numel()
                tensor.copy_(torch.randn(tensor.shape, generator=gen) * (2.0 / fan_in) ** 0.5)


def make_batch(cfg: EasyDict, num_frames: int, num_points: int, seed: int) -> dict:
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    proc = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == 'transform_points_to_voxels'][0]
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    voxels, coords, num_points_per_voxel = [], [], []
    for frame in range(num_frames):
        points, _ = kitti_like_points(num_points, pcr, num_features, seed=seed + frame)
        v, c, n = voxelize(points, pcr, np.asarray(proc.VOXEL_SIZE), proc.MAX_POINTS_PER_VOXEL,
                           proc.MAX_NUMBER_OF_VOXELS['test'])
        voxels.append(v)
        coords.append(np.pad(c, ((0, 0), (1, 0)), constant_values=frame))
        num_points_per_voxel.append(n)
    return {'batch_size': num_frames,
            'voxels': torch.from_numpy(np.concatenate(voxels)),
            'voxel_coords': torch.from_numpy(np.concatenate(coords)).float(),  # as load_data_to_gpu gives it
            'voxel_num_points': torch.from_numpy(np.concatenate(num_points_per_voxel)).float()}


def run_chain(chain: torch.nn.Module, batch: dict) -> dict:
    batch_dict = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in batch.items()}
    for name in ('vfe', 'backbone_3d', 'map_to_bev_module', 'backbone_2d'):
        batch_dict = chain[name](batch_dict)
    return batch_dict


def sorted_sparse(x) -> Tuple[torch.Tensor, torch.Tensor]:
    """(sorted linear site keys, features in that order): spconv and ours may order sites differently."""
    idx = x.indices.long()
    key = idx[:, 0]
    for axis, size in enumerate(x.spatial_shape):
        key = key * size + idx[:, axis + 1]
    order = torch.argsort(key)
    return key[order], x.features[order]


def diff_row(name: str, ours: torch.Tensor, theirs: torch.Tensor) -> Tuple[str, float, float, bool]:
    max_abs = (ours.detach() - theirs.detach()).abs().max().item() if ours.numel() else 0.0
    scale = theirs.detach().abs().max().item() if theirs.numel() else 0.0
    rel = max_abs / max(scale, 1e-12)
    return name, max_abs, rel, rel <= REL_TOL


def compare_outputs(ours: dict, theirs: dict) -> List[Tuple]:
    rows = [diff_row('voxel_features', ours['voxel_features'], theirs['voxel_features'])]
    sparse = [('multi_scale_3d_features.' + k, ours['multi_scale_3d_features'][k],
               theirs['multi_scale_3d_features'][k]) for k in ('x_conv1', 'x_conv2', 'x_conv3', 'x_conv4')]
    sparse.append(('encoded_spconv_tensor', ours['encoded_spconv_tensor'], theirs['encoded_spconv_tensor']))
    for name, a, b in sparse:
        key_a, feat_a = sorted_sparse(a)
        key_b, feat_b = sorted_sparse(b)
        if list(a.spatial_shape) != list(b.spatial_shape) or not torch.equal(key_a, key_b):
            rows.append((name + ' (sites)', float('nan'), float('nan'), False))
            continue
        rows.append(diff_row(f'{name} ({len(key_a)} sites)', feat_a, feat_b))
    for key in ('spatial_features', 'spatial_features_2d'):
        rows.append(diff_row(f'{key} {tuple(ours[key].shape)}', ours[key], theirs[key]))
    for key in ('encoded_spconv_tensor_stride', 'spatial_features_stride', 'multi_scale_3d_strides'):
        rows.append((key, 0.0, 0.0, ours[key] == theirs[key]))
    return rows


def perturbed(batch: dict, seed: int, rel: float = 1e-6) -> dict:
    """The batch with its voxels scaled by 1 + rel * N(0, 1): float32-sized input noise."""
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(batch['voxels'].shape, generator=gen)
    return dict(batch, voxels=batch['voxels'] * (1 + rel * noise))


def norm_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm().clamp_min(1e-30)).item()


def compare_gradients(chains: Dict[str, torch.nn.Module], outputs: Dict[str, dict], seed: int) -> List[Tuple]:
    """Back-propagate one random projection of spatial_features_2d through ours, OpenPCDet's and ours on
    perturbed voxels ('floor'). Train-mode gradients of this deep random net are ill-conditioned (1e-6 input
    noise moves them by ~1e-2), so each parameter passes when |ours - theirs| <= 3 x |ours - floor| (norms)."""
    gen = torch.Generator().manual_seed(seed)
    probe = torch.randn(outputs['ours']['spatial_features_2d'].shape, generator=gen)
    for name in ('ours', 'theirs', 'floor'):
        (outputs[name]['spatial_features_2d'] * probe).sum().backward()
    theirs, floor = dict(chains['theirs'].named_parameters()), dict(chains['floor'].named_parameters())
    worst, count = None, 0
    for name, p in chains['ours'].named_parameters():
        err, noise = norm_rel(p.grad, theirs[name].grad), norm_rel(p.grad, floor[name].grad)
        ratio = err / max(noise, 1e-7)
        count += 1
        if worst is None or ratio > worst[0]:
            worst = (ratio, name, err, noise)
    ratio, name, err, noise = worst
    return [(f'{count} param grads, worst |d|/|floor| = {ratio:.2g}: {name}', err, noise, ratio <= 3.0)]


def set_eval(chain: torch.nn.Module, spconv_training_flag: bool) -> None:
    chain.eval()
    if spconv_training_flag:  # see module docstring: spconv CPU adds conv biases only in training mode
        import spconv.pytorch as spconv
        for m in chain.modules():
            if isinstance(m, spconv.conv.SparseConvolution):
                m.train()


def compare_cfg(cfg_path: str, theirs_modules: Dict, args) -> List[Tuple]:
    from pcdet_trail.models.backbones_2d import base_bev_backbone
    from pcdet_trail.models.backbones_2d.map_to_bev import height_compression
    from pcdet_trail.models.backbones_3d import spconv_backbone
    from pcdet_trail.models.backbones_3d.vfe import mean_vfe
    ours_modules = {'vfe': mean_vfe, 'backbone_3d': spconv_backbone, 'map_to_bev': height_compression,
                    'backbone_2d': base_bev_backbone}
    cfg = cfg_from_yaml_file(str(REPO_ROOT / cfg_path), EasyDict())
    grid = grid_size_of(cfg)
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    ours_chain = build_chain(cfg, grid, num_features, ours_modules)
    theirs_chain = build_chain(cfg, grid, num_features, theirs_modules)
    randomize_(ours_chain, args.seed)
    theirs_chain.load_state_dict(ours_chain.state_dict(), strict=True)
    batch = make_batch(cfg, args.frames, args.points, args.seed)
    biased = cfg.MODEL.BACKBONE_3D.NAME == 'VoxelResBackBone8x'

    rows = []
    ours_chain.eval()
    set_eval(theirs_chain, spconv_training_flag=biased)
    with torch.no_grad():
        rows += [('eval',) + r for r in compare_outputs(run_chain(ours_chain, batch), run_chain(theirs_chain, batch))]
    chains = {'ours': ours_chain, 'theirs': theirs_chain, 'floor': copy.deepcopy(ours_chain)}
    for chain in chains.values():
        chain.train()
    outputs = {'ours': run_chain(ours_chain, batch), 'theirs': run_chain(theirs_chain, batch),
               'floor': run_chain(chains['floor'], perturbed(batch, args.seed))}
    rows += [('train',) + r for r in compare_outputs(outputs['ours'], outputs['theirs'])]
    rows += [('train',) + r for r in compare_gradients(chains, outputs, args.seed)]
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--openpcdet', type=Path, required=True, help='OpenPCDet checkout (folder holding pcdet/)')
    parser.add_argument('--frames', type=int, default=2, help='frames per batch')
    parser.add_argument('--points', type=int, default=20000, help='points per synthetic frame')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--cfgs', nargs='+', default=CFGS)
    args = parser.parse_args()
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        parser.error("the reference needs the real spconv: pip install spconv==2.3.8")
    torch.set_num_threads(1)
    patch_spconv_cpu_backward()
    try:
        theirs_modules = import_openpcdet_modules(args.openpcdet.resolve())
    except FileNotFoundError as error:
        parser.error(str(error))
    all_ok = True
    print(f"tolerance: max|ours - OpenPCDet| / max|OpenPCDet| <= {REL_TOL:g}; {args.frames} frames x "
          f"{args.points} points; torch {torch.__version__}, spconv {importlib.import_module('spconv').__version__}")
    for cfg_path in args.cfgs:
        print(f"\n== {cfg_path}")
        print(f"{'mode':6s} {'intermediate':58s} {'max abs diff':>13s} {'rel diff':>10s}  ok")
        for mode, name, max_abs, rel, ok in compare_cfg(cfg_path, theirs_modules, args):
            all_ok &= bool(ok)
            print(f"{mode:6s} {name:58s} {max_abs:13.3e} {rel:10.2e}  {'yes' if ok else 'NO'}")
    print('\nALL EQUAL' if all_ok else '\nMISMATCH')
    return 0 if all_ok else 1


if __name__ == '__main__':
    sys.exit(main())
