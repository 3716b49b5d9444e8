"""Datasets registry and `build_dataloader` (OpenPCDet's `pcdet.datasets`).

`__all__` is OpenPCDet's dict {`DATA_CONFIG.DATASET`: class}; `register` adds a class from outside the package
(`@register` or `@register('Name')`), as the model registries do.
"""
from __future__ import annotations

import itertools
import math
import warnings
from functools import partial
from pathlib import Path
from typing import Iterator, List, Optional, Sequence, Tuple, Union

import torch
from torch.utils.data import DataLoader, Sampler

# `python -m pcdet_trail.datasets.kitti.kitti_dataset create_kitti_infos ...` (OpenPCDet's command) runs a module
# this package has already imported below; runpy's "found in sys.modules" warning is harmless there.
warnings.filterwarnings("ignore", message=r"'pcdet_trail\.datasets\..*' found in sys\.modules",
                        category=RuntimeWarning)

from pcdet_trail.utils.errors import DatasetError  # noqa: E402
from ..utils import common_utils  # noqa: E402
from ..utils.registry import lookup, make_register  # noqa: E402
from .custom.custom_dataset import CustomDataset  # noqa: E402
from .dataset import DatasetTemplate  # noqa: E402
from .kitti.kitti_dataset import KittiDataset  # noqa: E402
from .waymo.waymo_dataset import WaymoDataset  # noqa: E402

__all__ = {
    "DatasetTemplate": DatasetTemplate,
    "KittiDataset": KittiDataset,
    "WaymoDataset": WaymoDataset,
    "CustomDataset": CustomDataset,
}

register = make_register(__all__, "DATA_CONFIG.DATASET")


class DistributedSampler(Sampler):
    """Rank `rank` of `num_replicas` gets indices rank, rank + W, ... of a (seeded, per-epoch) order.

    `pad=True` repeats the first indices so every rank has the same count (torch's behaviour, for
    training); `pad=False` (evaluation) gives every frame exactly once over all ranks, and
    `merge_ordered(per_rank_results)` restores dataset order from the per-rank result lists.
    """

    def __init__(self, dataset, num_replicas: Optional[int] = None, rank: Optional[int] = None,
                 shuffle: bool = True, seed: int = 0, pad: bool = True):
        if num_replicas is None or rank is None:
            dist_rank, dist_world = common_utils.get_dist_info()
            num_replicas = dist_world if num_replicas is None else num_replicas
            rank = dist_rank if rank is None else rank
        if not 0 <= rank < num_replicas:
            raise ValueError(f"DistributedSampler: rank {rank} is outside [0, {num_replicas})")
        self.dataset, self.num_replicas, self.rank = dataset, num_replicas, rank
        self.shuffle, self.seed, self.pad, self.epoch = shuffle, seed, pad, 0
        total = len(dataset)
        self.total_size = math.ceil(total / num_replicas) * num_replicas if pad else total
        self.num_samples = len(range(rank, self.total_size, num_replicas))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        if self.shuffle:
            generator = torch.Generator()
            generator.manual_seed(self.seed + self.epoch)
            indices = torch.randperm(len(self.dataset), generator=generator).tolist()
        else:
            indices = list(range(len(self.dataset)))
        if self.pad and len(indices) > 0:
            indices += (indices * math.ceil(self.total_size / len(indices)))[:self.total_size - len(indices)]
        return iter(indices[self.rank:self.total_size:self.num_replicas])

    def __len__(self) -> int:
        return self.num_samples

    @staticmethod
    def merge_ordered(per_rank_results: Sequence[List]) -> List:
        """Interleave per-rank result lists of an unpadded, unshuffled sampler back into dataset order."""
        merged = []
        for group in itertools.zip_longest(*per_rank_results, fillvalue=_MISSING):
            merged.extend(item for item in group if item is not _MISSING)
        return merged


_MISSING = object()


def build_dataloader(dataset_cfg, class_names: List[str], batch_size: int, dist: bool,
                     root_path: Optional[Union[str, Path]] = None, workers: int = 4, seed: Optional[int] = None,
                     logger=None, training: bool = True, merge_all_iters_to_one_epoch: bool = False,
                     total_epochs: int = 0) -> Tuple[DatasetTemplate, DataLoader, Optional[Sampler]]:
    """Build `DATASET` from the registry and its loader; `dist` uses a DistributedSampler (padded for
    training, unpadded for evaluation)."""
    dataset_cls = lookup(__all__, dataset_cfg.DATASET, "DATA_CONFIG.DATASET")
    dataset = dataset_cls(dataset_cfg=dataset_cfg, class_names=class_names, root_path=root_path,
                          training=training, logger=logger)
    if len(dataset) == 0:
        raise DatasetError(f"{dataset_cfg.DATASET} at {dataset.root_path} has no {dataset.mode} frames "
                           f"(missing info files? run the dataset's create_*_infos command)")
    if merge_all_iters_to_one_epoch:
        dataset.merge_all_iters_to_one_epoch(merge=True, epochs=total_epochs)
    sampler = None
    if dist:
        rank, world_size = common_utils.get_dist_info()
        sampler = DistributedSampler(dataset, world_size, rank, shuffle=training, pad=training,
                                     seed=seed if seed is not None else 0)
    dataloader = DataLoader(
        dataset, batch_size=batch_size, pin_memory=torch.cuda.is_available(), num_workers=workers,
        shuffle=(sampler is None) and training, collate_fn=dataset.collate_batch, drop_last=False,
        sampler=sampler, timeout=0, worker_init_fn=partial(common_utils.worker_init_fn, seed=seed))
    return dataset, dataloader, sampler
