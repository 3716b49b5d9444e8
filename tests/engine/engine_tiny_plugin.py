"""Test plugin (not part of the package): a tiny detector and a tiny simulated dataset, registered through the
registries so the engine can be exercised in-process and in subprocesses (PCDET_TRAIL_PLUGINS=engine_tiny_plugin)
in a few seconds on one CPU thread.

TinyPointDetector: a per-point MLP (Linear, BatchNorm1d, ReLU) scoring each point as the centre of an object
and regressing the box from it; the top-scoring points become the predictions. Test knobs in MODEL:
`NAN_AT_STEP` (the loss becomes NaN when global_step equals it) and `SLEEP_PER_STEP` (seconds per training
forward, so that a kill lands mid-epoch).

TinySceneDataset: `NUM_FRAMES` frames drawn from `SEED`: ground points plus points on a few boxes of each
class. `evaluation` gives a centre-distance precision/recall (deterministic, so runs can be compared).
"""
from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import yaml

import pcdet_trail.datasets as datasets_pkg
from pcdet_trail.datasets.dataset import DatasetTemplate
from pcdet_trail.models.detectors import register
from pcdet_trail.models.detectors.detector3d_template import Detector3DTemplate

CLASS_NAMES = ["Car", "Pedestrian"]
SIZES = {"Car": (3.9, 1.6, 1.56), "Pedestrian": (0.8, 0.6, 1.73)}
TOP_K = 8


def _frame(seed: int, pc_range) -> tuple:
    rng = np.random.default_rng(seed)
    boxes, names, clouds = [], [], []
    for name, (dx, dy, dz) in SIZES.items():
        for _ in range(2):
            x, y = rng.uniform(pc_range[0] + 5, pc_range[3] - 5), rng.uniform(pc_range[1] + 5, pc_range[4] - 5)
            heading = rng.uniform(-np.pi, np.pi)
            boxes.append([x, y, -1.0 + dz / 2, dx, dy, dz, heading])
            names.append(name)
            local = rng.uniform(-0.5, 0.5, size=(60, 3)) * np.array([dx, dy, dz])
            c, s = np.cos(heading), np.sin(heading)
            world = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + np.array([x, y, -1.0 + dz / 2])
            clouds.append(world)
    ground = np.stack([rng.uniform(pc_range[0], pc_range[3], 400), rng.uniform(pc_range[1], pc_range[4], 400),
                       np.full(400, -1.0)], axis=1)
    xyz = np.concatenate(clouds + [ground], axis=0)
    points = np.concatenate([xyz, rng.uniform(0, 1, size=(len(xyz), 1))], axis=1).astype(np.float32)
    return points, np.array(boxes, dtype=np.float32), np.array(names)


class TinySceneDataset(DatasetTemplate):
    def __init__(self, dataset_cfg=None, class_names=None, training=True, root_path=None, logger=None):
        super().__init__(dataset_cfg=dataset_cfg, class_names=class_names, training=training,
                         root_path=root_path or "/nonexistent", logger=logger)
        split_seed = 0 if training else 1000
        self.frames = [_frame(int(dataset_cfg.SEED) + split_seed + i, self.point_cloud_range)
                       for i in range(int(dataset_cfg.NUM_FRAMES))]

    def __len__(self):
        if self._merge_all_iters_to_one_epoch:
            return len(self.frames) * self.total_epochs
        return len(self.frames)

    def __getitem__(self, index):
        index = index % len(self.frames)
        points, boxes, names = self.frames[index]
        return self.prepare_data({"points": points.copy(), "gt_boxes": boxes.copy(), "gt_names": names.copy(),
                                  "frame_id": f"{index:06d}"})

    def evaluation(self, det_annos, class_names, **kwargs):
        by_frame = {str(a["frame_id"]): a for a in det_annos}
        hits, num_gt, num_det = 0, 0, 0
        for index, (_, boxes, names) in enumerate(self.frames):
            anno = by_frame.get(f"{index:06d}", {"boxes_lidar": np.zeros((0, 7)), "name": np.zeros(0)})
            num_gt += len(boxes)
            num_det += len(anno["name"])
            for box, name in zip(boxes, names):
                same = np.asarray(anno["name"]) == name
                if same.any():
                    dist = np.linalg.norm(np.asarray(anno["boxes_lidar"])[same][:, :2] - box[:2], axis=1)
                    hits += int(dist.min() < 1.0)
        recall, precision = hits / max(num_gt, 1), hits / max(num_det, 1)
        return f"centre recall@1m: {recall:.4f}\ncentre precision@1m: {precision:.4f}", \
            {"centre_recall": recall, "centre_precision": precision}


datasets_pkg.register(TinySceneDataset)


