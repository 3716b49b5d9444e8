# TraIL-Det pre-training at CPU size: the PointNet2MSG backbone of cfgs/kitti_models/pointrcnn_tiny.yaml (4096 points
# per view, a quarter of the set-abstraction centres, half the widths; same module names and shapes), 256 proposals
# and a small MAE / D&S head. Used by the label-efficiency benchmark (benchmarks/label_efficiency.py) and the tests.
# The checkpoint loads with
# `scripts/train.py --cfg_file cfgs/kitti_models/pointrcnn_tiny.yaml --pretrained_model <ckpt>`.
_BASE_CONFIG_: cfgs/trail_models/pointrcnn_kitti.yaml

DATA_CONFIG:
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: sample_points
          NUM_POINTS: {
            'train': 4096,
            'test': 4096
          }

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': False
          }
    TRAIL_VIEWS:
        SHARED_AUG: {FLIP_X: True, FLIP_Y: True, ROT_RANGE: [-0.3925, 0.3925], SCALE_RANGE: [0.95, 1.05]}
        # per view: a shift only. The paper's views (FLIP_X / FLIP_Y True, ROT_RANGE [-3.14159265, 3.14159265],
        # SCALE_RANGE [0.5, 1.5]) cost 6.3 moderate mAP at 20 % of the labels against these (BENCHMARKS.md)
        VIEW_AUG: {FLIP_X: False, FLIP_Y: False, ROT_RANGE: [0.0, 0.0], SCALE_RANGE: [1.0, 1.0],
                   TRANSLATE_STD: [2.0, 2.0, 0.2], DROPOUT: 0.1, MAX_POINTS: 30000}
        NUM_RESERVED: 3000
        CENTRAL_RATIO: 0.8
        EGO_HALF_SIZE: 3.0
        GROUND: {ENABLED: True, DISTANCE_THRESHOLD: 0.2, MAX_TRIALS: 50, FIT_POINTS: 5000, MARK_RATIO: 0.7, SEED: 0}
        NUM_PROPOSALS: 256
        MAX_OVERLAP: 4096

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

    TRAIL:
        NEIGHBOUR_POOL: 8192
        ENCODER: mae  # mae: the TraIL MAE (3 attention layers) | proposalcontrast: ProposalContrast's proposal encoder
        MAE: {D_MODEL: null, ATTN_CHANNELS: 32, NUM_LAYERS: 3, NUM_HEADS: 4, FFN_CHANNELS: null, DROPOUT: 0.0, RELATIVE_TO: input}
        HEAD: {HIDDEN: 64, EMBED: 32, NUM_PROTOTYPES: 16}

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 10
