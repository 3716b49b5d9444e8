# A two-stage CenterPoint on KITTI at CPU size (ours: OpenPCDet ships the two-stage CenterPoint for Waymo only,
# waymo_models/pv_rcnn_with_centerhead_rpn.yaml): cfgs/kitti_models/pv_rcnn_tiny.yaml (same backbone chain, PFE,
# point head and PV-RCNN RoI head as OpenPCDet's kitti_models/pv_rcnn.yaml, slimmer) with that Waymo cfg's
# CenterHead as the first stage, for KITTI's three classes on the stride-8 BEV map. Used by the label-efficiency
# driver (`--detectors centerpoint_2stage`: SECOND-tiny's pre-training fits its backbone_3d and backbone_2d) and the
# tests. The anchor keys pv_rcnn.yaml's DENSE_HEAD brings along (ANCHOR_GENERATOR_CONFIG, ...) merge in and are not
# read by CenterHead (OpenPCDet's cfg merge has no way to drop a key).
_BASE_CONFIG_: cfgs/kitti_models/pv_rcnn_tiny.yaml

MODEL:
    DENSE_HEAD:
        NAME: CenterHead
        CLASS_AGNOSTIC: False

        CLASS_NAMES_EACH_HEAD: [
            ['Car', 'Pedestrian', 'Cyclist']
        ]

        SHARED_CONV_CHANNEL: 32
        USE_BIAS_BEFORE_NORM: True
        NUM_HM_CONV: 2
        SEPARATE_HEAD_CFG:
            HEAD_ORDER: ['center', 'center_z', 'dim', 'rot']
            HEAD_DICT: {
                'center': {'out_channels': 2, 'num_conv': 2},
                'center_z': {'out_channels': 1, 'num_conv': 2},
                'dim': {'out_channels': 3, 'num_conv': 2},
                'rot': {'out_channels': 2, 'num_conv': 2},
            }

        TARGET_ASSIGNER_CONFIG:
            FEATURE_MAP_STRIDE: 8
            NUM_MAX_OBJS: 500
            GAUSSIAN_OVERLAP: 0.1
            MIN_RADIUS: 2

        LOSS_CONFIG:
            LOSS_WEIGHTS: {
                'cls_weight': 1.0,
                'loc_weight': 2.0,
                'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
            }

        POST_PROCESSING:
            SCORE_THRESH: 0.1
            POST_CENTER_LIMIT_RANGE: [0, -40, -3, 70.4, 40, 1]
            MAX_OBJ_PER_SAMPLE: 500
            NMS_CONFIG:
                NMS_TYPE: nms_gpu
                NMS_THRESH: 0.7
                NMS_PRE_MAXSIZE: 1024
                NMS_POST_MAXSIZE: 100
