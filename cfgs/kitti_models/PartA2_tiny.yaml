# Part-A2 at CPU size: OpenPCDet's kitti_models/PartA2.yaml with 0.1 m voxels (BEV 100 x 88), a slimmer BEV
# backbone and RoI head (6^3 RoI-aware voxels of 64 features, 128-wide FC stacks) and fewer RoIs. Same modules,
# same state_dict key names (only some shapes are smaller). Used by the tests, benchmarks/overfit_parta2.py
# and CPU experiments.
_BASE_CONFIG_: cfgs/kitti_models/PartA2.yaml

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

    ROI_HEAD:
        SHARED_FC: [128, 128, 128]
        CLS_FC: [128, 128]
        REG_FC: [128, 128]
        NMS_CONFIG:
            TRAIN:
                NMS_TYPE: nms_gpu
                MULTI_CLASSES_NMS: False
                NMS_PRE_MAXSIZE: 2048
                NMS_POST_MAXSIZE: 128
                NMS_THRESH: 0.8
            TEST:
                NMS_TYPE: nms_gpu
                MULTI_CLASSES_NMS: False
                NMS_PRE_MAXSIZE: 1024
                NMS_POST_MAXSIZE: 100
                NMS_THRESH: 0.7
        ROI_AWARE_POOL:
            POOL_SIZE: 6
            NUM_FEATURES: 64
            MAX_POINTS_PER_VOXEL: 128
        TARGET_CONFIG:
            ROI_PER_IMAGE: 64

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 40
