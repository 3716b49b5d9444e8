"""KITTI 3D object detection in OpenPCDet's layout and info format (`pcdet/datasets/kitti/kitti_dataset.py`).

Prepare infos (real KITTI or the simulator's output) with::

    python -m pcdet_trail.datasets.kitti.kitti_dataset create_kitti_infos cfgs/dataset_configs/kitti_dataset.yaml \
        [--data_path DIR]

which writes `kitti_infos_{train,val,trainval,test}.pkl`, `gt_database/` and `kitti_dbinfos_train.pkl` into
DIR (default: the cfg's DATA_PATH, `../data/kitti` = `<repo>/data/kitti`). See `label_ratio.py` for
LABEL_RATIO / LABEL_RATIO_SEED / UNLABELED.
"""
from __future__ import annotations

import argparse
import concurrent.futures as futures
import copy
from pathlib import Path
from typing import List, Optional, Union

import numpy as np
from PIL import Image

from pcdet_trail.utils.errors import ConfigError, MissingFileError, PcdetTrailError
from pcdet_trail.utils.pickle_io import load_pickle
from ...ops.roiaware_pool3d import roiaware_pool3d_utils
from ...utils import box_utils, calibration_kitti, common_utils, object3d_kitti
from ..dataset import DatasetTemplate, load_dataset_cfg, resolve_data_path
from ..gt_database import GtDatabaseWriter
from . import kitti_utils
from .kitti_object_eval_python import eval as kitti_eval

KITTI_DETECTION_CLASSES = [name for name in object3d_kitti.KITTI_CLASSES if name != "DontCare"]
GET_ITEMS = ("points", "images", "calib_matricies", "gt_boxes2d")


