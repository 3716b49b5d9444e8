# Occupancy-MAE pre-training at CPU size (pcdet_trail/peers/occupancy_mae.py; chaytonmin/Occupancy-MAE,
# tools/cfgs/kitti_models/voxel_mae_kitti.yaml): the 3D backbone of cfgs/kitti_models/second_tiny.yaml (same module
# names and shapes) on the same 0.1 m voxels and +-25.6 m range as cfgs/trail_models/second_tiny_kitti.yaml, no
# labels. As in the release only VFE + BACKBONE_3D are trained (no MAP_TO_BEV / BACKBONE_2D): the checkpoint's
# backbone_3d loads with `scripts/train.py --cfg_file cfgs/kitti_models/second_tiny.yaml --pretrained_model <ckpt>`.

CLASS_NAMES: ['Car', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/kitti_dataset.yaml
    UNLABELED: True
    FOV_POINTS_ONLY: True
    POINT_CLOUD_RANGE: [-25.6, -25.6, -3, 25.6, 25.6, 1]
    # the release's augmentation without gt_sampling (which reads labelled boxes): flip, +-pi/4, x[0.95, 1.05]
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST:
            - NAME: random_world_flip
              ALONG_AXIS_LIST: ['x']

            - NAME: random_world_rotation
              WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]

            - NAME: random_world_scaling
              WORLD_SCALE_RANGE: [0.95, 1.05]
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
    NAME: OccupancyMAEPretrain

    VFE:
        NAME: MeanVFE

    BACKBONE_3D:
        NAME: VoxelBackBone8x

    OCCUPANCY_MAE:
        # masked ratio per BEV-distance bucket = RATIO + RATIO_OFFSETS[i]: 0.5 within 30 m, 0.3 beyond (the release's
        # MASKED_RATIO 0.5 and +0.2 kept beyond 30 / 50); DISTANCE voxel_index: the release's index-unit buckets
        MASK: {RATIO: 0.5, DISTANCE_BANDS: [30, 50], RATIO_OFFSETS: [0.0, -0.2, -0.2], DISTANCE: metres}
        DECODER_CHANNELS: [32, 8]
        POS_WEIGHT: 1.0  # the release's unweighted BCE over the whole grid
        TARGET_STRIDE: 1  # the occupancy of every voxel (the release); 2: of 2x2x2-voxel cells (8x fewer)

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 1
    NUM_EPOCHS: 2

    OPTIMIZER: adam_onecycle
    LR: 0.003
    WEIGHT_DECAY: 0.01
    MOMENTUM: 0.9

    MOMS: [0.95, 0.85]
    PCT_START: 0.4
    DIV_FACTOR: 10
    DECAY_STEP_LIST: [35, 45]
    LR_DECAY: 0.1
    LR_CLIP: 0.0000001

    LR_WARMUP: False
    WARMUP_EPOCH: 1

    GRAD_NORM_CLIP: 10
