"""Users' own data in OpenPCDet's `CustomDataset` layout and info format (`pcdet/datasets/custom/custom_dataset.py`).

    <root>/points/<id>.npy        float32 (N, C), the columns of POINT_FEATURE_ENCODING.src_feature_list
                                  (`.bin`, `.pcd`, `.las`, `.laz` are read too, see point_readers.py)
    <root>/labels/<id>.txt        one box a line: x y z dx dy dz heading class_name (LiDAR frame, centre)
    <root>/ImageSets/{train,val}.txt   frame ids

Create the infos and the GT database with::

    python -m pcdet_trail.datasets.custom.custom_dataset create_custom_infos cfgs/dataset_configs/custom_dataset.yaml \
        [--data_path DIR] [--class_names Vehicle Pedestrian Cyclist]

which writes `custom_infos_{train,val}.pkl`, `gt_database/` and `custom_dbinfos_train.pkl` into DIR.

`UNLABELED: True` (pre-training) needs none of that: no labels/, no ImageSets/, no infos. The frames are the
scans of `points/` (or of the root folder itself when it has no `points/`), listed by name, or the ids of
ImageSets/<split>.txt when it exists. Fine-tune afterwards on a few labelled frames in the layout above.
"""
from __future__ import annotations

import argparse
import concurrent.futures as futures
import copy
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np

from ...utils import common_utils
from ...utils.errors import DatasetError, MissingFileError, PcdetTrailError
from ...utils.pickle_io import load_pickle
from ..dataset import DatasetTemplate, load_dataset_cfg, resolve_data_path
from ..gt_database import GtDatabaseWriter
from . import point_readers

DEFAULT_CLASS_NAMES = ["Vehicle", "Pedestrian", "Cyclist"]
LABEL_LAYOUT = "x y z dx dy dz heading class_name"


