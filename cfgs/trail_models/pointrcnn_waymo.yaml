# TraIL-Det pre-training of the PointRCNN (PointNet2MSG) backbone on Waymo (no labels). The backbone blocks are those of
# cfgs/kitti_models/pointrcnn.yaml (Waymo -> KITTI: the first SA layer's input channels are cut to KITTI's, pcdet_trail/trail/transfer.py), under the same module names, so the checkpoint loads with
# `scripts/train.py --cfg_file cfgs/kitti_models/pointrcnn.yaml (Waymo -> KITTI: the first SA layer's input channels are cut to KITTI's, pcdet_trail/trail/transfer.py) --pretrained_model <ckpt>`.

CLASS_NAMES: ['Vehicle', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
    UNLABELED: True
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST: []
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: sample_points
          NUM_POINTS: {
            'train': 16384,
            'test': 16384
          }

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': False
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

MODEL:
    NAME: TrailPretrain

    BACKBONE_3D:
        NAME: PointNet2MSG
        SA_CONFIG:
            NPOINTS: [4096, 1024, 256, 64]
            RADIUS: [[0.1, 0.5], [0.5, 1.0], [1.0, 2.0], [2.0, 4.0]]
            NSAMPLE: [[16, 32], [16, 32], [16, 32], [16, 32]]
            MLPS: [[[16, 16, 32], [32, 32, 64]],
                   [[64, 64, 128], [64, 96, 128]],
                   [[128, 196, 256], [128, 196, 256]],
                   [[256, 256, 512], [256, 384, 512]]]
        FP_MLPS: [[128, 128], [256, 256], [512, 512], [512, 512]]

    TRAIL:
        NSAMPLE: 16
        RADIUS: 1.0
        NEIGHBOUR_POOL: 65536
        ENCODER: mae  # mae: the TraIL MAE (3 attention layers) | proposalcontrast: ProposalContrast's proposal encoder
        DESCRIPTOR:
            ENABLED: True          # False: ProposalContrast-style baseline (backbone features only)
            K: 7
            LEXSORT: True
            NORMALIZE: none        # none | proposal_max | radius
            RING_RESTRICTED: False # True: R-TraIL (neighbours of the same LiDAR ring)
            NUM_BEAMS: 64
            RESIZE: [16, 7]        # [NSAMPLE, width]
            CENTER_ROW: mean       # mean | first
            POINTS: cloud          # the TraIL over every point of the view within RADIUS (| pool | slots)
            NSAMPLE: 256           # ... the 256 nearest when the ball holds more (docs/cfg_reference.md)
            ROWS: rank             # how the TraIL rows meet the neighbour tokens (| point | tokens)
        # D_MODEL null = the width of P* (C + RESIZE[1]); ATTN_CHANNELS = Q/K/V width (ProposalContrast's encoder: C/4);
        # NUM_HEADS 1: multi-head off
        MAE: {D_MODEL: null, ATTN_CHANNELS: 128, NUM_LAYERS: 3, NUM_HEADS: 4, FFN_CHANNELS: null, DROPOUT: 0.0, RELATIVE_TO: input}
        HEAD: {HIDDEN: 256, EMBED: 128, NUM_PROTOTYPES: 128}
        LOSS: {ALPHA: 1.0, BETA: 0.005, TEMPERATURE: 0.1, EPSILON: 0.03, ITERATIONS: 3,
               ICS_TEMPERATURE: null, IPD_FORM: code}

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 4   # scenes (each gives 2 views: the backbone sees 8 clouds)
    NUM_EPOCHS: 50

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