@register("TinyPointDetector")
class TinyPointDetector(Detector3DTemplate):
    def __init__(self, model_cfg, num_class, dataset):
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        c_in = dataset.point_feature_encoder.num_point_features
        self.point_mlp = nn.Sequential(nn.Linear(c_in, 16, bias=False), nn.BatchNorm1d(16), nn.ReLU(),
                                       nn.Linear(16, 16))
        self.cls_head = nn.Linear(16, num_class)
        self.box_head = nn.Linear(16, 7)
        self.module_list = [self.point_mlp]

    def _features(self, batch_dict):
        points = batch_dict["points"]  # (N, 1 + C): batch index, x, y, z, features
        scale = points.new_tensor([50.0, 50.0, 2.0] + [1.0] * (points.shape[1] - 4))
        feats = self.point_mlp(points[:, 1:] / scale)
        return points, feats, self.cls_head(feats), self.box_head(feats)

    def forward(self, batch_dict):
        points, _, cls_logits, box_reg = self._features(batch_dict)
        if self.training:
            loss = self._loss(batch_dict, points, cls_logits, box_reg)
            sleep = self.model_cfg.get("SLEEP_PER_STEP", 0)
            if sleep:
                time.sleep(sleep)
            if int(self.global_step.item()) == self.model_cfg.get("NAN_AT_STEP", -1):
                loss = loss * float("nan")
            tb = {"loss_cls": float(self._last_cls), "loss_box": float(self._last_box)}
            return {"loss": loss}, tb, {}
        return self._predict(batch_dict, points, cls_logits, box_reg), {"gt": 0}

    def _targets(self, batch_dict, points):
        gt = batch_dict["gt_boxes"]  # (B, M, 8)
        cls_t = points.new_zeros(points.shape[0], self.num_class)
        box_t = points.new_zeros(points.shape[0], 7)
        pos = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
        for b in range(gt.shape[0]):  # loop over the batch only
            mask = points[:, 0] == b
            boxes = gt[b][gt[b, :, 7] > 0]
            if boxes.shape[0] == 0:
                continue
            dist = torch.cdist(points[mask, 1:3], boxes[:, :2])  # (n, M)
            nearest, idx = dist.min(dim=1)
            near = nearest < 1.0
            rows = torch.nonzero(mask).squeeze(1)[near]
            cls_t[rows, boxes[idx[near], 7].long() - 1] = 1.0
            target = boxes[idx[near], :7].clone()
            target[:, :3] -= points[rows, 1:4]
            box_t[rows] = target
            pos[rows] = True
        return cls_t, box_t, pos

    def _loss(self, batch_dict, points, cls_logits, box_reg):
        cls_t, box_t, pos = self._targets(batch_dict, points)
        loss_cls = F.binary_cross_entropy_with_logits(cls_logits, cls_t)
        loss_box = F.smooth_l1_loss(box_reg[pos], box_t[pos]) if pos.any() else box_reg.sum() * 0.0
        self._last_cls, self._last_box = loss_cls.detach(), loss_box.detach()
        return loss_cls + loss_box

    def _predict(self, batch_dict, points, cls_logits, box_reg):
        scores, labels = torch.sigmoid(cls_logits).max(dim=1)
        preds = []
        for b in range(int(batch_dict["batch_size"])):
            rows = torch.nonzero(points[:, 0] == b).squeeze(1)
            top = rows[torch.topk(scores[rows], min(TOP_K, rows.numel())).indices]
            boxes = box_reg[top].clone()
            boxes[:, :3] += points[top, 1:4]
            boxes[:, 3:6] = boxes[:, 3:6].abs() + 0.1
            preds.append({"pred_boxes": boxes, "pred_scores": scores[top], "pred_labels": labels[top] + 1})
        return preds


def tiny_cfg_dict(num_frames: int = 4, epochs: int = 2, batch_size: int = 2, optimizer: str = "adam_onecycle",
                  seed: int = 0) -> dict:
    return {
        "CLASS_NAMES": list(CLASS_NAMES),
        "DATA_CONFIG": {
            "DATASET": "TinySceneDataset", "DATA_PATH": "/nonexistent", "NUM_FRAMES": num_frames, "SEED": seed,
            "POINT_CLOUD_RANGE": [0, -20, -3, 40, 20, 1],
            "DATA_SPLIT": {"train": "train", "test": "val"},
            "DATA_AUGMENTOR": {"DISABLE_AUG_LIST": ["placeholder"], "AUG_CONFIG_LIST": [
                {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]}]},
            "POINT_FEATURE_ENCODING": {"encoding_type": "absolute_coordinates_encoding",
                                       "used_feature_list": ["x", "y", "z", "intensity"],
                                       "src_feature_list": ["x", "y", "z", "intensity"]},
            "DATA_PROCESSOR": [{"NAME": "mask_points_and_boxes_outside_range", "REMOVE_OUTSIDE_BOXES": True},
                               {"NAME": "shuffle_points", "SHUFFLE_ENABLED": {"train": True, "test": False}}],
        },
        "MODEL": {"NAME": "TinyPointDetector", "POST_PROCESSING": {"RECALL_THRESH_LIST": [0.3, 0.5, 0.7],
                                                                   "EVAL_METRIC": "kitti"}},
        "OPTIMIZATION": {"BATCH_SIZE_PER_GPU": batch_size, "NUM_EPOCHS": epochs, "OPTIMIZER": optimizer,
                         "LR": 0.01, "WEIGHT_DECAY": 0.01, "MOMENTUM": 0.9, "MOMS": [0.95, 0.85], "PCT_START": 0.4,
                         "DIV_FACTOR": 10, "DECAY_STEP_LIST": [1], "LR_DECAY": 0.1, "LR_CLIP": 1e-07,
                         "LR_WARMUP": False, "WARMUP_EPOCH": 1, "GRAD_NORM_CLIP": 10},
    }


def write_tiny_cfg(directory: Path, name: str = "tiny.yaml", **kwargs) -> Path:
    """Write the tiny cfg as `<directory>/cfgs/tiny_models/<name>` and return its path."""
    path = Path(directory) / "cfgs" / "tiny_models" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    overrides = kwargs.pop("overrides", {})
    cfg = tiny_cfg_dict(**kwargs)
    for dotted, value in overrides.items():
        node = cfg
        *parents, leaf = dotted.split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = copy.deepcopy(value)
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path
