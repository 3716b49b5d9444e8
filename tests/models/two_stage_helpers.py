"""Shared pieces of test_voxel_rcnn.py and test_centerpoint_two_stage.py: the stored OpenPCDet key lists, a
dataset stub, small synthetic batches (box surfaces + ground, voxelized when the cfg does it in the data
processor), the OpenPCDet cfg fingerprints and the scripts' end-to-end run on simulated frames."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models import build_network
from pcdet_trail.ops.voxel import PointToVoxel

REPO = Path(__file__).resolve().parents[2]
REFERENCE_KEYS = REPO / "tests" / "data" / "reference" / "openpcdet_state_dict_keys_two_stage.txt"
# sha256 of OpenPCDet 0.6.0 @8cacccec's tools/cfgs files, which cfgs/ ships unchanged
OPENPCDET_CFG_SHA256 = {
    "kitti_models/voxel_rcnn_car.yaml": "44e9129a20eba72b83a98a3b5108aa01dc159f8d70c2cc3d63ba9ce3963ae37a",
    "waymo_models/pv_rcnn_with_centerhead_rpn.yaml": "35f48e08f18049406947d8226aa32b3fb44b4c3d5f0b127b1e79d6137f06a032",
    "waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml":
        "0b7077bcdeb9248b8571a489bc559df6f6967313659bdd993ceb1138c605f381",
}


def reference_rows(cfg_name: str) -> List[Tuple[str, str, str]]:
    """(key, shape, dtype) rows of one model of the stored OpenPCDet dump."""
    rows, current = [], None
    for line in REFERENCE_KEYS.read_text().splitlines():
        if line.startswith("====="):
            current = line.split()[1]
        elif current == cfg_name and line.strip() and not line.startswith(("#", "module_list")):
            key, rest = line.split(" ", 1)
            shape, dtype = rest.rsplit(" ", 1)
            rows.append((key, shape, dtype))
    return rows


def reference_header(cfg_name: str) -> Dict[str, str]:
    """nkeys, nparams and module_list of one model of the stored dump."""
    lines = REFERENCE_KEYS.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith(f"===== {cfg_name} "))
    words = lines[k].split()
    return {"nkeys": int(words[words.index("nkeys") + 1]), "nparams": int(words[words.index("nparams") + 1]),
            "module_list": lines[k + 1].split(": ", 1)[1]}


def state_rows(model: torch.nn.Module) -> List[Tuple[str, str, str]]:
    return [(k, str(tuple(v.shape)), str(v.dtype).replace("torch.", "")) for k, v in model.state_dict().items()]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_cfg(rel: str) -> EasyDict:
    return cfg_from_yaml_file(str(REPO / "cfgs" / rel), EasyDict())


def voxel_processor(cfg: EasyDict) -> EasyDict:
    return [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if "VOXEL_SIZE" in p][0]


def dataset_stub(cfg: EasyDict, pcr: Optional[Sequence[float]] = None) -> SimpleNamespace:
    """What Detector3DTemplate.build_networks reads from a dataset."""
    pcr = np.asarray(pcr if pcr is not None else cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel_size = list(voxel_processor(cfg).VOXEL_SIZE)
    grid = np.round((pcr[3:6] - pcr[0:3]) / np.asarray(voxel_size)).astype(np.int64)
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    return SimpleNamespace(class_names=cfg.CLASS_NAMES, grid_size=grid, point_cloud_range=pcr, voxel_size=voxel_size,
                           depth_downsample_factor=None, point_feature_encoder=SimpleNamespace(
                               num_point_features=num_features))


def build(cfg: EasyDict, pcr: Optional[Sequence[float]] = None, seed: int = 0):
    torch.manual_seed(seed)
    return build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset_stub(cfg, pcr))


def _surface_points(box: np.ndarray, n: int, gen: np.random.Generator) -> np.ndarray:
    u = gen.uniform(-0.5, 0.5, size=(n, 3))
    face = gen.integers(0, 5, size=n)
    u[face == 0, 0], u[face == 1, 0], u[face == 2, 1], u[face == 3, 1], u[face == 4, 2] = 0.5, -0.5, 0.5, -0.5, 0.5
    local = u * box[3:6]
    c, s = np.cos(box[6]), np.sin(box[6])
    return np.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]], 1) + box[:3]


def synthetic_batch(cfg: EasyDict, pcr: Sequence[float], boxes: Sequence[Sequence[Sequence[float]]],
                    seed: int = 0, mode: str = "train", ground_points: int = 1500) -> dict:
    """Collated batch of box-surface and ground points inside pcr: points [b, x, y, z, extras], gt_boxes
    (B, M, 8) (all-zero rows are padding), and voxels / voxel_coords / voxel_num_points when the cfg's data
    processor voxelizes (`transform_points_to_voxels`)."""
    gen = np.random.default_rng(seed)
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    proc = voxel_processor(cfg)
    hard = proc.NAME == "transform_points_to_voxels"
    lo, hi = np.asarray(pcr[:3]), np.asarray(pcr[3:])
    out: Dict[str, list] = {"points": [], "voxels": [], "voxel_coords": [], "voxel_num_points": []}
    for b, frame_boxes in enumerate(boxes):
        ground = np.stack([gen.uniform(lo[0], hi[0], ground_points), gen.uniform(lo[1], hi[1], ground_points),
                           np.full(ground_points, -1.7)], axis=1)
        xyz = np.concatenate([ground] + [_surface_points(np.asarray(bx[:7]), 300, gen) for bx in frame_boxes
                                         if bx[3] > 0])
        pts = np.concatenate([xyz, gen.uniform(0, 1, (len(xyz), num_features - 3))], axis=1).astype(np.float32)
        pts = pts[np.all((pts[:, :3] >= lo) & (pts[:, :3] < hi), axis=1)]
        out["points"].append(np.pad(pts, ((0, 0), (1, 0)), constant_values=b))
        if hard:
            generator = PointToVoxel(vsize_xyz=list(proc.VOXEL_SIZE), coors_range_xyz=list(pcr),
                                     num_point_features=num_features, max_num_voxels=proc.MAX_NUMBER_OF_VOXELS[mode],
                                     max_num_points_per_voxel=proc.MAX_POINTS_PER_VOXEL)
            v, c, n = generator(torch.from_numpy(pts))
            out["voxels"].append(v.numpy())
            out["voxel_coords"].append(np.pad(c.numpy(), ((0, 0), (1, 0)), constant_values=b))
            out["voxel_num_points"].append(n.numpy())
    batch = {k: torch.from_numpy(np.concatenate(v)).float() for k, v in out.items() if v}
    batch.update(batch_size=len(boxes), gt_boxes=torch.tensor(boxes, dtype=torch.float32),
                 frame_id=np.array([str(b) for b in range(len(boxes))]))
    return batch


def fresh(batch: dict) -> dict:
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def train_steps(model, batch: dict, steps: int, lr: float = 3e-3) -> List[float]:
    """Adam steps on one batch (grad clip 10); the loss of each step."""
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        optimizer.zero_grad()
        ret, _, _ = model(fresh(batch))
        ret["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
        optimizer.step()
        losses.append(ret["loss"].item())
    return losses


# ------------------------------------------------------------------------------------------- e2e
KITTI_E2E = """_BASE_CONFIG_: {repo}/cfgs/{cfg}
DATA_CONFIG:
    DATA_PATH: {data}
    INFO_PATH: {{'train': [kitti_infos_train.pkl, kitti_infos_val.pkl],
                'test': [kitti_infos_train.pkl, kitti_infos_val.pkl]}}
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['gt_sampling', 'random_world_flip', 'random_world_rotation', 'random_world_scaling']
"""
WAYMO_E2E = """_BASE_CONFIG_: {repo}/cfgs/{cfg}
DATA_CONFIG:
    DATA_PATH: {data}
    DATA_SPLIT: {{'train': train, 'test': train}}
    SAMPLED_INTERVAL: {{'train': 1, 'test': 1}}
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['gt_sampling', 'random_world_flip', 'random_world_rotation', 'random_world_scaling']
"""


def _run(cmd: List[str], cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="2")
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def scripts_end_to_end(tmp_path: Path, cfg_rel: str, fmt: str, extra_cfg: str = "") -> Tuple[dict, str]:
    """Simulate 2 frames in `fmt`, scripts/train.py for 1 epoch, scripts/test.py on the checkpoint:
    (the checkpoint's model_state, the eval log text)."""
    from pcdet_trail.utils.checkpoint import load_checkpoint

    data = tmp_path / fmt
    sim_args = ["--frames", "2", "--seed", "0", "--create_infos", "--azimuth_steps", "1024"]
    if fmt == "waymo":
        sim_args += ["--frames_per_sequence", "1"]
    sim = _run([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", str(data), "--format", fmt]
               + sim_args, cwd=REPO)
    assert sim.returncode == 0, sim.stderr[-2000:]
    cfg_file = tmp_path / "cfgs" / f"{Path(cfg_rel).stem}_e2e.yaml"
    cfg_file.parent.mkdir(parents=True)
    template = KITTI_E2E if fmt == "kitti" else WAYMO_E2E
    cfg_file.write_text(template.format(repo=REPO, cfg=cfg_rel, data=data) + extra_cfg)
    out = tmp_path / "out"
    common = ["--cfg_file", str(cfg_file), "--batch_size", "2", "--workers", "0", "--output_dir", str(out)]
    train = _run([sys.executable, str(REPO / "scripts" / "train.py"), *common, "--epochs", "1"], cwd=tmp_path)
    assert train.returncode == 0, train.stderr[-3000:]
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    state = load_checkpoint(ckpt)["model_state"]
    test = _run([sys.executable, str(REPO / "scripts" / "test.py"), *common, "--ckpt", str(ckpt)], cwd=tmp_path)
    assert test.returncode == 0, test.stderr[-3000:]
    result_dir = out / "eval" / "epoch_1" / ("val" if fmt == "kitti" else "train") / "default"
    assert (result_dir / "result.pkl").is_file(), sorted(str(p) for p in (out / "eval").rglob("*"))
    return state, next(result_dir.glob("log_eval_*.txt")).read_text()
