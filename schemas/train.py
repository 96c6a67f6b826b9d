"""`train` artifact (fan-in, one per project): the trained driver model and its logs.

Files:
  CHECKPOINT_FILE   safetensors weights; metadata holds the ModelConfig JSON and
                    `extra` (see stages.driver_model.checkpoint.save_checkpoint);
                    EXTRA_* keys below are what the train stage puts in `extra`.
  TRAIN_LOG_TABLE   Parquet, one row per optimisation step (TRAIN_LOG_COLUMNS).
  VALIDATION_TABLE  Parquet, long format, one row per metric (VALIDATION_COLUMNS),
                    computed on the val windows (TrainParams.val_split) after training.
Group attrs: ATTR_* below.
"""
from __future__ import annotations

from schemas import common as CM

SCHEMA_VERSION = "1"

CHECKPOINT_FILE = "model.safetensors"
TRAIN_LOG_TABLE = "train_log"
VALIDATION_TABLE = "validation"

# TRAIN_LOG_TABLE columns
COL_STEP = "step"                    # int64, 1-based step within its training stage
COL_GLOBAL_STEP = "global_step"      # int64, 1-based over both stages
COL_STAGE = "stage"                  # int8: 1 backbone on intention, 2 full model
COL_LOSS = "loss"                    # float64, total loss of the batch
COL_RESPONSE_LOSS = "response_loss"  # float64, NaN in stage 1
COL_INTENTION_LOSS = "intention_loss"  # float64, NaN when the variant has no intention loss
COL_FUTURE_LOSS = "future_loss"        # float64, TRN decoder loss; NaN without a supervised decoder
COL_LR = "lr"                        # float64
COL_WINDOWS_PER_S = "windows_per_s"  # float64, batch size / step wall time
COL_AUGMENTED = "augmented"          # int32, windows of the batch with a tracklet removed
COL_BATCH_SIZE = "batch_size"        # int32
COL_PLACEBO_HOLES = "placebo_holes"  # int32, windows of the batch with a placebo hole (augment: placebo)
COL_DECOY_HOLES = "decoy_holes"      # int32, decoy holes cut in the batch (category_decoys, counterfactual_decoys)
TRAIN_LOG_COLUMNS = (COL_STEP, COL_GLOBAL_STEP, COL_STAGE, COL_LOSS, COL_RESPONSE_LOSS,
                     COL_INTENTION_LOSS, COL_FUTURE_LOSS, COL_LR, COL_WINDOWS_PER_S, COL_AUGMENTED, COL_BATCH_SIZE,
                     COL_PLACEBO_HOLES, COL_DECOY_HOLES)

# VALIDATION_TABLE columns
COL_METRIC = "metric"      # string, see METRIC_* (per-class APs: f"{METRIC_INTENTION_AP}/{class name}")
COL_VALUE = "value"        # float64 (fractions, perplexity in nats); NaN = undefined (class absent)
COL_SPLIT = CM.COL_SPLIT        # string, window split evaluated (val)
COL_VARIANT = "variant"    # string, model variant (ModelConfig.variant)
COL_COUNT = "count"        # int64, windows that entered the metric
VALIDATION_COLUMNS = (COL_METRIC, COL_VALUE, COL_SPLIT, COL_VARIANT, COL_COUNT)

METRIC_PERPLEXITY = "perplexity"            # mean NLL of the true response (paper's "perplexity")
METRIC_PERPLEXITY_EXP = "perplexity_exp"    # exp(mean NLL)
METRIC_MACRO_ACCURACY = "macro_accuracy"
METRIC_MICRO_ACCURACY = "micro_accuracy"
METRIC_RESPONSE_MAP = "response_map"
METRIC_INTENTION_MAP = "intention_map"              # 12 classes, background included
METRIC_INTENTION_MAP_NO_BG = "intention_map_no_bg"  # 11 goal classes
METRIC_INTENTION_AP = "intention_ap"                # prefix of the per-class rows
METRIC_MAJORITY_ACCURACY = "majority_micro_accuracy"  # baseline: always the train majority response
# chance level of an uninformed (constant-score) predictor: AP of a class = its prevalence
METRIC_RESPONSE_MAP_CHANCE = "response_map_chance"
METRIC_INTENTION_MAP_CHANCE = "intention_map_chance"  # over the same classes as intention_map

# keys of the checkpoint's `extra`
EXTRA_PARAMS = "train_params"     # the TrainParams as a dict
EXTRA_STEPS = "steps"             # {"stage1": n, "stage2": n}
EXTRA_TRAIN_WINDOWS = "train_windows"
EXTRA_FINGERPRINT = "fingerprint"
EXTRA_SINGLE_SHOT = "single_shot"  # stage 3's distillation facts (stages/training/distill.py), if it ran:
SINGLE_SHOT_WINDOWS = "windows"                  # train Stop windows with a candidate, fitted
SINGLE_SHOT_CANDIDATES = "candidates"
SINGLE_SHOT_TAU = "tau"                          # the teacher's spread, the head's output scale
SINGLE_SHOT_TEACHER_SECONDS = "teacher_seconds"  # causal inference on those windows
SINGLE_SHOT_FIT_SECONDS = "fit_seconds"
SINGLE_SHOT_TOP1_FITTED = "top1_agreement_fitted"  # head vs teacher on the fitted windows

ATTR_VARIANT = "variant"
ATTR_CONFIG = "config"            # ModelConfig.to_dict()
ATTR_DEVICE = "device"
