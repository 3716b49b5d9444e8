"""The flow of scripts/demo.py (OpenPCDet's tools/demo.py): run a trained detector on `.bin` / `.npy` point
clouds and save, per frame, a bird's-eye-view PNG and a self-contained interactive 3D HTML page
(pcdet_trail/engine/viewer3d.py); OpenPCDet opens an open3d/mayavi window instead. Where a point file sits in
a KITTI layout (`<split>/velodyne/<id>.bin` beside `<split>/label_2/<id>.txt` and `<split>/calib/<id>.txt`),
its ground-truth boxes are drawn too."""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch

from pcdet_trail.datasets.dataset import DatasetTemplate, undo_shift_coor
from pcdet_trail.engine.experiment import require_file, select_device
from pcdet_trail.engine.viewer3d import save_viewer_html
from pcdet_trail.engine.visualization import save_bev_png
from pcdet_trail.utils.checkpoint import check_checkpoint_matches
from pcdet_trail.utils.common_utils import create_logger
from pcdet_trail.utils.errors import DatasetError, MissingFileError, UsageError

POINT_EXTENSIONS = (".bin", ".npy")


class DemoDataset(DatasetTemplate):
    """Point files of a folder (or one file) through the test-mode data pipeline of the cfg."""

    def __init__(self, dataset_cfg: Any, class_names: List[str], training: bool = False,
                 root_path: Optional[Path] = None, logger: Optional[logging.Logger] = None, ext: str = ".bin"):
        super().__init__(dataset_cfg=dataset_cfg, class_names=class_names, training=training,
                         root_path=root_path, logger=logger)
        if ext not in POINT_EXTENSIONS:
            raise UsageError(f"--ext {ext}: expected one of {', '.join(POINT_EXTENSIONS)}")
        self.ext = ext
        root = Path(root_path)
        if root.is_dir():
            self.sample_file_list = sorted(root.glob(f"*{ext}"))
        elif root.is_file():
            self.sample_file_list = [root]
        else:
            raise MissingFileError(f"--data_path {root}: no such file or folder")
        if not self.sample_file_list:
            raise MissingFileError(f"--data_path {root}: no *{ext} file in it")

    def __len__(self) -> int:
        return len(self.sample_file_list)

    def load_points(self, index: int) -> np.ndarray:
        path = self.sample_file_list[index]
        num_features = self.point_feature_encoder.num_point_features if self.ext == ".npy" else 4
        if self.ext == ".bin":
            raw = np.fromfile(path, dtype=np.float32)
            if raw.size % 4 != 0:
                raise DatasetError(f"{path}: {raw.size} float32 values is not a multiple of 4 (x, y, z, intensity)")
            return raw.reshape(-1, 4)
        points = np.load(path).astype(np.float32)
        if points.ndim != 2 or points.shape[1] < min(num_features, 4):
            raise DatasetError(f"{path}: expected an (N, >=4) array of points, got shape {points.shape}")
        return points

    def __getitem__(self, index: int) -> Optional[dict]:
        input_dict = {"points": self.load_points(index), "frame_id": self.sample_file_list[index].stem}
        return self.prepare_data(data_dict=input_dict)


def load_kitti_gt(point_file: Path, class_names: List[str]) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """((M, 7) LiDAR boxes, (M,) 1-based labels, 0 for classes outside `class_names`) of a KITTI point file
    `<split>/velodyne/<id>.bin` from `<split>/label_2/<id>.txt` and `<split>/calib/<id>.txt`; None when either
    is missing (DontCare rows dropped)."""
    from pcdet_trail.utils import box_utils, calibration_kitti, object3d_kitti

    split = Path(point_file).resolve().parent.parent
    label_file, calib_file = (split / "label_2" / f"{Path(point_file).stem}.txt",
                              split / "calib" / f"{Path(point_file).stem}.txt")
    if not (label_file.is_file() and calib_file.is_file()):
        return None
    objects = [o for o in object3d_kitti.get_objects_from_label(label_file) if o.cls_type != "DontCare"]
    if not objects:
        return np.zeros((0, 7), dtype=np.float32), np.zeros(0, dtype=np.int64)
    boxes_camera = np.array([[*o.loc, o.l, o.h, o.w, o.ry] for o in objects], dtype=np.float32)  # (M, 7)
    boxes = box_utils.boxes3d_kitti_camera_to_lidar(boxes_camera, calibration_kitti.Calibration(calib_file))
    labels = np.array([class_names.index(o.cls_type) + 1 if o.cls_type in class_names else 0 for o in objects])
    return np.asarray(boxes, dtype=np.float32).reshape(-1, 7), labels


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
        shift = getattr(dataset, "shift_coor", None)  # DATA_CONFIG.SHIFT_COOR: shown in the file's own frame
        pred_dicts = undo_shift_coor(pred_dicts, shift)
        pred = {k: v.detach().cpu().numpy() for k, v in pred_dicts[0].items() if isinstance(v, torch.Tensor)}
        points = batch["points"][:, 1:].cpu().numpy()
        if shift is not None:
            points[:, 0:3] -= shift
        pred.update(frame_id=str(batch["frame_id"][0]), points=points)
        outputs.append(pred)
    return outputs


