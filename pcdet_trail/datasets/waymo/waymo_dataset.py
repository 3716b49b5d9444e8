"""Waymo Open Dataset from OpenPCDet's processed layout (`pcdet/datasets/waymo/waymo_dataset.py`; see waymo_utils
for the layout).

Create the combined infos and the GT database (from real data or the simulator's output)::

    python -m pcdet_trail.datasets.waymo.waymo_dataset create_waymo_infos cfgs/dataset_configs/waymo_dataset.yaml \
        [--data_path DIR] [--processed_data_tag waymo_processed_data_v0_5_0] [--workers N] [--update_info_only]

(OpenPCDet's `--func create_waymo_infos --cfg_file ...` spelling also works.) Segments of ImageSets/{train,val}.txt
found as `raw_data/<segment>.tfrecord` without a finished `<tag>/<segment>/<segment>.pkl` are converted first
(`raw/convert.py`, needs `protobuf`; `--workers` segments at a time). Writes `<tag>_infos_{train,val}.pkl`,
`<tag>_gt_database_train_sampled_1/`, `<tag>_waymo_dbinfos_train_sampled_1.pkl` and
`<tag>_gt_database_train_sampled_1_global.npy`. See `label_ratio.py` for LABEL_RATIO / UNLABELED.
"""
from __future__ import annotations

import argparse
import copy
import io
import os
from pathlib import Path
from typing import List, Optional, Union

import numpy as np
import torch

from pcdet_trail.utils.errors import ConfigError, DatasetError, PcdetTrailError
from pcdet_trail.utils.pickle_io import load_pickle
from ...ops.roiaware_pool3d import roiaware_pool3d_utils
from ...utils import box_utils, common_utils
from ..dataset import DatasetTemplate, load_dataset_cfg, resolve_data_path
from ..gt_database import GtDatabaseWriter
from ..kitti import kitti_utils
from ..kitti.kitti_object_eval_python import eval as kitti_eval
from . import waymo_utils
from .waymo_eval import OpenPCDetWaymoDetectionMetricsEstimator

MAP_NAME_TO_KITTI = {"Vehicle": "Car", "Pedestrian": "Pedestrian", "Cyclist": "Cyclist", "Sign": "Sign",
                     "Car": "Car"}


