# Phases 3 and 4 of the shipped model's training (the model card, one folder up): python/det6d_rt/configs/
# det6d_car_sim.yaml with a short one-cycle warm-up for a run that continues from trained weights with a
# fresh optimiser — OPTIMIZATION.PCT_START 0.4 -> 0.1, DIV_FACTOR 10 -> 2 (the LR starts at half its peak).
# Everything else, the model included, is that file's.
# Det6D car model of the shipped simulated-world model (det6d_rt zoo: det6d_car_sim): det6d_car.yaml with
#  * the box code that serves real terrain: pitch regressed directly (up- and downhill, any grade — the
#    official ground-aware gate outputs 0 below 10 degrees and only nose-up beyond) plus a regressed roll
#    column (banked roads, side slopes; the official decoder's roll is always 0);
#  * the improved Slope-Aug (hinge on the ground, any azimuth so roll appears, downhill too, smooth
#    transition, occlusion re-simulated) on half of the frames.
# Data: benchmarks/zoo_data.py (train split of det6d-sim flat + mixed worlds).
# Det6D car model (KITTI), OpenPCDet vocabulary.  The official det6d_car.yaml was never published; this is
# the reconstruction used for the case_a parity data (SASA's 3dssd_sasa.yaml backbone / head / post-processing
# with the Det6D detector, head and box coder: PointBinResidual6DCoder, ground_aware, 12 yaw bins,
# use_mean_size off).  Values marked "guess" are not recoverable from any public source.
# det6d_rt preprocessing crops x/y only (z not cropped, as the official mask) and samples 16384 points with a
# fixed seed instead of the official test-time shuffle.

CLASS_NAMES: ['Car']

DATA_CONFIG:
    DATASET: KittiDataset
    # SASA kitti_dataset.yaml value.  The official mask_points_and_boxes_outside_range only crops x and
    # y (inclusive); z is not cropped.  Det6D's real value is unknown (z_max may be larger for slopes).
    POINT_CLOUD_RANGE: [0, -40, -3, 70.4, 40, 1]
    FOV_POINTS_ONLY: True

    # Training augmentation, run in this order (DESIGN §11; keys: det6d_rt.train.augmentor).  GT sampling has
    # SASA's values; each object is placed on the ground plane fitted to the scan under it, with that plane's
    # pitch and roll (the official code pastes flat).  DB_INFO_PATH is the JSON index det6d-gt-db writes,
    # relative to the data folder.  Slope-Aug: De6D never published its values (guess: official mode with
    # SlopedKITTI's ranges on half of the frames).  Flip / rotation / scaling: OpenPCDet kitti_dataset.yaml
    # values (no ENABLE_PROB: each flip axis with p = 0.5, rotation and scaling always).
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST:
            -   NAME: gt_sampling
                USE_ROAD_PLANE: True
                DB_INFO_PATH: [gt_database_train/db_infos.json]
                PREPARE: {filter_by_min_points: ['Car:5'], filter_by_difficulty: [-1]}
                SAMPLE_GROUPS: ['Car:15']
                NUM_POINT_FEATURES: 4
                DATABASE_WITH_FAKELIDAR: False
                REMOVE_EXTRA_WIDTH: [0.0, 0.0, 0.0]
                LIMIT_WHOLE_SCENE: False
            -   NAME: slope_augmentation
                MODE: improved
                PROB: 0.5
                DISTANCE: [10.0, 35.0]    # m, hinge distance
                ANGLE_DEG: [4.0, 20.0]
                AZIMUTH_DEG: [-60.0, 60.0]  # off-axis hinges give roll
                DOWNHILL_PROB: 0.4
                SMOOTH: 4.0               # m of circular-arc transition
                GROUND_Z: auto
                RESIMULATE: True
            -   NAME: random_world_flip
                ALONG_AXIS_LIST: ['x']
            -   NAME: random_world_rotation
                WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]
            -   NAME: random_world_scaling
                WORLD_SCALE_RANGE: [0.95, 1.05]

    POINT_FEATURE_ENCODING: {
        encoding_type: absolute_coordinates_encoding,
        used_feature_list: ['x', 'y', 'z', 'intensity'],
        src_feature_list: ['x', 'y', 'z', 'intensity'],
    }

    DATA_PROCESSOR:
        -   NAME: mask_points_and_boxes_outside_range
            REMOVE_OUTSIDE_BOXES: True

        -   NAME: sample_points
            NUM_POINTS: {
                'train': 16384,
                'test': 16384
            }

        -   NAME: shuffle_points
            SHUFFLE_ENABLED: {
                'train': True,
                'test': False
            }

