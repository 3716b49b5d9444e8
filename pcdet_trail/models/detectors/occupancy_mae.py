"""`OccupancyMAEPretrain`: Occupancy-MAE's masked-occupancy pre-training of a voxel backbone
(`pcdet_trail/peers/occupancy_mae.py` has the method, its release and where this departs from it).

`MODEL.OCCUPANCY_MAE` keys (defaults):

    MASK: {RATIO 0.5, DISTANCE_BANDS [30, 50], RATIO_OFFSETS [0.0, -0.2, -0.2], DISTANCE metres (| voxel_index)}
    DECODER_CHANNELS [32, 8]
    POS_WEIGHT 1.0 (the release's unweighted BCE; > 1 weighs the occupied cells)
    TARGET_STRIDE 1 (the occupancy of every voxel, as the release | 2 / 4: of 2³ / 4³-voxel cells, 8× / 64× fewer
                  cells for CPU-size runs)

Forward: VFE -> range-aware voxel masking (the masked voxels leave the sparse input) -> BACKBONE_3D on the kept
voxels -> dense decoder -> occupancy logits of the whole grid -> BCE against the unmasked voxels. Like the release
(`detector3d_template_voxel_mae.py`: `module_topology = ['vfe', 'backbone_3d']`) a cfg without MAP_TO_BEV /
BACKBONE_2D trains the 3D backbone alone; with them they are built and exported but receive no gradient.
"""
from __future__ import annotations

from pcdet_trail.peers.occupancy_mae import (MaskConfig, OccupancyDecoder, cells, occupancy_loss, occupancy_target,
                                             range_aware_keep, voxel_distances)
from pcdet_trail.utils.errors import ConfigError

from .pretrain_template import PretrainTemplate

_KEYS = {"MASK", "DECODER_CHANNELS", "POS_WEIGHT", "TARGET_STRIDE"}


class OccupancyMAEPretrain(PretrainTemplate):
    """Masked voxels in, the grid's occupancy out; training returns ({'loss'}, tb_dict, disp_dict)."""

    def __init__(self, model_cfg, num_class: int, dataset):
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        block = self.pretext_block(model_cfg, "OCCUPANCY_MAE", _KEYS)
        if self.backbone_3d is None or not hasattr(self.backbone_3d, "sparse_shape"):
            raise ConfigError("MODEL.BACKBONE_3D: OccupancyMAEPretrain needs a sparse voxel backbone (e.g. "
                              "VoxelBackBone8x) whose encoded_spconv_tensor it decodes")
        self.mask_cfg = MaskConfig.from_cfg(dict(block.get("MASK", None) or {}), "MODEL.OCCUPANCY_MAE.MASK")
        self.pos_weight = float(block.get("POS_WEIGHT", 1.0))
        self.target_stride = int(block.get("TARGET_STRIDE", 1))
        sparse_shape = [int(s) for s in self.backbone_3d.sparse_shape]  # [Z + 1, Y, X], the backbone's input grid
        voxels_dhw = [int(self.dataset.grid_size[2]), sparse_shape[1], sparse_shape[2]]
        self.grid_dhw = [-(-g // self.target_stride) for g in voxels_dhw]  # cells of the target
        depth_in = self.encoded_depth = self._encoded_depth(sparse_shape[0])
        self.occupancy_decoder = OccupancyDecoder(int(self.backbone_3d.num_point_features), depth_in, self.grid_dhw,
                                                  tuple(int(c) for c in block.get("DECODER_CHANNELS", (32, 8))),
                                                  self.target_stride)

    @staticmethod
    def _encoded_depth(depth: int) -> int:
        """Depth of VoxelBackBone8x's output for an input depth: conv2 / conv3 (kernel 3, stride 2, padding 1),
        conv4 (z padding 0), conv_out ((3, 1, 1), stride 2, no padding): 41 -> 21 -> 11 -> 5 -> 2 for KITTI."""
        for _ in range(2):
            depth = (depth + 2 - 3) // 2 + 1
        depth = (depth - 3) // 2 + 1
        return (depth - 3) // 2 + 1

    def mask_voxels(self, batch_dict: dict) -> dict:
        """Drops the masked voxels from `voxel_features` / `voxel_coords`; the unmasked coords stay under
        `occupancy_voxel_coords`, the masked ones under `occupancy_masked_coords`."""
        coords = batch_dict["voxel_coords"]
        distances = voxel_distances(coords, self.dataset.voxel_size, self.dataset.point_cloud_range,
                                    self.mask_cfg.distance)
        keep = range_aware_keep(distances.cpu(), coords[:, 0].long().cpu(), self.mask_cfg,
                                self.pretext_generator())
        keep = keep.to(coords.device)
        if not bool(keep.any()):
            raise ValueError("OccupancyMAEPretrain: every voxel of the batch was masked; lower "
                             "MODEL.OCCUPANCY_MAE.MASK.RATIO")
        batch_dict["occupancy_voxel_coords"] = coords
        batch_dict["occupancy_masked_coords"] = coords[~keep]
        batch_dict["voxel_features"] = batch_dict["voxel_features"][keep]
        batch_dict["voxel_coords"] = coords[keep]
        return batch_dict

    def forward(self, batch_dict: dict):
        batch_dict = self.vfe(batch_dict)
        batch_dict = self.mask_voxels(batch_dict)
        batch_dict = self.backbone_3d(batch_dict)
        encoded = batch_dict["encoded_spconv_tensor"].dense()  # (B, C, D', H', W')
        if encoded.shape[2] != self.encoded_depth:
            raise ValueError(f"OccupancyMAEPretrain: BACKBONE_3D gave depth {encoded.shape[2]}, expected "
                             f"{self.encoded_depth} (VoxelBackBone8x's layout)")
        logits = self.occupancy_decoder(encoded)  # (B, D, H, W)
        target = occupancy_target(batch_dict["occupancy_voxel_coords"], batch_dict["batch_size"], self.grid_dhw,
                                  self.target_stride)
        coords = cells(batch_dict["occupancy_masked_coords"], self.target_stride)
        loss, tb_dict = occupancy_loss(logits, target, coords, self.pos_weight)
        tb_dict["loss_occupancy"] = loss.item()
        tb_dict["occ_kept_voxels"] = float(batch_dict["voxel_coords"].shape[0])
        return {"loss": loss}, tb_dict, {}