class WaymoDataset(DatasetTemplate):
    def __init__(self, dataset_cfg, class_names: List[str], training: bool = True,
                 root_path: Optional[Union[str, Path]] = None, logger=None):
        super().__init__(dataset_cfg=dataset_cfg, class_names=class_names, training=training,
                         root_path=root_path, logger=logger)
        self.check_class_names(waymo_utils.WAYMO_CLASSES)
        self.data_path = self.root_path / self.dataset_cfg.PROCESSED_DATA_TAG
        self._set_split_list(self.dataset_cfg.DATA_SPLIT[self.mode])
        self.infos = []
        self.include_waymo_data(self.mode)

    def _set_split_list(self, split: str) -> None:
        self.split = split
        self.sample_sequence_list = waymo_utils.read_split_file(self.root_path / "ImageSets" / (split + ".txt"))

    def set_split(self, split: str) -> None:
        super().__init__(dataset_cfg=self.dataset_cfg, class_names=self.class_names, training=self.training,
                         root_path=self.root_path, logger=self.logger)
        self._set_split_list(split)
        self.infos = []
        self.include_waymo_data(self.mode)

    def include_waymo_data(self, mode: str) -> None:
        self.logger.info("Loading Waymo dataset")
        waymo_infos, num_skipped = [], 0
        for sequence_name in self.sample_sequence_list:
            info_path = waymo_utils.sequence_info_path(self.data_path, sequence_name)
            if not info_path.exists():
                num_skipped += 1
                continue
            waymo_infos.extend(load_pickle(info_path, list))
        if num_skipped:
            self.logger.warning("Waymo: %d sequences of ImageSets/%s.txt have no %s/<sequence>/<sequence>.pkl; skipped"
                                % (num_skipped, self.split, self.data_path))
        self.logger.info("Total samples for Waymo dataset: %d" % len(waymo_infos))
        interval = self.dataset_cfg.SAMPLED_INTERVAL[mode]
        if interval > 1:
            waymo_infos = waymo_infos[::interval]
            self.logger.info("Total sampled samples for Waymo dataset: %d" % len(waymo_infos))
        if self.unlabeled:
            waymo_infos = [{k: v for k, v in info.items() if k != "annos"} for info in waymo_infos]
        else:
            waymo_infos = self.select_labelled_infos(
                waymo_infos, lambda info: (info["point_cloud"]["lidar_sequence"], int(info["point_cloud"]["sample_idx"])))
        self.infos.extend(waymo_infos)

    def get_lidar(self, sequence_name: str, sample_idx: int) -> np.ndarray:
        """(N, 5) x, y, z, tanh(intensity), elongation; NLZ points dropped unless DISABLE_NLZ_FLAG_ON_POINTS."""
        point_features = waymo_utils.read_points_npy(self.data_path / sequence_name / ("%04d.npy" % sample_idx))
        points_all, nlz_flag = point_features[:, 0:5], point_features[:, 5]
        if not self.dataset_cfg.get("DISABLE_NLZ_FLAG_ON_POINTS", False):
            points_all = points_all[nlz_flag == -1]
        for dim_idx in self.dataset_cfg.get("POINTS_TANH_DIM", None) or [3]:
            points_all[:, dim_idx] = np.tanh(points_all[:, dim_idx])
        return points_all

    def __len__(self) -> int:
        if self._merge_all_iters_to_one_epoch:
            return len(self.infos) * self.total_epochs
        return len(self.infos)

    def __getitem__(self, index: int) -> Optional[dict]:
        if self._merge_all_iters_to_one_epoch:
            index = index % len(self.infos)
        info = copy.deepcopy(self.infos[index])
        pc_info = info["point_cloud"]
        sequence_name, sample_idx = pc_info["lidar_sequence"], pc_info["sample_idx"]
        input_dict = {"sample_idx": sample_idx, "frame_id": info["frame_id"],
                      "points": self.get_lidar(sequence_name, sample_idx)}
        if "annos" in info and not self.unlabeled:
            input_dict.update(self._load_annos(info["annos"]))
        data_dict = self.prepare_data(data_dict=input_dict)
        if data_dict is not None:
            data_dict["metadata"] = info.get("metadata", info["frame_id"])
            data_dict.pop("num_points_in_gt", None)
        return data_dict

    def _load_annos(self, annos: dict) -> dict:
        annos = common_utils.drop_info_with_name(annos, name="unknown")
        gt_boxes_lidar = annos["gt_boxes_lidar"]
        if self.dataset_cfg.get("INFO_WITH_FAKELIDAR", False):
            gt_boxes_lidar = box_utils.boxes3d_kitti_fakelidar_to_lidar(gt_boxes_lidar)
        if self.dataset_cfg.get("TRAIN_WITH_SPEED", False):
            if gt_boxes_lidar.shape[-1] != 9:
                raise DatasetError(f"TRAIN_WITH_SPEED needs (N, 9) gt_boxes_lidar, got {gt_boxes_lidar.shape}")
        else:
            gt_boxes_lidar = gt_boxes_lidar[:, 0:7]
        names, num_points = annos["name"], annos.get("num_points_in_gt", None)
        if self.training and self.dataset_cfg.get("FILTER_EMPTY_BOXES_FOR_TRAIN", False):
            mask = annos["num_points_in_gt"] > 0
            names, gt_boxes_lidar, num_points = names[mask], gt_boxes_lidar[mask], num_points[mask]
        return {"gt_names": names, "gt_boxes": gt_boxes_lidar.astype(np.float32), "num_points_in_gt": num_points}

    # ------------------------------------------------------------------ evaluation
    def _aligned_det_annos(self, det_annos: List[dict]) -> List[dict]:
        """Det annos in info order; a frame without one gets an empty prediction."""
        by_frame = {str(anno["frame_id"]): anno for anno in det_annos}
        box_dim = 9 if self.dataset_cfg.get("TRAIN_WITH_SPEED", False) else 7
        empty = {"name": np.zeros(0, dtype=str), "score": np.zeros(0), "boxes_lidar": np.zeros((0, box_dim)),
                 "pred_labels": np.zeros(0)}
        missing = [info["frame_id"] for info in self.infos if str(info["frame_id"]) not in by_frame]
        if missing:
            self.logger.warning("Waymo evaluation: %d frames have no predictions (skipped frames?)" % len(missing))
        return [copy.deepcopy(by_frame.get(str(info["frame_id"]), {**empty, "frame_id": info["frame_id"],
                                                                     "metadata": info.get("metadata")}))
                for info in self.infos]

    def evaluation(self, det_annos: List[dict], class_names: List[str], **kwargs):
        """`eval_metric='kitti'` (KITTI evaluator on Car-mapped names) or `'waymo'` (waymo_eval)."""
        if len(self.infos) == 0 or "annos" not in self.infos[0]:
            return "No ground-truth boxes for evaluation", {}
        eval_det_annos = self._aligned_det_annos(det_annos)
        eval_gt_annos = [copy.deepcopy(info["annos"]) for info in self.infos]
        metric = kwargs.get("eval_metric", "waymo")
        if metric == "kitti":
            return self._kitti_eval(eval_det_annos, eval_gt_annos, class_names)
        if metric == "waymo":
            return self._waymo_eval(eval_det_annos, eval_gt_annos, class_names)
        raise ConfigError(f"WaymoDataset.evaluation: eval_metric must be 'kitti' or 'waymo', got '{metric}'")

    def _kitti_eval(self, eval_det_annos, eval_gt_annos, class_names):
        kitti_utils.transform_annotations_to_kitti_format(eval_det_annos, map_name_to_kitti=MAP_NAME_TO_KITTI)
        kitti_utils.transform_annotations_to_kitti_format(
            eval_gt_annos, map_name_to_kitti=MAP_NAME_TO_KITTI,
            info_with_fakelidar=self.dataset_cfg.get("INFO_WITH_FAKELIDAR", False))
        kitti_class_names = [MAP_NAME_TO_KITTI[x] for x in class_names]
        return kitti_eval.get_official_eval_result(gt_annos=eval_gt_annos, dt_annos=eval_det_annos,
                                                   current_classes=kitti_class_names)

    def _waymo_eval(self, eval_det_annos, eval_gt_annos, class_names):
        evaluator = OpenPCDetWaymoDetectionMetricsEstimator()
        ap_dict = evaluator.waymo_evaluation(eval_det_annos, eval_gt_annos, class_name=class_names,
                                             distance_thresh=1000,
                                             fake_gt_infos=self.dataset_cfg.get("INFO_WITH_FAKELIDAR", False))
        if isinstance(ap_dict, tuple):
            ap_dict = ap_dict[0]
        ap_result_str = "\n"
        for key in ap_dict:
            value = ap_dict[key]
            ap_dict[key] = value[0] if isinstance(value, (list, tuple, np.ndarray)) else value
            ap_result_str += "%s: %.4f \n" % (key, ap_dict[key])
        return ap_result_str, ap_dict

    # ------------------------------------------------------------------ GT database
    def create_groundtruth_database(self, info_path: Path, save_path: Path, used_classes: Optional[List[str]] = None,
                                    split: str = "train", sampled_interval: int = 1,
                                    processed_data_tag: Optional[str] = None) -> dict:
        """OpenPCDet's Waymo database: Vehicles from every 4th info, Pedestrians from every 2nd, all Cyclists."""
        tag = processed_data_tag or self.dataset_cfg.PROCESSED_DATA_TAG
        stem = "%s_gt_database_%s_sampled_%d" % (tag, split, sampled_interval)
        database_save_path = save_path / stem
        db_info_save_path = save_path / ("%s_waymo_dbinfos_%s_sampled_%d.pkl" % (tag, split, sampled_interval))
        db_data_save_path = save_path / ("%s_global.npy" % stem)
        writer = GtDatabaseWriter(self.root_path, database_save_path, self.logger)
        infos = load_pickle(info_path, list)
        stacked_gt_points, offset = [], 0
        for k in range(0, len(infos), sampled_interval):
            info = infos[k]
            sequence_name, sample_idx = info["point_cloud"]["lidar_sequence"], info["point_cloud"]["sample_idx"]
            annos = info["annos"]
            keep = np.ones(len(annos["name"]), dtype=bool)
            if k % 4 != 0:
                keep &= annos["name"] != "Vehicle"
            if k % 2 != 0:
                keep &= annos["name"] != "Pedestrian"
            names, difficulty, gt_boxes = annos["name"][keep], annos["difficulty"][keep], annos["gt_boxes_lidar"][keep]
            if gt_boxes.shape[0] == 0:
                continue
            points = self.get_lidar(sequence_name, sample_idx)
            # as OpenPCDet: each point goes to the first box holding it (points_in_boxes_gpu, margin 1e-5)
            box_idxs_of_pts = roiaware_pool3d_utils.points_in_boxes_gpu(
                torch.from_numpy(np.ascontiguousarray(points[:, 0:3], dtype=np.float32))[None],
                torch.from_numpy(np.ascontiguousarray(gt_boxes[:, 0:7], dtype=np.float32))[None])[0].numpy()  # (N,)
            for i in range(gt_boxes.shape[0]):
                if used_classes is not None and names[i] not in used_classes:
                    continue
                path, gt_points = writer.write_object(
                    "%s_%04d_%s_%d.bin" % (sequence_name, sample_idx, names[i], i),
                    points[box_idxs_of_pts == i], gt_boxes[i])
                writer.add({"name": names[i], "path": path, "sequence_name": sequence_name, "sample_idx": sample_idx,
                            "gt_idx": i, "box3d_lidar": gt_boxes[i], "num_points_in_gt": gt_points.shape[0],
                            "difficulty": difficulty[i], "global_data_offset": [offset, offset + gt_points.shape[0]]})
                offset += gt_points.shape[0]
                stacked_gt_points.append(gt_points)
        all_db_infos = writer.save(db_info_save_path)
        stacked = np.concatenate(stacked_gt_points, axis=0) if stacked_gt_points else np.zeros((0, 5), np.float32)
        buffer = io.BytesIO()
        np.save(buffer, stacked)
        common_utils.atomic_write_bytes(db_data_save_path, buffer.getvalue())
        return all_db_infos


