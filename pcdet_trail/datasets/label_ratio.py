"""Label-ratio protocol (20 / 50 / 100 % of the labelled training frames) and unlabelled pre-training.

DATA_CONFIG keys (not in OpenPCDet):

* `LABEL_RATIO` (float in (0, 1], default absent = 1.0 without database filtering): in training mode keep
  `round(LABEL_RATIO * N)` of the N training frames (at least one), chosen by a permutation drawn from
  `LABEL_RATIO_SEED` (int, default 0). The same seed gives nested subsets: the 20 % frames are the first
  entries of the same permutation as the 50 % ones. For Waymo it applies after `SAMPLED_INTERVAL`.
  Whenever the key is present the gt-sampling database is filtered to objects cut from the kept frames
  (KITTI `image_idx`, Waymo `sequence_name` + `sample_idx`), so no label outside the fraction leaks in.
* `UNLABELED` (bool, default False): pre-training mode. No label file is ever opened, samples carry no
  `gt_boxes`, gt_sampling is skipped and frames are never resampled for lack of boxes. On KITTI it works
  without info files (frames listed from `ImageSets/<split>.txt` and `velodyne/`).
"""
from __future__ import annotations

from typing import List

import numpy as np
from pcdet_trail.utils.errors import ConfigError


def check_label_ratio(ratio: float) -> float:
    ratio = float(ratio)
    if not 0.0 < ratio <= 1.0:
        raise ConfigError(f"DATA_CONFIG.LABEL_RATIO must be in (0, 1], got {ratio}")
    return ratio


def select_labeled_indices(num_frames: int, ratio: float, seed: int = 0) -> np.ndarray:
    """Sorted indices of the frames kept for a label ratio (deterministic, nested across ratios)."""
    ratio = check_label_ratio(ratio)
    if num_frames == 0:
        return np.zeros(0, dtype=np.int64)
    num_keep = min(num_frames, max(1, int(round(ratio * num_frames))))
    order = np.random.default_rng(int(seed)).permutation(num_frames)
    return np.sort(order[:num_keep])


def apply_label_ratio(infos: List[dict], dataset_cfg, training: bool, logger=None) -> List[dict]:
    """The kept subset of `infos` when LABEL_RATIO is set and we are training, else `infos`."""
    if not training or dataset_cfg.get("LABEL_RATIO", None) is None:
        return infos
    keep = select_labeled_indices(len(infos), dataset_cfg.LABEL_RATIO, dataset_cfg.get("LABEL_RATIO_SEED", 0))
    if logger is not None:
        logger.info("Label ratio %.3f (seed %d): %d of %d training frames kept"
                    % (dataset_cfg.LABEL_RATIO, dataset_cfg.get("LABEL_RATIO_SEED", 0), len(keep), len(infos)))
    return [infos[i] for i in keep]
