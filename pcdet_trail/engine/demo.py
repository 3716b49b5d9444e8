"""The flow of scripts/demo.py (OpenPCDet's tools/demo.py): run a trained detector on `.bin` / `.npy` point
clouds and save a bird's-eye-view PNG per frame (OpenPCDet opens an open3d/mayavi window instead)."""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from pcdet_trail.datasets.dataset import DatasetTemplate
from pcdet_trail.engine.experiment import require_file, select_device
from pcdet_trail.engine.visualization import save_bev_png
from pcdet_trail.utils.common_utils import create_logger

POINT_EXTENSIONS = (".bin", ".npy")


class DemoDataset(DatasetTemplate):
    """Point files of a folder (or one file) through the test-mode data pipeline of the cfg."""

    def __init__(self, dataset_cfg: Any, class_names: List[str], training: bool = False,
                 root_path: Optional[Path] = None, logger: Optional[logging.Logger] = None, ext: str = ".bin"):
        super().__init__(dataset_cfg=dataset_cfg, class_names=class_names, training=training,
                         root_path=root_path, logger=logger)
        if ext not in POINT_EXTENSIONS:
            raise ValueError(f"--ext {ext}: expected one of {', '.join(POINT_EXTENSIONS)}")
        self.ext = ext
        root = Path(root_path)
        if root.is_dir():
            self.sample_file_list = sorted(root.glob(f"*{ext}"))
        elif root.is_file():
            self.sample_file_list = [root]
        else:
            raise FileNotFoundError(f"--data_path {root}: no such file or folder")
        if not self.sample_file_list:
            raise FileNotFoundError(f"--data_path {root}: no *{ext} file in it")

    def __len__(self) -> int:
        return len(self.sample_file_list)

    def load_points(self, index: int) -> np.ndarray:
        path = self.sample_file_list[index]
        num_features = self.point_feature_encoder.num_point_features if self.ext == ".npy" else 4
        if self.ext == ".bin":
            raw = np.fromfile(path, dtype=np.float32)
            if raw.size % 4 != 0:
                raise ValueError(f"{path}: {raw.size} float32 values is not a multiple of 4 (x, y, z, intensity)")
            return raw.reshape(-1, 4)
        points = np.load(path).astype(np.float32)
        if points.ndim != 2 or points.shape[1] < min(num_features, 4):
            raise ValueError(f"{path}: expected an (N, >=4) array of points, got shape {points.shape}")
        return points

    def __getitem__(self, index: int) -> Optional[dict]:
        input_dict = {"points": self.load_points(index), "frame_id": self.sample_file_list[index].stem}
        return self.prepare_data(data_dict=input_dict)


def _predict(model: torch.nn.Module, dataset: DemoDataset, device: torch.device) -> List[Dict[str, np.ndarray]]:
    from pcdet_trail.models import load_data_to_device

    outputs = []
    for index in range(len(dataset)):
        sample = dataset[index]
        if sample is None:
            outputs.append({"frame_id": dataset.sample_file_list[index].stem, "skipped": True})
            continue
        batch = dataset.collate_batch([sample])
        load_data_to_device(batch, device)
        with torch.no_grad():
            pred_dicts, _ = model.forward(batch)
        pred = {k: v.detach().cpu().numpy() for k, v in pred_dicts[0].items() if isinstance(v, torch.Tensor)}
        pred.update(frame_id=str(batch["frame_id"][0]), points=batch["points"][:, 1:].cpu().numpy())
        outputs.append(pred)
    return outputs


def main(args: argparse.Namespace, cfg: Any) -> List[Path]:
    """Detect in every file of `--data_path`; returns the PNG paths written to `--out_dir`."""
    logger = create_logger()
    logger.info("-----------------Quick Demo of pcdet-trail-------------------------")
    if args.ckpt is None:
        raise ValueError("demo.py needs --ckpt FILE (a trained checkpoint)")
    require_file(args.ckpt, "--ckpt")
    device = select_device(args.device, 0)
    dataset = DemoDataset(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, training=False,
                          root_path=Path(args.data_path), ext=args.ext, logger=logger)
    logger.info(f"Total number of samples: \t{len(dataset)}")
    from pcdet_trail.engine.checkpoint_check import check_checkpoint_matches
    from pcdet_trail.models import build_network

    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    check_checkpoint_matches(model, args.ckpt, what="--ckpt", allow_numpy_scalars=args.allow_numpy_scalars)
    model.load_params_from_file(filename=args.ckpt, logger=logger, to_cpu=True,
                                **({"allow_numpy_scalars": True} if args.allow_numpy_scalars else {}))
    model.to(device).eval()
    paths = []
    for pred in _predict(model, dataset, device):
        if pred.get("skipped"):
            logger.warning(f"frame {pred['frame_id']}: no usable point inside POINT_CLOUD_RANGE; skipped")
            continue
        keep = pred["pred_scores"] >= args.score_thresh
        logger.info(f"frame {pred['frame_id']}: {int(keep.sum())} boxes with score >= {args.score_thresh} "
                    f"({len(keep)} predicted)")
        paths.append(save_bev_png(Path(args.out_dir) / f"demo_{pred['frame_id']}.png", points=pred["points"],
                                  pred_boxes=pred["pred_boxes"][keep], pred_labels=pred["pred_labels"][keep],
                                  class_names=cfg.CLASS_NAMES, pc_range=dataset.point_cloud_range,
                                  title=f"{pred['frame_id']}: {int(keep.sum())} detections"))
    logger.info(f"Demo done; bird's-eye views in {Path(args.out_dir).resolve()}")
    return paths
