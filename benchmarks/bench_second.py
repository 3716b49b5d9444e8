"""SECOND speed on one KITTI-size frame: pcdet-trail against OpenPCDet's VoxelBackBone8x on real spconv.

    python benchmarks/bench_second.py [--threads 2] [--repeats 7] [--points 20000] [--device cpu|cuda]
                                      [--bf16 auto|force|off] [--no-fuse-row]

Columns: ours in float32, ours under `--use_amp`'s autocast (bf16 on the CPU, only where the CPU has
AMX / AVX512-BF16, or with `--bf16 force`, then headed "emulated"; fp16 on CUDA), OpenPCDet+spconv in
float32, and the ratios to the reference. Wall-clock medians, and process CPU time (all threads) in brackets.

The reference is OpenPCDet's VoxelBackBone8x layer list (`pcdet/models/backbones_3d/spconv_backbone.py`)
rebuilt here from
`spconv.pytorch` modules (pip install spconv==2.3.8, CPU build), carrying our weights. Rows:
* backbone_3d forward / forward+backward: VoxelBackBone8x alone, voxels -> encoded tensor (+ dense BEV);
* SECOND forward (eval, incl. NMS) / forward+backward (train, loss.backward()): the whole detector,
  whose only difference between the two columns is the 3D backbone (the 2D part and head are the same
  torch code on both sides). Needs SECONDNet in the registry; skipped otherwise.
Before timing, both backbones run once at 1 thread and their BEV maps are compared (spconv's CPU
rulebook is racy at 2 threads, so its outputs there are not exact; the timing still is its speed).
The frame is synthetic and LiDAR-like (48-beam ground rings in the front 90 degrees, 15 car-sized boxes,
uniform clutter), voxelized with the cfg's voxel size and caps (test cap for forward, train cap for
training). Medians over `--repeats` runs after one warm-up, ours and the reference interleaved.
"""
import argparse
import copy
import os
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, List, Optional, Tuple

import numpy as np
import torch
import torch.nn as nn

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(REPO_ROOT))
SENSOR_HEIGHT = 1.73
CAR_SIZE = np.array([3.9, 1.6, 1.56])


# ----------------------------------------------------------------------------------------------- frames
def grid_size_of(cfg) -> np.ndarray:
    """[X, Y, Z] voxel counts of a detector cfg (as DataProcessor computes them)."""
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    proc = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == 'transform_points_to_voxels'][0]
    return np.round((pcr[3:6] - pcr[0:3]) / np.asarray(proc.VOXEL_SIZE, dtype=np.float32)).astype(np.int64)