class KittiDataset(DatasetTemplate):
    def __init__(self, dataset_cfg, class_names: List[str], training: bool = True,
                 root_path: Optional[Union[str, Path]] = None, logger=None):
        super().__init__(dataset_cfg=dataset_cfg, class_names=class_names, training=training,
                         root_path=root_path, logger=logger)
        self.check_class_names(KITTI_DETECTION_CLASSES)
        unknown = [k for k in self.dataset_cfg.get("GET_ITEM_LIST", ["points"]) if k not in GET_ITEMS]
        if unknown:
            raise ConfigError(f"KittiDataset: GET_ITEM_LIST entries {unknown} are not supported; "
                              f"known: {', '.join(GET_ITEMS)}")
        self._set_split_paths(self.dataset_cfg.DATA_SPLIT[self.mode])
        self.kitti_infos = []
        self.include_kitti_data(self.mode)

    def _set_split_paths(self, split: str) -> None:
        self.split = split
        self.root_split_path = self.root_path / ("training" if self.split != "test" else "testing")
        split_file = self.root_path / "ImageSets" / (self.split + ".txt")
        self.sample_id_list = split_file.read_text().split() if split_file.exists() else None

    def set_split(self, split: str) -> None:
        super().__init__(dataset_cfg=self.dataset_cfg, class_names=self.class_names, training=self.training,
                         root_path=self.root_path, logger=self.logger)
        self._set_split_paths(split)

    # ------------------------------------------------------------------ infos
    def include_kitti_data(self, mode: str) -> None:
        self.logger.info("Loading KITTI dataset")
        kitti_infos = self.read_info_files(self.dataset_cfg.INFO_PATH[mode], "KITTI", "create_kitti_infos",
                                           unlabeled_note="frames listed from ImageSets")
        if self.unlabeled:
            kitti_infos = self._unlabeled_infos(kitti_infos)
        else:
            kitti_infos = self.select_labelled_infos(kitti_infos, lambda info: info["point_cloud"]["lidar_idx"])
        self.kitti_infos.extend(kitti_infos)
        self.logger.info("Total samples for KITTI dataset: %d" % len(kitti_infos))

    def _unlabeled_infos(self, infos: List[dict]) -> List[dict]:
        """Infos without annos; without info files, frames are listed from ImageSets and velodyne/."""
        if infos:
            return [{k: v for k, v in info.items() if k != "annos"} for info in infos]
        if self.sample_id_list is None:
            raise MissingFileError(f"UNLABELED KITTI needs {self.root_path / 'ImageSets' / (self.split + '.txt')} "
                                   f"(or the info files of INFO_PATH)")
        velodyne = self.root_split_path / "velodyne"
        present = [idx for idx in self.sample_id_list if (velodyne / ("%s.bin" % idx)).exists()]
        if len(present) < len(self.sample_id_list):
            self.logger.warning("UNLABELED KITTI: %d frames of ImageSets/%s.txt have no %s/<id>.bin; skipped"
                                % (len(self.sample_id_list) - len(present), self.split, velodyne))
        return [{"point_cloud": {"num_features": 4, "lidar_idx": idx}, "image": {"image_idx": idx}}
                for idx in present]

    # ------------------------------------------------------------------ readers
    def get_lidar(self, idx: str) -> np.ndarray:
        return kitti_utils.read_points_bin(self.root_split_path / "velodyne" / ("%s.bin" % idx), num_features=4)

    def get_image(self, idx: str) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] (Pillow)."""
        img_file = self.root_split_path / "image_2" / ("%s.png" % idx)
        if not img_file.is_file():
            raise MissingFileError(f"KITTI image not found: {img_file}")
        return np.asarray(Image.open(img_file).convert("RGB"), dtype=np.float32) / 255.0

    def get_image_shape(self, idx: str) -> np.ndarray:
        return kitti_utils.read_png_shape(self.root_split_path / "image_2" / ("%s.png" % idx))

    def get_label(self, idx: str) -> List[object3d_kitti.Object3d]:
        return object3d_kitti.get_objects_from_label(self.root_split_path / "label_2" / ("%s.txt" % idx))

    def get_calib(self, idx: str) -> calibration_kitti.Calibration:
        return calibration_kitti.Calibration(self.root_split_path / "calib" / ("%s.txt" % idx))

    def get_road_plane(self, idx: str) -> Optional[np.ndarray]:
        return kitti_utils.read_road_plane(self.root_split_path / "planes" / ("%s.txt" % idx))

    @staticmethod
    def get_fov_flag(pts_rect: np.ndarray, img_shape: np.ndarray, calib) -> np.ndarray:
        return kitti_utils.get_fov_flag(pts_rect, img_shape, calib)

    # ------------------------------------------------------------------ info creation
    def _annotations(self, obj_list: List[object3d_kitti.Object3d], calib) -> dict:
        """The `annos` dict of an info (OpenPCDet's `get_infos`); DontCare rows come last in KITTI labels."""
        num_gt = len(obj_list)
        annos = {
            "name": np.array([obj.cls_type for obj in obj_list], dtype=str),
            "truncated": np.array([obj.truncation for obj in obj_list], dtype=np.float64),
            "occluded": np.array([obj.occlusion for obj in obj_list], dtype=np.float64),
            "alpha": np.array([obj.alpha for obj in obj_list], dtype=np.float64),
            "bbox": np.array([obj.box2d for obj in obj_list], dtype=np.float32).reshape(num_gt, 4),
            "dimensions": np.array([[obj.l, obj.h, obj.w] for obj in obj_list], dtype=np.float64).reshape(num_gt, 3),
            "location": np.array([obj.loc for obj in obj_list], dtype=np.float32).reshape(num_gt, 3),
            "rotation_y": np.array([obj.ry for obj in obj_list], dtype=np.float64),
            "score": np.array([obj.score for obj in obj_list], dtype=np.float64),
            "difficulty": np.array([obj.level for obj in obj_list], dtype=np.int32),
        }
        num_objects = int((annos["name"] != "DontCare").sum())
        annos["index"] = np.array(list(range(num_objects)) + [-1] * (num_gt - num_objects), dtype=np.int32)
        annos["gt_boxes_lidar"] = kitti_utils.info_boxes_lidar(annos["location"][:num_objects],
                                                              annos["dimensions"][:num_objects],
                                                              annos["rotation_y"][:num_objects], calib)
        return annos

    def _count_points_in_boxes(self, idx: str, annos: dict, image_shape: np.ndarray, calib) -> np.ndarray:
        """(N,) int32 camera-FOV points inside each box, -1 for DontCare rows.

        As `pcdet/datasets/kitti/kitti_dataset.py` `get_infos`: the FOV flag in its float32 arithmetic and a
        Delaunay test on the 8 box corners (`box_utils.in_hull`, faces inclusive, no margin).
        """
        points = self.get_lidar(idx)
        fov_points = points[kitti_utils.info_fov_flag(points, image_shape, calib)]  # (F, 4)
        boxes = annos["gt_boxes_lidar"]
        num_points_in_gt = -np.ones(len(annos["name"]), dtype=np.int32)
        corners = box_utils.boxes_to_corners_3d(boxes)  # (M, 8, 3)
        for k in range(boxes.shape[0]):
            num_points_in_gt[k] = box_utils.in_hull(fov_points[:, 0:3], corners[k]).sum()
        return num_points_in_gt

    def _process_single_scene(self, sample_idx: str, has_label: bool, count_inside_pts: bool) -> dict:
        info = {"point_cloud": {"num_features": 4, "lidar_idx": sample_idx},
                "image": {"image_idx": sample_idx, "image_shape": self.get_image_shape(sample_idx)}}
        calib = self.get_calib(sample_idx)
        info["calib"] = calib.to_info_dict()
        if has_label:
            annos = self._annotations(self.get_label(sample_idx), calib)
            if count_inside_pts:
                annos["num_points_in_gt"] = self._count_points_in_boxes(sample_idx, annos,
                                                                        info["image"]["image_shape"], calib)
            info["annos"] = annos
        return info

    def get_infos(self, num_workers: int = 4, has_label: bool = True, count_inside_pts: bool = True,
                  sample_id_list: Optional[List[str]] = None) -> List[dict]:
        sample_id_list = sample_id_list if sample_id_list is not None else self.sample_id_list
        if sample_id_list is None:
            split_file = self.root_path / "ImageSets" / (self.split + ".txt")
            raise MissingFileError(f"KITTI split list not found: {split_file}")
        with futures.ThreadPoolExecutor(max(1, num_workers)) as executor:
            infos = executor.map(lambda idx: self._process_single_scene(idx, has_label, count_inside_pts),
                                 sample_id_list)
            return list(infos)

    def create_groundtruth_database(self, info_path: Union[str, Path], used_classes: Optional[List[str]] = None,
                                    split: str = "train") -> dict:
        """`gt_database/<id>_<name>_<i>.bin` (points of the full cloud inside each box, relative to its centre)
        and `kitti_dbinfos_<split>.pkl` (OpenPCDet's `create_groundtruth_database`)."""
        database_save_path = Path(self.root_path) / ("gt_database" if split == "train" else "gt_database_%s" % split)
        db_info_save_path = Path(self.root_path) / ("kitti_dbinfos_%s.pkl" % split)
        writer = GtDatabaseWriter(self.root_path, database_save_path, self.logger)
        infos = load_pickle(info_path, list)
        for info in infos:
            sample_idx = info["point_cloud"]["lidar_idx"]
            annos = info["annos"]
            gt_boxes = annos["gt_boxes_lidar"]
            if gt_boxes.shape[0] == 0:
                continue
            points = self.get_lidar(sample_idx)
            point_masks = np.asarray(roiaware_pool3d_utils.points_in_boxes_cpu(
                np.ascontiguousarray(points[:, 0:3]), np.ascontiguousarray(gt_boxes, dtype=np.float32)))
            for i in range(gt_boxes.shape[0]):
                name = annos["name"][i]
                path, gt_points = writer.write_object("%s_%s_%d.bin" % (sample_idx, name, i),
                                                      points[point_masks[i] > 0], gt_boxes[i])
                if used_classes is None or name in used_classes:  # every object's file, as OpenPCDet
                    writer.add({"name": name, "path": path, "image_idx": sample_idx, "gt_idx": i,
                                "box3d_lidar": gt_boxes[i], "num_points_in_gt": gt_points.shape[0],
                                "difficulty": annos["difficulty"][i], "bbox": annos["bbox"][i],
                                "score": annos["score"][i]})
        return writer.save(db_info_save_path)

    # ------------------------------------------------------------------ predictions and evaluation
    @staticmethod
    def generate_prediction_dicts(batch_dict: dict, pred_dicts: List[dict], class_names: List[str],
                                  output_path: Optional[Union[str, Path]] = None) -> List[dict]:
        """Per-frame KITTI det annos (OpenPCDet's `generate_prediction_dicts`); with `output_path`, one
        `<frame_id>.txt` per frame in the
        KITTI submission format, written atomically."""
        annos = []
        for index, box_dict in enumerate(pred_dicts):
            frame_id = batch_dict["frame_id"][index]
            single = _prediction_dict(batch_dict, index, box_dict, class_names)
            single["frame_id"] = frame_id
            annos.append(single)
            if output_path is not None:
                text = "".join(line + "\n" for line in kitti_utils.format_kitti_result_lines(single))
                common_utils.atomic_write_bytes(Path(output_path) / ("%s.txt" % frame_id), text.encode())
        return annos

    def evaluation(self, det_annos: List[dict], class_names: List[str], **kwargs):
        """KITTI official metric; frames without a det anno count as having no detections."""
        if len(self.kitti_infos) == 0 or "annos" not in self.kitti_infos[0]:
            return None, {}
        det_by_frame = {str(anno["frame_id"]): anno for anno in det_annos}
        eval_det_annos, missing = [], 0
        for info in self.kitti_infos:
            frame_id = str(info["point_cloud"]["lidar_idx"])
            if frame_id not in det_by_frame:
                missing += 1
            eval_det_annos.append(copy.deepcopy(det_by_frame.get(frame_id, {**kitti_utils.empty_prediction_dict(),
                                                                            "frame_id": frame_id})))
        if missing:
            self.logger.warning("KITTI evaluation: %d frames have no predictions (skipped frames?)" % missing)
        eval_gt_annos = [copy.deepcopy(info["annos"]) for info in self.kitti_infos]
        return kitti_eval.get_official_eval_result(eval_gt_annos, eval_det_annos, class_names)

    # ------------------------------------------------------------------ samples
    def __len__(self) -> int:
        if self._merge_all_iters_to_one_epoch:
            return len(self.kitti_infos) * self.total_epochs
        return len(self.kitti_infos)

    def _image_shape(self, info: dict) -> np.ndarray:
        if "image_shape" not in info["image"]:
            info["image"]["image_shape"] = self.get_image_shape(info["image"]["image_idx"])
        return info["image"]["image_shape"]

    def __getitem__(self, index: int) -> Optional[dict]:
        if self._merge_all_iters_to_one_epoch:
            index = index % len(self.kitti_infos)
        img_shape = self._image_shape(self.kitti_infos[index])  # cached in the info on first use
        info = copy.deepcopy(self.kitti_infos[index])
        sample_idx = info["point_cloud"]["lidar_idx"]
        calib = self.get_calib(sample_idx)
        get_item_list = self.dataset_cfg.get("GET_ITEM_LIST", ["points"])
        input_dict = {"frame_id": sample_idx, "calib": calib}
        if "annos" in info and not self.unlabeled:
            input_dict.update(self._load_annos(info["annos"], calib, sample_idx, get_item_list))
        if "points" in get_item_list:
            points = self.get_lidar(sample_idx)
            if self.dataset_cfg.FOV_POINTS_ONLY:
                points = points[kitti_utils.get_fov_flag_lidar(points, img_shape, calib)]
            input_dict["points"] = points
        if "images" in get_item_list:
            input_dict["images"] = self.get_image(sample_idx)
        if "calib_matricies" in get_item_list:
            input_dict["trans_lidar_to_cam"], input_dict["trans_cam_to_img"] = kitti_utils.calib_to_matricies(calib)
        data_dict = self.prepare_data(data_dict=input_dict)
        if data_dict is not None:
            data_dict["image_shape"] = img_shape
        return data_dict

    def _load_annos(self, annos: dict, calib, sample_idx: str, get_item_list: List[str]) -> dict:
        """gt_names / gt_boxes (recomputed from the camera fields), and the road plane if present."""
        annos = common_utils.drop_info_with_name(annos, name="DontCare")
        boxes_camera = np.concatenate([annos["location"], annos["dimensions"], annos["rotation_y"][..., None]],
                                      axis=1).astype(np.float32)
        out = {"gt_names": annos["name"], "gt_boxes": box_utils.boxes3d_kitti_camera_to_lidar(boxes_camera, calib)}
        if "gt_boxes2d" in get_item_list:
            out["gt_boxes2d"] = annos["bbox"]
        road_plane = self.get_road_plane(sample_idx)
        if road_plane is not None:
            out["road_plane"] = road_plane
        return out


def _prediction_dict(batch_dict: dict, index: int, box_dict: dict, class_names: List[str]) -> dict:
    pred_scores = box_dict["pred_scores"].cpu().numpy()
    pred_boxes = box_dict["pred_boxes"].cpu().numpy()
    pred_labels = box_dict["pred_labels"].cpu().numpy()
    pred_dict = kitti_utils.empty_prediction_dict(pred_scores.shape[0])
    if pred_scores.shape[0] == 0:
        return pred_dict
    calib = batch_dict["calib"][index]
    image_shape = batch_dict["image_shape"][index]
    image_shape = image_shape.cpu().numpy() if hasattr(image_shape, "cpu") else np.asarray(image_shape)
    pred_boxes_camera = box_utils.boxes3d_lidar_to_kitti_camera(pred_boxes, calib)
    pred_boxes_img = box_utils.boxes3d_kitti_camera_to_imageboxes(pred_boxes_camera, calib, image_shape=image_shape)
    pred_dict["name"] = np.array(class_names)[pred_labels - 1]
    pred_dict["alpha"] = -np.arctan2(-pred_boxes[:, 1], pred_boxes[:, 0]) + pred_boxes_camera[:, 6]
    pred_dict["bbox"] = pred_boxes_img
    pred_dict["dimensions"] = pred_boxes_camera[:, 3:6]
    pred_dict["location"] = pred_boxes_camera[:, 0:3]
    pred_dict["rotation_y"] = pred_boxes_camera[:, 6]
    pred_dict["score"] = pred_scores
    pred_dict["boxes_lidar"] = pred_boxes
    return pred_dict


def create_kitti_infos(dataset_cfg, class_names: List[str], data_path: Path, save_path: Path,
                       workers: int = 4, logger=None) -> None:
    """Write the four info files, the GT database and its db infos (all pickles written atomically)."""
    data_path, save_path = Path(data_path), Path(save_path)
    dataset_cfg = copy.deepcopy(dataset_cfg)
    dataset_cfg.INFO_PATH = {"train": [], "test": []}  # the infos are being created: load none
    dataset = KittiDataset(dataset_cfg=dataset_cfg, class_names=class_names, root_path=data_path, training=False,
                           logger=logger)
    log = dataset.logger
    log.info("---------------Start to generate data infos---------------")
    split_infos = {}
    for split in ("train", "val"):
        dataset.set_split(split)
        split_infos[split] = dataset.get_infos(num_workers=workers, has_label=True, count_inside_pts=True)
        common_utils.atomic_pickle_dump(split_infos[split], save_path / ("kitti_infos_%s.pkl" % split))
        log.info("Kitti info %s file is saved to %s" % (split, save_path / ("kitti_infos_%s.pkl" % split)))
    common_utils.atomic_pickle_dump(split_infos["train"] + split_infos["val"], save_path / "kitti_infos_trainval.pkl")
    dataset.set_split("test")
    if dataset.sample_id_list is None:
        log.warning("ImageSets/test.txt not found: kitti_infos_test.pkl not written")
    else:
        test_infos = dataset.get_infos(num_workers=workers, has_label=False, count_inside_pts=False)
        common_utils.atomic_pickle_dump(test_infos, save_path / "kitti_infos_test.pkl")
    log.info("---------------Start create groundtruth database for data augmentation---------------")
    dataset.set_split("train")
    dataset.create_groundtruth_database(save_path / "kitti_infos_train.pkl", split="train")
    log.info("---------------Data preparation Done---------------")


def main(argv: Optional[List[str]] = None) -> None:
    parser = argparse.ArgumentParser(description="Create KITTI infos and the GT database")
    parser.add_argument("func", choices=["create_kitti_infos"])
    parser.add_argument("cfg_file", help="dataset cfg, e.g. cfgs/dataset_configs/kitti_dataset.yaml")
    parser.add_argument("--data_path", default=None, help="KITTI root (default: the cfg's DATA_PATH)")
    parser.add_argument("--workers", type=int, default=4)
    args = parser.parse_args(argv)
    try:
        dataset_cfg = load_dataset_cfg(args.cfg_file)
        data_path = Path(args.data_path).resolve() if args.data_path else resolve_data_path(dataset_cfg.DATA_PATH)
        if not (data_path / "ImageSets").is_dir():
            raise MissingFileError(f"{data_path / 'ImageSets'} not found (expected a KITTI root with ImageSets/, "
                                   f"training/, testing/)")
        create_kitti_infos(dataset_cfg=dataset_cfg, class_names=["Car", "Pedestrian", "Cyclist"],
                           data_path=data_path, save_path=data_path, workers=args.workers,
                           logger=common_utils.create_logger())
    except PcdetTrailError as err:
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    main()