def convert_raw_segments(data_path: Path, save_path: Path, raw_data_tag: str = "raw_data", workers: int = 1,
                         update_info_only: bool = False, logger=None, progress: bool = True) -> int:
    """Convert the ImageSets/{train,val}.txt segments under `<data_path>/<raw_data_tag>` that `save_path` (the
    processed folder) lacks; returns how many. Nothing to do without that folder."""
    raw_data_path = data_path / raw_data_tag
    if not raw_data_path.is_dir():
        return 0
    try:
        from .raw import convert
    except ImportError as err:
        raise DatasetError(f"converting {raw_data_path} needs the protobuf package ({err}): pip install protobuf") \
            from None
    names = [name for split in ("train", "val")
             for name in waymo_utils.read_split_file(data_path / "ImageSets" / (split + ".txt"))]
    return convert.convert_raw_data(raw_data_path, save_path, names, workers=workers,
                                    update_info_only=update_info_only, logger=logger, progress=progress)


def create_waymo_infos(dataset_cfg, class_names: List[str], data_path: Path, save_path: Path,
                       processed_data_tag: str = "waymo_processed_data_v0_5_0", logger=None,
                       raw_data_tag: str = "raw_data", workers: int = 1, update_info_only: bool = False,
                       progress: bool = True) -> None:
    """Raw segments converted (when there are any), then the combined `<tag>_infos_{train,val}.pkl` from the
    per-sequence pkls, then the train GT database (not with `update_info_only`, as OpenPCDet)."""
    convert_raw_segments(data_path, save_path / processed_data_tag, raw_data_tag, workers, update_info_only, logger,
                         progress)
    dataset_cfg = copy.deepcopy(dataset_cfg)
    dataset_cfg.PROCESSED_DATA_TAG = processed_data_tag
    dataset = WaymoDataset(dataset_cfg=dataset_cfg, class_names=class_names, root_path=data_path, training=False,
                           logger=logger)
    dataset.dataset_cfg.SAMPLED_INTERVAL = {"train": 1, "test": 1}
    for split in ("train", "val"):
        dataset.set_split(split)
        filename = save_path / ("%s_infos_%s.pkl" % (processed_data_tag, split))
        common_utils.atomic_pickle_dump(dataset.infos, filename)
        dataset.logger.info("Waymo info %s file is saved to %s (%d frames)" % (split, filename, len(dataset.infos)))
    if update_info_only:
        return
    dataset.logger.info("---------------Start create groundtruth database for data augmentation---------------")
    dataset.set_split("train")
    dataset.create_groundtruth_database(
        info_path=save_path / ("%s_infos_train.pkl" % processed_data_tag), save_path=save_path, split="train",
        sampled_interval=1, used_classes=["Vehicle", "Pedestrian", "Cyclist"], processed_data_tag=processed_data_tag)
    dataset.logger.info("---------------Data preparation Done---------------")


