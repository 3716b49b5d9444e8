# TraIL-Det pre-training on Waymo (no labels) of the second backbone that is fine-tuned on KITTI:
# `scripts/train.py --cfg_file cfgs/kitti_models/second.yaml --pretrained_model <ckpt>` takes every backbone tensor.
# The model is cfgs/trail_models/second_kitti.yaml's; the data are Waymo's, aligned to KITTI's LiDAR frame by
# cfgs/dataset_configs/waymo_to_kitti_dataset.yaml (road height, point features, intensity: the rules are there).
# The in-domain route is cfgs/trail_models/second_kitti.yaml on unlabelled KITTI frames.

_BASE_CONFIG_: cfgs/trail_models/second_kitti.yaml

CLASS_NAMES: ['Vehicle', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_to_kitti_dataset.yaml  # SHIFT_COOR, 4 features, KITTI's z range
    UNLABELED: True          # labels are never read
    SAMPLED_INTERVAL: {'train': 1, 'test': 1}   # every frame (the fine-tuning cfgs of Waymo: 5)
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST: []
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': False
          }

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.05, 0.05, 0.1]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {
            'train': 60000,
            'test': 60000
          }

    # two paired views per frame (pcdet_trail/trail/views.py); replaces DATA_AUGMENTOR in pre-training
    TRAIL_VIEWS:
        SHARED_AUG: {FLIP_X: True, FLIP_Y: True, ROT_RANGE: [-0.3925, 0.3925], SCALE_RANGE: [0.95, 1.05]}
        # per view: a shift only. The paper's views (FLIP_X / FLIP_Y True, ROT_RANGE [-3.14159265, 3.14159265],
        # SCALE_RANGE [0.5, 1.5]) cost 6.3 moderate mAP at 20 % of the labels against these (BENCHMARKS.md)
        VIEW_AUG: {FLIP_X: False, FLIP_Y: False, ROT_RANGE: [0.0, 0.0], SCALE_RANGE: [1.0, 1.0],
                   TRANSLATE_STD: [2.0, 2.0, 0.2], DROPOUT: 0.1, MAX_POINTS: 120000}
        NUM_RESERVED: 18000
        CENTRAL_RATIO: 0.8
        EGO_HALF_SIZE: 3.0
        GROUND: {ENABLED: True, DISTANCE_THRESHOLD: 0.2, MAX_TRIALS: 100, FIT_POINTS: 20000, MARK_RATIO: 0.7, SEED: 0}
        NUM_PROPOSALS: 2048
        MAX_OVERLAP: 16384