MODEL:
    NAME: Det6D

    BACKBONE_3D:
        NAME: PointNet2FSMSG
        SA_CONFIG:
            NPOINT_LIST: [[4096], [512, 512], [256, 256]]
            SAMPLE_RANGE_LIST: [[[0, 16384]], [[0, 4096], [0, 4096]], [[0, 512], [512, 1024]]]
            SAMPLE_METHOD_LIST: [['d-fps'], ['s-fps', 'd-fps'], ['s-fps', 'd-fps']]
            RADIUS: [[0.2, 0.4, 0.8], [0.4, 0.8, 1.6], [1.6, 3.2, 4.8]]
            NSAMPLE: [[32, 32, 64], [32, 32, 64], [32, 32, 64]]
            MLPS: [[[16, 16, 32], [16, 16, 32], [32, 32, 64]],
                   [[64, 64, 128], [64, 64, 128], [64, 96, 128]],
                   [[128, 128, 256], [128, 196, 256], [128, 256, 256]]]
            AGGREGATION_MLPS: [[64], [128], [256]]
            CONFIDENCE_MLPS: [[32], [64], []]
            WEIGHT_GAMMA: 1.0
            DILATED_RADIUS_GROUP: True

    POINT_HEAD:
        NAME: PointHeadBox6DVote
        CLASS_AGNOSTIC: False
        USE_BN: True

        SAMPLE_RANGE: [0, 256]
        VOTE_CONFIG:
            VOTE_FC: [128]
            MAX_TRANSLATION_RANGE: [3.0, 3.0, 2.0]

        SA_CONFIG:
            RADIUS: [4.8, 6.4]
            NSAMPLE: [48, 64]
            MLPS: [[256, 256, 512],
                   [256, 512, 1024]]

        SHARED_FC: [512, 256]
        CLS_FC: [128]
        REG_FC: [128]

        TARGET_CONFIG:
            VOTE_EXTRA_WIDTH: [0.1, 0.1, 0.1]
            ASSIGN_METHOD: mask
            GT_CENTRAL_RADIUS: 10.0
            BOX_CODER: PointBinResidual6DCoder
            BOX_CODER_CONFIG: {
                'use_mean_size': False,
                'angle_bin_num': 12,
                'ground_aware': False,   # direct pitch (see the header)
                'roll': direct,
                'threshold': 10,      # degrees (class default)
                'factor': 45,         # degrees (class default)
                'minus': False        # class default
            }

        LOSS_CONFIG:
            LOSS_CLS: WeightedBinaryCrossEntropyWithCenterness
            LOSS_REG: WeightedSmoothL1Loss
            LOSS_SASA_CONFIG: {
                'set_ignore_flag': True,
                'extra_width': [1.0, 1.0, 1.0],
                'layer_weights': [0.01, 0.1, 0]
            }
            AXIS_ALIGNED_IOU_LOSS_REGULARIZATION: True
            CORNER_LOSS_REGULARIZATION: True
            LOSS_WEIGHTS: {         # guess: SASA uses 1.0 everywhere; Det6D adds the two pitch keys
                'vote_reg_weight': 1.0,
                'point_cls_weight': 1.0,
                'point_offset_reg_weight': 1.0,
                'point_angle_cls_weight': 1.0,
                'point_angle_reg_weight': 1.0,
                'point_pitch_cls_weight': 1.0,
                'point_pitch_reg_weight': 1.0,
                'point_roll_reg_weight': 1.0,
                'point_iou_weight': 1.0,
                'point_corner_weight': 1.0,
            }

    POST_PROCESSING:
        RECALL_THRESH_LIST: [0.3, 0.5, 0.7]
        SCORE_THRESH: 0.1
        OUTPUT_RAW_SCORE: False

        EVAL_METRIC: kitti

        NMS_CONFIG:
            MULTI_CLASSES_NMS: False
            NMS_TYPE: nms_gpu
            NMS_THRESH: 0.01
            NMS_PRE_MAXSIZE: 4096
            NMS_POST_MAXSIZE: 500

# Training (det6d-train): the SASA recipe (DESIGN §11; De6D's own values were never published).
OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 4
    NUM_EPOCHS: 80
    OPTIMIZER: adam_onecycle
    LR: 0.01
    WEIGHT_DECAY: 0.01
    MOMENTUM: 0.9
    MOMS: [0.95, 0.85]
    PCT_START: 0.1
    DIV_FACTOR: 2
    DECAY_STEP_LIST: [35, 45]
    LR_DECAY: 0.1
    LR_CLIP: 0.0000001
    LR_WARMUP: False
    WARMUP_EPOCH: 1
    GRAD_NORM_CLIP: 10