def main(args: argparse.Namespace, cfg: Any) -> List[Path]:
    """Detect in every file of `--data_path`; returns the PNG paths written to `--out_dir`."""
    logger = create_logger()
    logger.info("-----------------Quick Demo of pcdet-trail-------------------------")
    if args.ckpt is None:
        raise UsageError("demo.py needs --ckpt FILE (a trained checkpoint)")
    require_file(args.ckpt, "--ckpt")
    device = select_device(args.device, 0)
    dataset = DemoDataset(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, training=False,
                          root_path=Path(args.data_path), ext=args.ext, logger=logger)
    logger.info(f"Total number of samples: \t{len(dataset)}")
    from pcdet_trail.models import build_network

    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    check_checkpoint_matches(model, args.ckpt, what="--ckpt", allow_numpy_scalars=args.allow_numpy_scalars)
    model.load_params_from_file(filename=args.ckpt, logger=logger, to_cpu=True,
                                **({"allow_numpy_scalars": True} if args.allow_numpy_scalars else {}))
    model.to(device).eval()
    if getattr(args, "fuse", True):  # --no_fuse keeps Conv + BN unfolded
        model.fuse_for_inference()
    paths = []
    files = {f.stem: f for f in dataset.sample_file_list}
    for pred in _predict(model, dataset, device):
        if pred.get("skipped"):
            logger.warning(f"frame {pred['frame_id']}: no usable point inside POINT_CLOUD_RANGE; skipped")
            continue
        paths.extend(_save_frame(args, cfg, dataset, pred, load_kitti_gt(files[pred["frame_id"]], cfg.CLASS_NAMES),
                                 logger))
    logger.info(f"Demo done; bird's-eye views (PNG) and 3D views (HTML) in {Path(args.out_dir).resolve()}")
    return paths


def _save_frame(args: argparse.Namespace, cfg: Any, dataset: DemoDataset, pred: Dict[str, np.ndarray],
                gt: Optional[Tuple[np.ndarray, np.ndarray]], logger: logging.Logger) -> List[Path]:
    """`demo_<id>.png` (bird's-eye view) and `demo_<id>.html` (3D page) of one frame; returns both paths."""
    keep = pred["pred_scores"] >= args.score_thresh
    gt_text = "" if gt is None else f", {len(gt[0])} ground-truth boxes"
    logger.info(f"frame {pred['frame_id']}: {int(keep.sum())} boxes with score >= {args.score_thresh} "
                f"({len(keep)} predicted){gt_text}")
    title = f"{pred['frame_id']}: {int(keep.sum())} detections (score >= {args.score_thresh:g}){gt_text}"
    out = Path(args.out_dir)
    png = save_bev_png(out / f"demo_{pred['frame_id']}.png", points=pred["points"],
                       gt_boxes=None if gt is None else gt[0], pred_boxes=pred["pred_boxes"][keep],
                       pred_labels=pred["pred_labels"][keep], class_names=cfg.CLASS_NAMES,
                       pc_range=dataset.point_cloud_range, title=title)
    page = save_viewer_html(out / f"demo_{pred['frame_id']}.html", points=pred["points"],
                            gt_boxes=None if gt is None else gt[0], gt_labels=None if gt is None else gt[1],
                            pred_boxes=pred["pred_boxes"][keep], pred_labels=pred["pred_labels"][keep],
                            pred_scores=pred["pred_scores"][keep], class_names=cfg.CLASS_NAMES, title=title,
                            score_thresh=args.score_thresh)
    return [png, page]