def _box_surface_points(boxes: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points spread over the faces of (M, 7) boxes, uniformly among boxes."""
    which = rng.integers(0, len(boxes), n)
    local = rng.uniform(-0.5, 0.5, (n, 3))
    axis = rng.integers(0, 3, n)  # push one coordinate onto a face
    local[np.arange(n), axis] = rng.choice([-0.5, 0.5], n)
    b = boxes[which]
    local *= b[:, 3:6]
    cos, sin = np.cos(b[:, 6]), np.sin(b[:, 6])
    x = local[:, 0] * cos - local[:, 1] * sin + b[:, 0]
    y = local[:, 0] * sin + local[:, 1] * cos + b[:, 1]
    return np.stack([x, y, local[:, 2] + b[:, 2]], axis=1)


def kitti_like_points(num_points: int, pcr: np.ndarray, num_features: int = 4, num_boxes: int = 15,
                      seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """(points (N, num_features) float32 inside pcr, car boxes (num_boxes, 7)): 50% ground rings,
    30% box surfaces, 20% uniform clutter; front 90 degrees when pcr starts at x = 0 (KITTI), else 360."""
    rng = np.random.default_rng(seed)
    front_only = pcr[0] >= 0
    half_fov = np.pi / 4 if front_only else np.pi
    max_range = float(np.hypot(max(abs(pcr[0]), abs(pcr[3])), max(abs(pcr[1]), abs(pcr[4]))))

    n_ground, n_box = num_points // 2, (3 * num_points) // 10
    elevation = rng.choice(np.deg2rad(np.linspace(-24.8, -2.0, 48)), n_ground)
    azimuth = rng.uniform(-half_fov, half_fov, n_ground)
    rng_ground = np.minimum(SENSOR_HEIGHT / np.tan(-elevation), max_range)
    ground = np.stack([rng_ground * np.cos(azimuth), rng_ground * np.sin(azimuth),
                       -SENSOR_HEIGHT + rng.normal(0, 0.02, n_ground)], axis=1)

    dist = rng.uniform(5.0, 0.8 * max_range, num_boxes)
    box_az = rng.uniform(-0.8 * half_fov, 0.8 * half_fov, num_boxes)
    sizes = CAR_SIZE * rng.uniform(0.9, 1.1, (num_boxes, 3))
    boxes = np.concatenate([np.stack([dist * np.cos(box_az), dist * np.sin(box_az),
                                      -SENSOR_HEIGHT + sizes[:, 2] / 2], axis=1),
                            sizes, rng.uniform(-np.pi, np.pi, (num_boxes, 1))], axis=1)
    on_boxes = _box_surface_points(boxes, n_box, rng)

    clutter = rng.uniform(pcr[0:3], pcr[3:6], (num_points - n_ground - n_box, 3))
    xyz = np.concatenate([ground, on_boxes, clutter])
    extra = rng.uniform(0, 1, (len(xyz), num_features - 3))
    points = np.concatenate([xyz, extra], axis=1).astype(np.float32)
    inside = np.all((points[:, :3] >= pcr[0:3]) & (points[:, :3] < pcr[3:6]), axis=1)
    return rng.permutation(points[inside]), boxes.astype(np.float32)


def voxelize(points: np.ndarray, pcr: np.ndarray, voxel_size: np.ndarray, max_points: int,
             max_voxels: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hard voxelization as spconv's PointToVoxel: voxels in order of their first point, extra points and
    voxels dropped. Returns voxels (V, max_points, C) zero-padded, coords (V, 3) [z, y, x], counts (V,)."""
    grid = np.round((pcr[3:6] - pcr[0:3]) / voxel_size).astype(np.int64)
    cell = np.floor((points[:, :3] - pcr[0:3]) / voxel_size).astype(np.int64)  # (N, 3) x, y, z
    valid = np.all((cell >= 0) & (cell < grid), axis=1)
    points, cell = points[valid], cell[valid]
    key = (cell[:, 2] * grid[1] + cell[:, 1]) * grid[0] + cell[:, 0]
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    appearance = np.argsort(first)  # unique voxels by first point
    voxel_id = np.empty_like(appearance)
    voxel_id[appearance] = np.arange(len(appearance))
    vid = voxel_id[inverse.reshape(-1)]  # (N,)
    counts = np.bincount(vid)
    order = np.argsort(vid, kind='stable')
    slot = np.empty(len(vid), dtype=np.int64)
    slot[order] = np.arange(len(vid)) - (np.cumsum(counts) - counts)[vid[order]]
    num_voxels = min(len(counts), max_voxels)
    keep = (slot < max_points) & (vid < num_voxels)
    voxels = np.zeros((num_voxels, max_points, points.shape[1]), dtype=np.float32)
    voxels[vid[keep], slot[keep]] = points[keep]
    coords = cell[first[appearance[:num_voxels]]][:, ::-1].astype(np.int32)
    return voxels, np.ascontiguousarray(coords), np.minimum(counts[:num_voxels], max_points).astype(np.int32)


# -------------------------------------------------------------------------------------------- reference
def _ref_block(sp, c_in: int, c_out: int, indice_key: str, stride=1, padding=1, strided: bool = False):
    if strided:
        conv = sp.SparseConv3d(c_in, c_out, 3, stride=stride, padding=padding, bias=False, indice_key=indice_key)
    else:
        conv = sp.SubMConv3d(c_in, c_out, 3, bias=False, indice_key=indice_key)
    return sp.SparseSequential(conv, nn.BatchNorm1d(c_out, eps=1e-3, momentum=0.01), nn.ReLU())


class ReferenceVoxelBackBone8x(nn.Module):
    """OpenPCDet's VoxelBackBone8x layer list on real spconv.pytorch; same state_dict keys as ours."""

    def __init__(self, input_channels: int, grid_size: np.ndarray):
        super().__init__()
        import spconv.pytorch as sp
        self.sp = sp
        self.sparse_shape = np.asarray(grid_size)[::-1] + [1, 0, 0]
        self.conv_input = sp.SparseSequential(
            sp.SubMConv3d(input_channels, 16, 3, padding=1, bias=False, indice_key='subm1'),
            nn.BatchNorm1d(16, eps=1e-3, momentum=0.01), nn.ReLU())
        self.conv1 = sp.SparseSequential(_ref_block(sp, 16, 16, 'subm1'))
        self.conv2 = sp.SparseSequential(_ref_block(sp, 16, 32, 'spconv2', 2, 1, strided=True),
                                         _ref_block(sp, 32, 32, 'subm2'), _ref_block(sp, 32, 32, 'subm2'))
        self.conv3 = sp.SparseSequential(_ref_block(sp, 32, 64, 'spconv3', 2, 1, strided=True),
                                         _ref_block(sp, 64, 64, 'subm3'), _ref_block(sp, 64, 64, 'subm3'))
        self.conv4 = sp.SparseSequential(_ref_block(sp, 64, 64, 'spconv4', 2, (0, 1, 1), strided=True),
                                         _ref_block(sp, 64, 64, 'subm4'), _ref_block(sp, 64, 64, 'subm4'))
        self.conv_out = sp.SparseSequential(
            sp.SparseConv3d(64, 128, (3, 1, 1), stride=(2, 1, 1), padding=0, bias=False, indice_key='spconv_down2'),
            nn.BatchNorm1d(128, eps=1e-3, momentum=0.01), nn.ReLU())
        self.num_point_features = 128

    def forward(self, batch_dict: dict) -> dict:
        x = self.sp.SparseConvTensor(batch_dict['voxel_features'], batch_dict['voxel_coords'].int(),
                                     [int(s) for s in self.sparse_shape], batch_dict['batch_size'])
        x_conv1 = self.conv1(self.conv_input(x))
        x_conv2 = self.conv2(x_conv1)
        x_conv3 = self.conv3(x_conv2)
        x_conv4 = self.conv4(x_conv3)
        batch_dict['encoded_spconv_tensor'] = self.conv_out(x_conv4)
        batch_dict['encoded_spconv_tensor_stride'] = 8
        batch_dict['multi_scale_3d_features'] = {'x_conv1': x_conv1, 'x_conv2': x_conv2, 'x_conv3': x_conv3,
                                                 'x_conv4': x_conv4}
        batch_dict['multi_scale_3d_strides'] = {'x_conv1': 1, 'x_conv2': 2, 'x_conv3': 4, 'x_conv4': 8}
        return batch_dict


def spconv_available() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
        return True
    except ImportError:
        return False


def patch_spconv_cpu_backward() -> None:
    """Let spconv 2.3.8 back-propagate on a CPU-only torch.

    Its backward asks `torch.cuda.current_stream()` for a stream even for CPU tensors, which raises
    "Torch not compiled with CUDA enabled"; the CPU kernels ignore the stream, so 0 (the null stream) is
    handed over instead. Only the reference in these scripts is patched, never the package.
    """
    import spconv.pytorch.ops as spconv_ops
    if not torch.cuda.is_available():
        spconv_ops.get_current_stream = lambda: 0


# ----------------------------------------------------------------------------------------------- timing
def frame_batch(cfg, points: np.ndarray, boxes: np.ndarray, mode: str, device: torch.device) -> dict:
    """One-frame batch_dict as the dataloader + load_data_to_gpu give it (float tensors on device)."""
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    proc = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == 'transform_points_to_voxels'][0]
    voxels, coords, counts = voxelize(points, pcr, np.asarray(proc.VOXEL_SIZE, dtype=np.float32),
                                      proc.MAX_POINTS_PER_VOXEL, proc.MAX_NUMBER_OF_VOXELS[mode])
    gt_boxes = np.concatenate([boxes, np.ones((len(boxes), 1), np.float32)], axis=1)[None]  # (1, M, 8) class Car
    arrays = {'voxels': voxels, 'voxel_coords': np.pad(coords, ((0, 0), (1, 0))), 'voxel_num_points': counts,
              'points': np.pad(points, ((0, 0), (1, 0))), 'gt_boxes': gt_boxes}
    batch = {k: torch.from_numpy(np.ascontiguousarray(v)).float().to(device) for k, v in arrays.items()}
    batch.update(batch_size=1, frame_id=np.array(['000000']))
    return batch


