# TraIL-Det pre-training at CPU size (tests, quick experiments): the backbone of cfgs/kitti_models/second_tiny.yaml
# (slim BEV backbone; same module names and shapes), its 0.1 m voxels (at most 16000 per view) over a +-25.6 m
# square range, 128 proposals, a small MAE / D&S head, per-view yaw / scale that keep the boxes' axis (no flips,
# +-pi/4, x[0.8, 1.25]) and the TraIL in scene metres, standardised (the pretext screen's `mild_scene_bn`: the
# descriptor and the backbone both used, BENCHMARKS.md). This is the cfg of the campaign's `trail` init and of the
# label-efficiency benchmark's in-domain pre-training with `--views heading_kept`; the model zoo entry
# model_zoo/second_tiny_trail_sim_kitti.pth.xz was made from its shift-only version of 2026-12-22
# (`bash scripts/quickstart.sh` with QUICKSTART_PRETRAIN=1 runs this one).
# The checkpoint loads with `scripts/train.py --cfg_file cfgs/kitti_models/second_tiny.yaml --pretrained_model <ckpt>`.
_BASE_CONFIG_: cfgs/trail_models/second_kitti.yaml

DATA_CONFIG:
    FOV_POINTS_ONLY: True  # the camera's field of view, as fine-tuning sees it (and as the model zoo entry was made)
    POINT_CLOUD_RANGE: [-25.6, -25.6, -3, 25.6, 25.6, 1]
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': False
          }

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.1, 0.1, 0.1]  # second_tiny.yaml's: the filters learn at the scale they are fine-tuned at
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {
            'train': 16000,
            'test': 40000
          }
    TRAIL_VIEWS:
        SHARED_AUG: {FLIP_X: True, FLIP_Y: True, ROT_RANGE: [-0.3925, 0.3925], SCALE_RANGE: [0.95, 1.05]}
        # per view (since 2026-12-24, evening): yaw within +-pi/4 and x[0.8, 1.25], no flips, dropout 0.1 (the screen's
        # `mild_scene_bn`). ProposalContrast's released flips + any yaw (campaign init `trail_pc_views`, shipped here
        # that afternoon) passed the same health checks but erased the boxes' axis from the features (probe axis R²
        # -0.38) and fine-tuned 13 mAP below scratch on protocol v2 (BENCHMARKS.md). Before: a shift only
        # (TRANSLATE_STD [2.0, 2.0, 0.2]), solved by the backbone alone
        VIEW_AUG: {FLIP_X: False, FLIP_Y: False, ROT_RANGE: [-0.78539816, 0.78539816], SCALE_RANGE: [0.8, 1.25],
                   TRANSLATE_STD: [0.0, 0.0, 0.0], DROPOUT: 0.1, MAX_POINTS: 20000}
        NUM_RESERVED: 3000
        CENTRAL_RATIO: 0.8
        EGO_HALF_SIZE: 3.0
        GROUND: {ENABLED: True, DISTANCE_THRESHOLD: 0.2, MAX_TRIALS: 50, FIT_POINTS: 5000, MARK_RATIO: 0.7, SEED: 0}
        NUM_PROPOSALS: 128
        MAX_OVERLAP: 2048

MODEL:
    BACKBONE_2D:
        NAME: BaseBEVBackbone
        LAYER_NUMS: [2, 2]
        LAYER_STRIDES: [1, 2]
        NUM_FILTERS: [64, 128]
        UPSAMPLE_STRIDES: [1, 2]
        NUM_UPSAMPLE_FILTERS: [128, 128]

    TRAIL:
        NSAMPLE: 16
        RADIUS: 1.0
        NEIGHBOUR_POOL: 8192
        ENCODER: mae  # mae: the TraIL MAE (3 attention layers) | proposalcontrast: ProposalContrast's proposal encoder
        DESCRIPTOR:
            ENABLED: True
            K: 7
            LEXSORT: True
            NORMALIZE: none
            RING_RESTRICTED: False
            NUM_BEAMS: 64
            RESIZE: [16, 7]
            CENTER_ROW: mean
            POINTS: cloud          # the TraIL over every point of the view within RADIUS (| pool | slots)
            NSAMPLE: 256           # ... the 256 nearest when the ball holds more (docs/cfg_reference.md)
            ROWS: rank             # how the TraIL rows meet the neighbour tokens (| point | tokens)
            BALL_SCALE: scene      # the ball in the un-scaled scene's metres: the views' scale leaves the TraIL as it is
            POINT_SET: view        # (shared: both views' TraIL identical, the pretext solved by the TraIL alone)
            EMBED: bn              # the TraIL columns standardised before P* = F + TraIL (none: ignored by the encoder)
        MAE: {D_MODEL: 64, NUM_LAYERS: 3, NUM_HEADS: 4, FFN_CHANNELS: 128, DROPOUT: 0.0, RELATIVE_TO: input}
        HEAD: {HIDDEN: 64, EMBED: 32, NUM_PROTOTYPES: 16}
        LOSS: {ALPHA: 1.0, BETA: 0.005, TEMPERATURE: 0.1, EPSILON: 0.03, ITERATIONS: 3,
               ICS_TEMPERATURE: null, IPD_FORM: code}

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 1
    NUM_EPOCHS: 2
