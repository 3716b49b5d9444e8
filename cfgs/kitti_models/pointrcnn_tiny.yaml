# PointRCNN at CPU size: OpenPCDet's kitti_models/pointrcnn.yaml with 4096 points per frame, a quarter of
# the set-abstraction centres, half the channel widths, and 128 points pooled per RoI.
# Same modules, same state_dict key names (only shapes are smaller).
# Used by benchmarks/overfit_point_detectors.py and the tests; a small model for CPU experiments.
_BASE_CONFIG_: cfgs/kitti_models/pointrcnn.yaml

DATA_CONFIG:
    DATA_PROCESSOR:
        -   NAME: mask_points_and_boxes_outside_range
            REMOVE_OUTSIDE_BOXES: True

        -   NAME: sample_points
            NUM_POINTS: {
                'train': 4096,
                'test': 4096
            }

        -   NAME: shuffle_points
            SHUFFLE_ENABLED: {
                'train': True,
                'test': False
            }

MODEL:
    BACKBONE_3D:
        NAME: PointNet2MSG
        SA_CONFIG:
            NPOINTS: [1024, 256, 64, 16]
            RADIUS: [[0.2, 0.8], [0.8, 1.6], [1.6, 3.2], [3.2, 6.4]]
            NSAMPLE: [[16, 32], [16, 32], [16, 32], [16, 32]]
            MLPS: [[[8, 8, 16], [16, 16, 32]],
                   [[32, 32, 64], [32, 48, 64]],
                   [[64, 96, 128], [64, 96, 128]],
                   [[128, 128, 256], [128, 192, 256]]]
        FP_MLPS: [[64, 64], [128, 128], [256, 256], [256, 256]]

    POINT_HEAD:
        CLS_FC: [128, 128]
        REG_FC: [128, 128]

    ROI_HEAD:
        ROI_POINT_POOL:
            POOL_EXTRA_WIDTH: [0.0, 0.0, 0.0]
            NUM_SAMPLED_POINTS: 128
            DEPTH_NORMALIZER: 70.0

        XYZ_UP_LAYER: [64, 64]  # the last width must equal the backbone's FP_MLPS[0][-1]
        CLS_FC: [128, 128]
        REG_FC: [128, 128]

        SA_CONFIG:
            NPOINTS: [32, 8, -1]
            RADIUS: [0.4, 0.8, 100]
            NSAMPLE: [16, 16, 16]
            MLPS: [[64, 64, 64],
                   [64, 64, 128],
                   [128, 128, 256]]

        NMS_CONFIG:
            TRAIN:
                NMS_TYPE: nms_gpu
                MULTI_CLASSES_NMS: False
                NMS_PRE_MAXSIZE: 4096
                NMS_POST_MAXSIZE: 128
                NMS_THRESH: 0.8
            TEST:
                NMS_TYPE: nms_gpu
                MULTI_CLASSES_NMS: False
                NMS_PRE_MAXSIZE: 4096
                NMS_POST_MAXSIZE: 50
                NMS_THRESH: 0.85

        TARGET_CONFIG:
            ROI_PER_IMAGE: 64

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 40
