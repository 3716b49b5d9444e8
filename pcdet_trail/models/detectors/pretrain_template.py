"""`PretrainTemplate`: what every self-supervised pre-training "detector" shares (TraIL-Det and its peers).

It builds only a fine-tuning detector's backbone chain, under OpenPCDet's module names (`vfe`, `backbone_3d`,
`map_to_bev_module`, `backbone_2d`), so its checkpoint is an ordinary OpenPCDet checkpoint whose backbone keys load
into SECONDNet / PVRCNN / CenterPoint / PartA2Net (voxel chain) or PointRCNN (`BACKBONE_3D: PointNet2MSG` alone)
with `--pretrained_model`; the pretext's own modules are skipped there (`pcdet_trail/trail/transfer.py`). It has no
predictions (`has_predictions = False`): a training run ends without the after-training evaluation, and `forward`
returns the loss in eval mode too.
"""
from __future__ import annotations

import torch

from pcdet_trail.trail.bev_sampling import bev_bilinear_sample, bev_stride, point_feature_interpolate
from pcdet_trail.utils.errors import ConfigError

from .detector3d_template import Detector3DTemplate

HEAD_KEYS = ("DENSE_HEAD", "POINT_HEAD", "ROI_HEAD", "PFE")


class PretrainTemplate(Detector3DTemplate):
    """The backbone chain of a detector cfg, no heads; subclasses add the pretext and its loss."""

    has_predictions = False

    def __init__(self, model_cfg, num_class: int, dataset):
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        name = type(self).__name__
        for key in HEAD_KEYS:
            if model_cfg.get(key, None) is not None:
                raise ConfigError(f"MODEL.{key}: {name} builds only the backbone chain (VFE, BACKBONE_3D, "
                                  f"MAP_TO_BEV, BACKBONE_2D); remove {key} from the pre-training cfg")
        self.module_topology = ["vfe", "backbone_3d", "map_to_bev_module", "backbone_2d"]
        self.module_list = self.build_networks()
        self.uses_bev = self.backbone_2d is not None or self.map_to_bev_module is not None
        self._generator = None

    @staticmethod
    def pretext_block(model_cfg, name: str, known: set) -> dict:
        """`MODEL.<name>` as a dict (empty when absent); an unknown key is a one-line ConfigError."""
        block = dict(model_cfg.get(name, None) or {})
        unknown = sorted(set(block) - set(known))
        if unknown:
            raise ConfigError(f"MODEL.{name}: unknown key(s) {unknown}; known: {', '.join(sorted(known))}")
        return block

    def pretext_generator(self) -> torch.Generator:
        """The CPU generator of the pretext's own draws (masks, samples), seeded once from torch's global seed
        (`scripts/train.py --seed`) on first use, so a run is repeatable and the draws do not move torch's stream."""
        if self._generator is None:
            self._generator = torch.Generator().manual_seed(int(torch.randint(0, 2 ** 31 - 1, (1,)).item()))
        return self._generator

    def backbone_channels(self) -> int:
        """C of `spatial_features_2d` (OpenPCDet's `num_bev_features`) or of `point_features`."""
        if self.backbone_2d is not None:
            return int(self.backbone_2d.num_bev_features)
        if self.map_to_bev_module is not None:
            return int(self.map_to_bev_module.num_bev_features)
        if self.backbone_3d is None:
            raise ConfigError(f"MODEL.BACKBONE_3D: {type(self).__name__} needs a backbone (voxel chain or "
                              f"PointNet2MSG)")
        return int(self.backbone_3d.num_point_features)

    def run_backbone(self, batch_dict: dict) -> dict:
        for cur_module in self.module_list:
            batch_dict = cur_module(batch_dict)
        return batch_dict

    def sample_features(self, batch_dict: dict, xyz: torch.Tensor) -> torch.Tensor:
        """Backbone features at xyz (B, Q, 3) -> (B, Q, C): bilinear on the BEV map, or 3-NN interpolation of the
        point features."""
        if self.uses_bev:
            key = "spatial_features_2d" if "spatial_features_2d" in batch_dict else "spatial_features"
            features = batch_dict[key]  # (B, C, H, W)
            stride = bev_stride(self.dataset.grid_size[0], features.shape[-1])
            return bev_bilinear_sample(features, xyz, self.dataset.point_cloud_range, self.dataset.voxel_size, stride)
        return point_feature_interpolate(batch_dict["point_coords"], batch_dict["point_features"], xyz)