def main(argv: Optional[List[str]] = None) -> None:
    parser = argparse.ArgumentParser(description="Create Waymo infos and the GT database from the processed layout")
    parser.add_argument("func", nargs="?", default=None, choices=["create_waymo_infos", "create_waymo_gt_database"])
    parser.add_argument("cfg_file", nargs="?", default=None)
    parser.add_argument("--func", dest="func_opt", default=None, choices=["create_waymo_infos",
                                                                         "create_waymo_gt_database"])
    parser.add_argument("--cfg_file", dest="cfg_opt", default=None)
    parser.add_argument("--data_path", default=None, help="Waymo root (default: the cfg's DATA_PATH)")
    parser.add_argument("--processed_data_tag", default="waymo_processed_data_v0_5_0")
    parser.add_argument("--workers", type=int, default=min(16, os.cpu_count() or 1),
                        help="raw segments converted in parallel (OpenPCDet's num_workers)")
    parser.add_argument("--update_info_only", action="store_true",
                        help="rewrite the per-segment pkls from raw_data/ (labels), keep the .npy frames")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be >= 1")
    func, cfg_file = args.func_opt or args.func or "create_waymo_infos", args.cfg_opt or args.cfg_file
    if cfg_file is None:
        parser.error("a dataset cfg is required, e.g. cfgs/dataset_configs/waymo_dataset.yaml")
    try:
        dataset_cfg = load_dataset_cfg(cfg_file)
        data_path = Path(args.data_path).resolve() if args.data_path else resolve_data_path(dataset_cfg.DATA_PATH)
        logger = common_utils.create_logger()
        if func == "create_waymo_infos":
            create_waymo_infos(dataset_cfg, ["Vehicle", "Pedestrian", "Cyclist"], data_path, data_path,
                               processed_data_tag=args.processed_data_tag, logger=logger, workers=args.workers,
                               update_info_only=args.update_info_only)
        else:
            dataset_cfg.PROCESSED_DATA_TAG = args.processed_data_tag
            dataset = WaymoDataset(dataset_cfg, ["Vehicle", "Pedestrian", "Cyclist"], training=False,
                                   root_path=data_path, logger=logger)
            dataset.set_split("train")
            dataset.create_groundtruth_database(
                info_path=data_path / ("%s_infos_train.pkl" % args.processed_data_tag), save_path=data_path,
                used_classes=["Vehicle", "Pedestrian", "Cyclist"], processed_data_tag=args.processed_data_tag)
    except PcdetTrailError as err:
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    main()
