# CenterPoint at CPU size: OpenPCDet's waymo_models/centerpoint.yaml with 0.4 m voxels, the BEV map
# upsampled to stride 4 (96 x 96 cells of 1.6 m), a slimmer BEV backbone and shared conv. Same modules,
# same state_dict key names (some shapes smaller). The range is widened to +-76.8 m so the stride-8 map
# (48 x 48) halves evenly. Used by benchmarks/overfit_voxel_detectors.py; a small model for CPU experiments.
_BASE_CONFIG_: cfgs/waymo_models/centerpoint.yaml

DATA_CONFIG:
    POINT_CLOUD_RANGE: [-76.8, -76.8, -2, 76.8, 76.8, 4]
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': False
          }

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.4, 0.4, 0.15]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {
            'train': 60000,
            'test': 60000
          }

MODEL:
    BACKBONE_2D:
        NAME: BaseBEVBackbone
        LAYER_NUMS: [2, 2]
        LAYER_STRIDES: [1, 2]
        NUM_FILTERS: [64, 128]
        UPSAMPLE_STRIDES: [2, 4]
        NUM_UPSAMPLE_FILTERS: [128, 128]

    DENSE_HEAD:
        SHARED_CONV_CHANNEL: 32
        TARGET_ASSIGNER_CONFIG:
            FEATURE_MAP_STRIDE: 4

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 40
