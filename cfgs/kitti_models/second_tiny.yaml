# SECOND at CPU size: OpenPCDet's kitti_models/second.yaml with 0.1 m voxels (BEV 100 x 88, 52800 anchors)
# and a slimmer BEV backbone. Same modules, same state_dict key names (only some shapes are smaller).
# Used by benchmarks/overfit_voxel_detectors.py; a small model for CPU experiments.
_BASE_CONFIG_: cfgs/kitti_models/second.yaml

DATA_CONFIG:
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': False
          }

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.1, 0.1, 0.1]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {
            'train': 16000,
            'test': 40000
          }

MODEL:
    BACKBONE_2D:
        NAME: BaseBEVBackbone
        LAYER_NUMS: [2, 2]
        LAYER_STRIDES: [1, 2]
        NUM_FILTERS: [64, 128]
        UPSAMPLE_STRIDES: [1, 2]
        NUM_UPSAMPLE_FILTERS: [128, 128]

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 40