def _sync(device: torch.device) -> None:
    if device.type == 'cuda':
        torch.cuda.synchronize()


def time_pair(fns: List[Optional[Callable[[], None]]], repeats: int, device: torch.device,
              cpu_times: Optional[List[Optional[float]]] = None) -> List[Optional[float]]:
    """Median wall ms of each callable (None stays None), warmed up once, run interleaved; the median process
    CPU ms (summed over threads) go to `cpu_times` when given."""
    samples: List[List[float]] = [[] for _ in fns]
    cpu_samples: List[List[float]] = [[] for _ in fns]
    for fn in fns:
        if fn is not None:
            fn()
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            if fn is None:
                continue
            _sync(device)
            start, cpu_start = time.perf_counter(), time.process_time()
            fn()
            _sync(device)
            samples[i].append((time.perf_counter() - start) * 1e3)
            cpu_samples[i].append((time.process_time() - cpu_start) * 1e3)
    if cpu_times is not None:
        cpu_times[:] = [statistics.median(s) if s else None for s in cpu_samples]
    medians = [statistics.median(s) if s else None for s in samples]
    print("  measured: " + ", ".join('-' if m is None else f"{m:.0f} ms" for m in medians), flush=True)
    return medians


def amp_wrapped(fn: Optional[Callable[[], None]], autocast: Callable[[], object]) -> Optional[Callable[[], None]]:
    """`fn` run inside the context `autocast()` returns (None stays None)."""
    if fn is None:
        return None

    def run() -> None:
        with autocast():
            fn()
    return run


