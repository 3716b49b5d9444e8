# DepthContrast pre-training at CPU size (pcdet_trail/peers/depth_contrast.py; facebookresearch/DepthContrast,
# configs/point_within_lidar_template.yaml, voxel-voxel only): the backbone of cfgs/kitti_models/second_tiny.yaml on
# the voxels and range of cfgs/trail_models/second_tiny_kitti.yaml (no labels), two views per sweep with the
# release's LiDAR augmentation (cuboid crop 0.5-1.0 of the extent, cuboid drop 0.2, y-flip, +-pi/4, x[0.95, 1.05]).
# The checkpoint's backbone_3d / backbone_2d load with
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
    # two augmentations of one sweep (pcdet_trail/trail/views.py); a scene's views are query and key
    TRAIL_VIEWS:
        SHARED_AUG: {FLIP_X: False, FLIP_Y: False, ROT_RANGE: [0.0, 0.0], SCALE_RANGE: [1.0, 1.0]}  # none shared
        # augment3d.py's LiDAR list per view: randomcuboidLidar (crop 0.5, randcrop 1.0, aspect 0.75; npoints 10000 of
        # the release's 50 000-point sweeps -> 3000 of these ~15 000), randomdrop 0.2, RandomFlipLidar (y -> -y),
        # RandomRotateLidar +-pi/4, RandomScaleLidar [0.95, 1.05]; nothing reserved beyond what both crops keep
        VIEW_AUG: {FLIP_X: True, FLIP_Y: False, ROT_RANGE: [-0.78539816, 0.78539816], SCALE_RANGE: [0.95, 1.05],
                   TRANSLATE_STD: [0.0, 0.0, 0.0], DROPOUT: 0.0, MAX_POINTS: null,
                   CUBOID_CROP: {RATIO: [0.5, 1.0], ASPECT: 0.75, MIN_POINTS: 3000, TRIES: 100}, CUBOID_DROP: 0.2}
        NUM_RESERVED: 0
        CENTRAL_RATIO: 0.8
        EGO_HALF_SIZE: 3.0
        GROUND: {ENABLED: True, DISTANCE_THRESHOLD: 0.2, MAX_TRIALS: 50, FIT_POINTS: 5000, MARK_RATIO: 0.7, SEED: 0}
        NUM_PROPOSALS: 16  # (the views' centres; DepthContrast does not use them)
        MAX_OVERLAP: 2048

MODEL:
    NAME: DepthContrastPretrain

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

    DEPTH_CONTRAST:
        TEMPERATURE: 0.1     # NCE_LOSS.TEMPERATURE
        # the release's queue (65 536) and momentum (0.999) are for 1000 epochs on 8 GPUs: a 400-step run makes
        # 400 keys, so the queue holds the last 256 of them and the key encoder follows the query's faster
        NUM_NEGATIVES: 256
        MOMENTUM: 0.99
        HIDDEN: 128          # mlp_dim [128, 128, 128] after the pooled C channels
        EMBED: 128           # NCE_LOSS.EMBEDDING_DIM
        SYMMETRIC: False     # the release: view 0's query against view 1's key only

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
