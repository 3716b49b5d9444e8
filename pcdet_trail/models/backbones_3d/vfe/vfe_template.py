"""Base class of the voxel feature encoders (OpenPCDet's `VFETemplate`)."""
import abc

import torch.nn as nn


class VFETemplate(nn.Module, abc.ABC):
    """A VFE turns `batch_dict['voxels']` into `batch_dict['voxel_features']` of a fixed width."""

    def __init__(self, model_cfg, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg

    @abc.abstractmethod
    def get_output_feature_dim(self) -> int:
        """Width C of `voxel_features` (read by `Detector3DTemplate.build_vfe`)."""

    @abc.abstractmethod
    def forward(self, batch_dict: dict, **kwargs) -> dict:
        """Add `voxel_features` (num_voxels, C) to `batch_dict` and return it."""