def _clone(batch: dict) -> dict:
    return {k: (v.clone() if torch.is_tensor(v) else copy.deepcopy(v)) for k, v in batch.items()}


def backbone_fns(chain: dict, backbone: nn.Module, batch: dict, train: bool) -> Callable[[], None]:
    """Forward (no grad, eval) or forward + backward (train) of vfe -> backbone -> dense BEV map."""
    probe = None

    def run() -> None:
        nonlocal probe
        b = chain['map_to_bev'](backbone(chain['vfe'](_clone(batch))))
        if train:
            if probe is None:
                probe = torch.randn_like(b['spatial_features'])
            (b['spatial_features'] * probe).sum().backward()

    if train:
        backbone.train()
        return run
    backbone.eval()

    def run_eval() -> None:
        with torch.no_grad():
            run()
    return run_eval


def amp_policy(device: torch.device, mode: str):
    """The `--use_amp` policy for the low-precision column: None when `mode` is off or the device lacks it."""
    from pcdet_trail.engine.amp import AmpContext

    if mode == 'off':
        return None
    ctx = AmpContext(device, True, force_bf16=(mode == 'force'))
    return ctx if ctx.enabled else None


def detector_fns(model: nn.Module, batch: dict, train: bool) -> Callable[[], None]:
    def run() -> None:
        if train:
            model.train()
            ret_dict, _, _ = model(_clone(batch))
            ret_dict['loss'].mean().backward()
        else:
            model.eval()
            with torch.no_grad():
                model(_clone(batch))
    return run


