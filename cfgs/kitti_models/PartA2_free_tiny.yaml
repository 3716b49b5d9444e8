# Anchor-free Part-A2 at CPU size: OpenPCDet's kitti_models/PartA2_free.yaml with 0.1 m voxels, 64-wide point
# head FC stacks, a slimmer RoI head (6^3 RoI-aware voxels of 64 features, 128-wide FC stacks) and 64 sampled
# RoIs per frame. Same modules, same state_dict key names (only some shapes are smaller). The proposal NMS stays
# OpenPCDet's (9000 -> 512 / 100 at IoU 0.8 / 0.85): with point-wise proposals many near-duplicates of the cars
# with the most points survive an 0.85 NMS, so fewer kept proposals miss the other objects.
_BASE_CONFIG_: cfgs/kitti_models/PartA2_free.yaml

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
    POINT_HEAD:
        CLS_FC: [64, 64]
        PART_FC: [64, 64]
        REG_FC: [64, 64]

    ROI_HEAD:
        SHARED_FC: [128, 128, 128]
        CLS_FC: [128, 128]
        REG_FC: [128, 128]
        ROI_AWARE_POOL:
            POOL_SIZE: 6
            NUM_FEATURES: 64
            MAX_POINTS_PER_VOXEL: 128
        TARGET_CONFIG:
            ROI_PER_IMAGE: 64

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 40
