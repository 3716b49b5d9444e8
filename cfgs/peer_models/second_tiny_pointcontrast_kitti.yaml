# PointContrast pre-training at CPU size (pcdet_trail/peers/point_contrast.py; facebookresearch/PointContrast,
# pretrain/pointcontrast/config/defaults.yaml): the backbone of cfgs/kitti_models/second_tiny.yaml on the voxels,
# range and paired views of cfgs/trail_models/second_tiny_kitti.yaml (no labels), each view with the release's
# random rotation (rotation_range 360, no scaling). The checkpoint's backbone_3d / backbone_2d load with
# `scripts/train.py --cfg_file cfgs/kitti_models/second_tiny.yaml --pretrained_model <ckpt>`.

CLASS_NAMES: ['Car', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/kitti_dataset.yaml
    UNLABELED: True
    FOV_POINTS_ONLY: True
    POINT_CLOUD_RANGE: [-25.6, -25.6, -3, 25.6, 25.6, 1]
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST: []  # TRAIL_VIEWS augments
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
    # two views of one sweep that know each point's index in it (pcdet_trail/trail/views.py): the matches
    TRAIL_VIEWS:
        SHARED_AUG: {FLIP_X: True, FLIP_Y: True, ROT_RANGE: [-0.3925, 0.3925], SCALE_RANGE: [0.95, 1.05]}
        # the release's per-view change: a random rotation about z (sample_random_trans, rotation_range 360), no
        # scaling (use_random_scale False), nothing dropped
        VIEW_AUG: {FLIP_X: False, FLIP_Y: False, ROT_RANGE: [-3.14159265, 3.14159265], SCALE_RANGE: [1.0, 1.0],
                   TRANSLATE_STD: [0.0, 0.0, 0.0], DROPOUT: 0.0, MAX_POINTS: null}
        NUM_RESERVED: 3000
        CENTRAL_RATIO: 0.8
        EGO_HALF_SIZE: 3.0
        GROUND: {ENABLED: True, DISTANCE_THRESHOLD: 0.2, MAX_TRIALS: 50, FIT_POINTS: 5000, MARK_RATIO: 0.7, SEED: 0}
        NUM_PROPOSALS: 128  # (the views' centres; PointContrast does not use them)
        MAX_OVERLAP: 2048

MODEL:
    NAME: PointContrastPretrain

    VFE:
        NAME: MeanVFE

    BACKBONE_3D:
        NAME: VoxelBackBone8x

    MAP_TO_BEV:
        NAME: HeightCompression
        NUM_BEV_FEATURES: 256

    BACKBONE_2D:  # cfgs/kitti_models/second_tiny.yaml's
        NAME: BaseBEVBackbone
        LAYER_NUMS: [2, 2]
        LAYER_STRIDES: [1, 2]
        NUM_FILTERS: [64, 128]
        UPSAMPLE_STRIDES: [1, 2]
        NUM_UPSAMPLE_FILTERS: [128, 128]

    POINT_CONTRAST:
        NUM_POS: 1024        # matched pairs per scene (num_pos_per_batch)
        NUM_NEGATIVES: 256   # candidates per view and scene (num_hn_samples_per_batch)
        POS_MARGIN: 0.1      # pos_thresh, on the squared feature distance
        NEG_MARGIN: 1.4      # neg_thresh, on the feature distance
        OUT_CHANNELS: 32     # model_n_out

OPTIMIZATION:  # as cfgs/trail_models/second_tiny_kitti.yaml (one schedule for every pre-training compared)
    BATCH_SIZE_PER_GPU: 1
    NUM_EPOCHS: 2

    OPTIMIZER: adam_onecycle
    LR: 0.003
    WEIGHT_DECAY: 0.01
    MOMENTUM: 0.9

    MOMS: [0.95, 0.85]
    PCT_START: 0.1
    DIV_FACTOR: 10
    DECAY_STEP_LIST: [35, 45]
    LR_DECAY: 0.1
    LR_CLIP: 0.0000001

    LR_WARMUP: False
    WARMUP_EPOCH: 1

    GRAD_NORM_CLIP: 35