def with_reference_backbone(model: nn.Module, reference: nn.Module) -> nn.Module:
    """A copy of the detector whose backbone_3d is the spconv reference."""
    ref_model = copy.deepcopy(model)
    index = ref_model.module_list.index(ref_model.backbone_3d)
    ref_model.backbone_3d = reference
    ref_model.module_list[index] = reference
    return ref_model


def build_second(cfg, device: torch.device):
    """The full SECONDNet through build_network, or None when the detector is not registered yet."""
    from pcdet_trail.models import build_network
    from pcdet_trail.models.detectors import __all__ as detectors
    if cfg.MODEL.NAME not in detectors:
        return None
    proc = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == 'transform_points_to_voxels'][0]
    dataset = SimpleNamespace(
        class_names=cfg.CLASS_NAMES, grid_size=grid_size_of(cfg), voxel_size=list(proc.VOXEL_SIZE),
        point_cloud_range=np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32),
        depth_downsample_factor=None,
        point_feature_encoder=SimpleNamespace(
            num_point_features=len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)))
    return build_network(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset).to(device)


def check_equal(chain: dict, ours: nn.Module, reference: nn.Module, batch: dict) -> float:
    """Max |ours - reference| of the dense BEV map at 1 thread, eval mode."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    ours.eval()
    reference.eval()
    with torch.no_grad():
        a = chain['map_to_bev'](ours(chain['vfe'](_clone(batch))))['spatial_features']
        b = chain['map_to_bev'](reference(chain['vfe'](_clone(batch))))['spatial_features']
    torch.set_num_threads(threads)
    return (a - b).abs().max().item()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--cfg_file', default=str(REPO_ROOT / 'cfgs/kitti_models/second.yaml'))
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--repeats', type=int, default=7)
    parser.add_argument('--points', type=int, default=20000, help='points in the synthetic frame')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--device', default='cpu', choices=['cpu', 'cuda'])
    parser.add_argument('--no-reference', action='store_true', help='time ours only')
    parser.add_argument('--no-detector', action='store_true', help='time the 3D backbone only')
    parser.add_argument('--bf16', default='auto', choices=['auto', 'force', 'off'],
                        help="low-precision column: auto (CPUs with AMX / AVX512-BF16, CUDA fp16), force "
                             "(emulated bf16 on any CPU), off")
    parser.add_argument('--no-fuse-row', action='store_true', help='skip the Conv+BN-folded eval row')
    args = parser.parse_args()

    from easydict import EasyDict
    from pcdet_trail.config import cfg_from_yaml_file
    from pcdet_trail.models.backbones_2d.map_to_bev import HeightCompression
    from pcdet_trail.models.backbones_3d import VoxelBackBone8x
    from pcdet_trail.models.backbones_3d.vfe import MeanVFE

    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    cfg = cfg_from_yaml_file(args.cfg_file, EasyDict())
    grid = grid_size_of(cfg)
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    points, boxes = kitti_like_points(args.points, pcr, num_features, seed=args.seed)
    batches = {mode: frame_batch(cfg, points, boxes, mode, device) for mode in ('test', 'train')}

    chain = {'vfe': MeanVFE(cfg.MODEL.VFE, num_features), 'map_to_bev': HeightCompression(cfg.MODEL.MAP_TO_BEV)}
    ours = VoxelBackBone8x(cfg.MODEL.BACKBONE_3D, num_features, grid).to(device)
    use_ref = not args.no_reference and device.type == 'cpu' and spconv_available()
    reference = None
    if use_ref:
        patch_spconv_cpu_backward()
        reference = ReferenceVoxelBackBone8x(num_features, grid)
        reference.load_state_dict(ours.state_dict(), strict=True)
        diff = check_equal(chain, ours, reference, batches['test'])
        print(f"check at 1 thread: max |ours - spconv| of spatial_features = {diff:.2e}")

    torch.set_num_threads(args.threads)
    print(f"frame: {len(points)} points, {len(batches['test']['voxels'])} voxels (test cap), "
          f"{len(batches['train']['voxels'])} voxels (train cap); grid {grid.tolist()}; device {device}; "
          f"{args.threads} threads; torch {torch.__version__}; median of {args.repeats}; "
          f"load average before timing {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    amp = amp_policy(device, args.bf16)
    if amp is not None:
        print(amp.policy.reason)
    low_name = 'n/a' if amp is None else ('fp16' if amp.dtype == torch.float16 else
                                          'bf16 emulated' if amp.policy.emulated else 'bf16')
    whole_autocast = (lambda: torch.autocast(device.type, dtype=amp.dtype)) if amp is not None else None
    rows = []
    for label, mode, train in (('backbone_3d forward', 'test', False), ('backbone_3d forward+backward', 'train', True)):
        fns = [backbone_fns(chain, ours, batches[mode], train),
               amp_wrapped(backbone_fns(chain, ours, batches[mode], train), whole_autocast) if amp else None,
               backbone_fns(chain, reference, batches[mode], train) if use_ref else None]
        cpu: List[Optional[float]] = []
        rows.append((label, time_pair(fns, args.repeats, device, cpu), cpu))

    model = None if args.no_detector else build_second(cfg, device)
    if model is not None:
        model.backbone_3d.load_state_dict(ours.state_dict())
        ref_model = with_reference_backbone(model, reference) if use_ref else None
        fused = None if args.no_fuse_row else copy.deepcopy(model).eval().fuse_for_inference()  # before any forward
        region_autocast = (lambda: amp.autocast(model)) if amp is not None else None
        for label, mode, train in (('SECOND forward (eval, incl. NMS)', 'test', False),
                                   ('SECOND forward+backward (train)', 'train', True)):
            fns = [detector_fns(model, batches[mode], train),
                   amp_wrapped(detector_fns(model, batches[mode], train), region_autocast) if amp else None,
                   detector_fns(ref_model, batches[mode], train) if use_ref else None]
            cpu = []
            rows.append((label, time_pair(fns, args.repeats, device, cpu), cpu))
        if fused is not None:  # Conv+BN folded (scripts/demo.py's default, test.py --fuse); eval only
            fused_autocast = (lambda: amp.autocast(fused)) if amp is not None else None
            fns = [detector_fns(fused, batches['test'], False),
                   amp_wrapped(detector_fns(fused, batches['test'], False), fused_autocast) if amp else None,
                   detector_fns(ref_model, batches['test'], False) if use_ref else None]
            cpu = []
            rows.append(('SECOND forward (eval, Conv+BN fused)', time_pair(fns, args.repeats, device, cpu), cpu))
    elif not args.no_detector:
        print("SECONDNet is not registered: detector rows skipped")
    print_table(rows, low_name)
    return 0


def _cell(ms: Optional[float], cpu_ms: Optional[float]) -> str:
    return 'n/a' if ms is None else f"{ms:.1f} ({cpu_ms:.0f})"


def _ratio(a: Optional[float], b: Optional[float]) -> str:
    return '' if a is None or b is None else f"{a / b:.2f}"


def print_table(rows: list, low_name: str) -> None:
    """Markdown table: fp32 | low precision | reference, wall ms (process CPU ms), and the ratios."""
    head = ['case', 'fp32 ms', f'{low_name} ms' if low_name != 'n/a' else 'bf16 ms', 'OpenPCDet+spconv fp32 ms',
            'fp32 / ref', 'low / ref', 'low / fp32']
    print('\n| ' + ' | '.join(head) + ' |')
    print('|---|' + '---:|' * (len(head) - 1))
    for label, (t32, tlow, tref), cpu in rows:
        c32, clow, cref = (cpu + [None] * 3)[:3]
        cells = [label, _cell(t32, c32), _cell(tlow, clow), _cell(tref, cref),
                 _ratio(t32, tref), _ratio(tlow, tref), _ratio(tlow, t32)]
        print('| ' + ' | '.join(cells) + ' |')
    print("wall-clock medians in ms (process CPU ms over all threads in brackets); ratio < 1: faster. "
          f"Low-precision column: {low_name}.")


if __name__ == '__main__':
    sys.exit(main())
