# Voxel R-CNN with DynMeanVFE and a CenterHead RPN at CPU size: OpenPCDet's
# waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml with 0.4 m dynamic voxels, the CenterHead map
# upsampled to stride 4 (96 x 96 cells of 1.6 m, as centerpoint_tiny.yaml), slimmer BEV backbone / heads
# (32-wide pooling MLPs, 4^3 grid points per RoI), at most 100 proposals per frame. The range is widened to
# +-76.8 m so the stride-8 map (48 x 48) halves evenly. Same modules, same state_dict key names (only some
# shapes are smaller). Used by the tests, benchmarks/overfit_voxel_rcnn.py and CPU experiments.
_BASE_CONFIG_: cfgs/waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml

DATA_CONFIG:
    POINT_CLOUD_RANGE: [-76.8, -76.8, -2, 76.8, 76.8, 4]
    DATA_PROCESSOR:
        -   NAME: mask_points_and_boxes_outside_range
            REMOVE_OUTSIDE_BOXES: True
            STRICT_MASK: True

        -   NAME: shuffle_points
            SHUFFLE_ENABLED: {
                'train': True,
                'test': False
            }

        -   NAME: transform_points_to_voxels_placeholder
            VOXEL_SIZE: [ 0.4, 0.4, 0.15 ]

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
        POST_PROCESSING:
            SCORE_THRESH: 0.1
            POST_CENTER_LIMIT_RANGE: [-76.8, -76.8, -2, 76.8, 76.8, 4]
            MAX_OBJ_PER_SAMPLE: 500
            NMS_CONFIG:
                NMS_TYPE: nms_gpu
                NMS_THRESH: 0.7
                NMS_PRE_MAXSIZE: 1024
                NMS_POST_MAXSIZE: 100

    ROI_HEAD:
        SHARED_FC: [128, 128]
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
        ROI_GRID_POOL:
            GRID_SIZE: 4
            POOL_LAYERS:
                x_conv2:
                    MLPS: [[32, 32]]
                x_conv3:
                    MLPS: [[32, 32]]
                x_conv4:
                    MLPS: [[32, 32]]
        TARGET_CONFIG:
            ROI_PER_IMAGE: 64

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 40