def parse_label_file(label_file: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(M, 7) float32 boxes and (M,) names of a `labels/<id>.txt`; a bad line is a DatasetError naming it."""
    if not label_file.is_file():
        raise MissingFileError(f"label file not found: {label_file} (expected one '{LABEL_LAYOUT}' line per box)")
    boxes, names = [], []
    for line_no, line in enumerate(label_file.read_text().splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 8:
            raise DatasetError(f"label file {label_file} line {line_no}: {len(tokens)} values, expected 8 "
                               f"({LABEL_LAYOUT})")
        try:
            box = np.array(tokens[:7], dtype=np.float32)
        except ValueError:
            raise DatasetError(f"label file {label_file} line {line_no}: '{' '.join(tokens[:7])}' is not 7 numbers "
                               f"({LABEL_LAYOUT})") from None
        if not np.isfinite(box).all():
            raise DatasetError(f"label file {label_file} line {line_no}: NaN/inf in the box ({LABEL_LAYOUT})")
        boxes.append(box)
        names.append(tokens[7])
    return np.array(boxes, dtype=np.float32).reshape(-1, 7), np.array(names, dtype=str)


class CustomDataset(DatasetTemplate):
    def __init__(self, dataset_cfg, class_names: List[str], training: bool = True,
                 root_path: Optional[Union[str, Path]] = None, logger=None):
        super().__init__(dataset_cfg=dataset_cfg, class_names=class_names, training=training,
                         root_path=root_path, logger=logger)
        self._set_split(self.dataset_cfg.DATA_SPLIT[self.mode])
        self.custom_infos: List[dict] = []
        self.include_data(self.mode)
        self.map_class_to_kitti = self.dataset_cfg.get("MAP_CLASS_TO_KITTI", None)

    @property
    def feature_names(self) -> List[str]:
        return list(self.dataset_cfg.POINT_FEATURE_ENCODING.src_feature_list)

    @property
    def points_dir(self) -> Path:
        points = self.root_path / "points"
        return points if points.is_dir() or not self.unlabeled else self.root_path

    def _set_split(self, split: str) -> None:
        self.split = split
        split_file = self.root_path / "ImageSets" / (split + ".txt")
        self.sample_id_list = split_file.read_text().split() if split_file.exists() else None

    def set_split(self, split: str) -> None:
        super().__init__(dataset_cfg=self.dataset_cfg, class_names=self.class_names, training=self.training,
                         root_path=self.root_path, logger=self.logger)
        self._set_split(split)

    # ------------------------------------------------------------------ infos
    def include_data(self, mode: str) -> None:
        self.logger.info("Loading Custom dataset.")
        custom_infos = self.read_info_files(self.dataset_cfg.INFO_PATH[mode], "Custom", "create_custom_infos")
        if self.unlabeled:
            custom_infos = self._unlabeled_infos(custom_infos)
        else:
            custom_infos = self.select_labelled_infos(custom_infos, lambda info: info["point_cloud"]["lidar_idx"])
        self.custom_infos.extend(custom_infos)
        self.logger.info("Total samples for CUSTOM dataset: %d" % len(custom_infos))

    def _unlabeled_infos(self, infos: List[dict]) -> List[dict]:
        """Infos without annos; without info files, the frames of ImageSets/<split>.txt or of the folder."""
        if infos:
            return [{k: v for k, v in info.items() if k != "annos"} for info in infos]
        if self.sample_id_list is not None:
            ids = self.sample_id_list
        else:
            if not self.points_dir.is_dir():
                raise MissingFileError(f"UNLABELED custom data: folder not found: {self.points_dir}")
            ids = [path.stem for path in point_readers.list_point_files(self.points_dir)]
            if not ids:
                raise MissingFileError(f"UNLABELED custom data: no {'/'.join(point_readers.POINT_SUFFIXES)} files "
                                       f"in {self.points_dir}")
        return [{"point_cloud": {"num_features": len(self.feature_names), "lidar_idx": idx}} for idx in ids]

    def get_label(self, idx: str) -> Tuple[np.ndarray, np.ndarray]:
        return parse_label_file(self.root_path / "labels" / ("%s.txt" % idx))

    def get_lidar(self, idx: str) -> np.ndarray:
        return point_readers.read_points(point_readers.find_point_file(self.points_dir, idx), self.feature_names)

    def get_infos(self, class_names: List[str], num_workers: int = 4, has_label: bool = True,
                  sample_id_list: Optional[List[str]] = None, num_features: int = 4) -> List[dict]:
        sample_id_list = sample_id_list if sample_id_list is not None else self.sample_id_list
        if sample_id_list is None:
            split_file = self.root_path / "ImageSets" / (self.split + ".txt")
            raise MissingFileError(f"custom split list not found: {split_file} (one frame id per line)")

        def process_single_scene(sample_idx: str) -> dict:
            info = {"point_cloud": {"num_features": num_features, "lidar_idx": sample_idx}}
            if has_label:
                gt_boxes_lidar, names = self.get_label(sample_idx)
                info["annos"] = {"name": names, "gt_boxes_lidar": gt_boxes_lidar[:, :7]}
            return info

        with futures.ThreadPoolExecutor(max(1, num_workers)) as executor:
            return list(executor.map(process_single_scene, sample_id_list))

    def create_groundtruth_database(self, info_path: Union[str, Path], used_classes: Optional[List[str]] = None,
                                    split: str = "train") -> dict:
        """`gt_database/<id>_<name>_<i>.bin` (points inside each box, relative to its centre; the 1 cm margin
        of points_in_boxes_cpu) and `custom_dbinfos_<split>.pkl`, as OpenPCDet's custom dataset."""
        from ...ops.roiaware_pool3d import roiaware_pool3d_utils

        database_save_path = self.root_path / ("gt_database" if split == "train" else "gt_database_%s" % split)
        writer = GtDatabaseWriter(self.root_path, database_save_path, self.logger)
        for info in load_pickle(info_path, list):
            sample_idx = info["point_cloud"]["lidar_idx"]
            names, gt_boxes = info["annos"]["name"], info["annos"]["gt_boxes_lidar"]
            points = self.get_lidar(sample_idx)
            point_indices = np.asarray(roiaware_pool3d_utils.points_in_boxes_cpu(
                np.ascontiguousarray(points[:, 0:3]), np.ascontiguousarray(gt_boxes, dtype=np.float32)))  # (M, N)
            for i in range(gt_boxes.shape[0]):
                path, gt_points = writer.write_object("%s_%s_%d.bin" % (sample_idx, names[i], i),
                                                      points[point_indices[i] > 0], gt_boxes[i])
                if used_classes is None or names[i] in used_classes:
                    writer.add({"name": names[i], "path": path, "gt_idx": i, "box3d_lidar": gt_boxes[i],
                                "num_points_in_gt": gt_points.shape[0]})
        return writer.save(self.root_path / ("custom_dbinfos_%s.pkl" % split))

    @staticmethod
    def create_label_file_with_name_and_box(class_names: List[str], gt_names: np.ndarray, gt_boxes: np.ndarray,
                                            save_label_path: Union[str, Path]) -> None:
        """Write `labels/<id>.txt` lines for the boxes (M, 7+) whose name is in class_names."""
        lines = ["%s %s %s %s %s %s %s %s\n" % (*[str(v) for v in box[:7]], name)
                 for box, name in zip(gt_boxes, gt_names) if name in class_names]
        common_utils.atomic_write_bytes(Path(save_label_path), "".join(lines).encode())

    # ------------------------------------------------------------------ samples
    def __len__(self) -> int:
        if self._merge_all_iters_to_one_epoch:
            return len(self.custom_infos) * self.total_epochs
        return len(self.custom_infos)

    def __getitem__(self, index: int) -> Optional[dict]:
        if self._merge_all_iters_to_one_epoch:
            index = index % len(self.custom_infos)
        info = copy.deepcopy(self.custom_infos[index])
        sample_idx = info["point_cloud"]["lidar_idx"]
        input_dict = {"frame_id": sample_idx, "points": self.get_lidar(sample_idx)}
        if "annos" in info and not self.unlabeled:
            annos = common_utils.drop_info_with_name(info["annos"], name="DontCare")
            input_dict.update({"gt_names": annos["name"], "gt_boxes": annos["gt_boxes_lidar"]})
        return self.prepare_data(data_dict=input_dict)

    # ------------------------------------------------------------------ evaluation
    def evaluation(self, det_annos: List[dict], class_names: List[str], **kwargs):
        """The KITTI metric on names mapped by MAP_CLASS_TO_KITTI (`eval_metric: kitti`, as OpenPCDet)."""
        if len(self.custom_infos) == 0 or "annos" not in self.custom_infos[0]:
            return "No ground-truth boxes for evaluation", {}
        metric = kwargs.get("eval_metric", "kitti")
        if metric != "kitti":
            raise PcdetTrailError(f"CustomDataset.evaluation: eval_metric must be 'kitti', got '{metric}'")
        if not self.map_class_to_kitti or any(name not in self.map_class_to_kitti for name in class_names):
            raise DatasetError(f"CustomDataset.evaluation: DATA_CONFIG.MAP_CLASS_TO_KITTI must map every class of "
                               f"{list(class_names)} to a KITTI name (Car, Pedestrian, Cyclist)")
        from ..kitti import kitti_utils
        from ..kitti.kitti_object_eval_python import eval as kitti_eval

        by_frame = {str(anno["frame_id"]): anno for anno in det_annos}
        empty = {"name": np.zeros(0, dtype=str), "score": np.zeros(0), "boxes_lidar": np.zeros((0, 7))}
        eval_det_annos = [copy.deepcopy(by_frame.get(str(info["point_cloud"]["lidar_idx"]), empty))
                          for info in self.custom_infos]
        eval_gt_annos = [copy.deepcopy(info["annos"]) for info in self.custom_infos]
        kitti_utils.transform_annotations_to_kitti_format(eval_det_annos, map_name_to_kitti=self.map_class_to_kitti)
        kitti_utils.transform_annotations_to_kitti_format(
            eval_gt_annos, map_name_to_kitti=self.map_class_to_kitti,
            info_with_fakelidar=self.dataset_cfg.get("INFO_WITH_FAKELIDAR", False))
        return kitti_eval.get_official_eval_result(
            gt_annos=eval_gt_annos, dt_annos=eval_det_annos,
            current_classes=[self.map_class_to_kitti[name] for name in class_names])


def create_custom_infos(dataset_cfg, class_names: List[str], data_path: Path, save_path: Path, workers: int = 4,
                        logger=None) -> None:
    """`custom_infos_{train,val}.pkl`, then the train GT database and `custom_dbinfos_train.pkl`."""
    data_path, save_path = Path(data_path), Path(save_path)
    dataset_cfg = copy.deepcopy(dataset_cfg)
    dataset_cfg.INFO_PATH = {"train": [], "test": []}  # the infos are being created: load none
    dataset_cfg.UNLABELED = False
    dataset = CustomDataset(dataset_cfg=dataset_cfg, class_names=class_names, root_path=data_path, training=False,
                            logger=logger)
    num_features = len(dataset_cfg.POINT_FEATURE_ENCODING.src_feature_list)
    log = dataset.logger
    log.info("------------------------Start to generate data infos------------------------")
    for split in ("train", "val"):
        dataset.set_split(split)
        infos = dataset.get_infos(class_names, num_workers=workers, has_label=True, num_features=num_features)
        filename = save_path / ("custom_infos_%s.pkl" % split)
        common_utils.atomic_pickle_dump(infos, filename)
        log.info("Custom info %s file is saved to %s" % (split, filename))
    log.info("------------------------Start create groundtruth database for data augmentation------------------------")
    dataset.set_split("train")
    dataset.create_groundtruth_database(save_path / "custom_infos_train.pkl", split="train")
    log.info("------------------------Data preparation done------------------------")


def main(argv: Optional[List[str]] = None) -> None:
    parser = argparse.ArgumentParser(description="Create custom-dataset infos and the GT database")
    parser.add_argument("func", choices=["create_custom_infos"])
    parser.add_argument("cfg_file", help="dataset cfg, e.g. cfgs/dataset_configs/custom_dataset.yaml")
    parser.add_argument("--data_path", default=None, help="dataset root (default: the cfg's DATA_PATH)")
    parser.add_argument("--class_names", nargs="+", default=DEFAULT_CLASS_NAMES,
                        help="label class names (default: %(default)s, as OpenPCDet)")
    parser.add_argument("--workers", type=int, default=4)
    args = parser.parse_args(argv)
    try:
        dataset_cfg = load_dataset_cfg(args.cfg_file)
        data_path = Path(args.data_path).resolve() if args.data_path else resolve_data_path(dataset_cfg.DATA_PATH)
        if not (data_path / "ImageSets").is_dir():
            raise MissingFileError(f"{data_path / 'ImageSets'} not found (expected a custom dataset root with "
                                   f"points/, labels/, ImageSets/{{train,val}}.txt)")
        create_custom_infos(dataset_cfg, args.class_names, data_path, data_path, workers=args.workers,
                            logger=common_utils.create_logger())
    except PcdetTrailError as err:
        raise SystemExit(f"custom_dataset: error: {err}") from None


if __name__ == "__main__":
    main()
