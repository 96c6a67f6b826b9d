"""`evaluate` artifact (fan-in over the val and test clips): metric tables, figures, the HTML report.

Every table has ``split`` = the sessions it is computed on: "val" (what recipes,
thresholds and defaults are tuned on) or "test" (what the paper tables report).
Fractions are in [0, 1]; perplexity in nats; NaN = undefined (n = 0), which the
printed tables show as "—".  Intervals (``*_lo``, ``*_hi``) are 95 % bootstrap
percentile intervals resampled by Stop event (stages/metrics/bootstrap.py).

RESPONSE_TABLE — paper Table 2 columns, one row per (split, method, label_offset):
  variant, split, method (driver_model = the trained model; ego_kinematics /
  ego_speed = logistic regressions on the ego's speed and acceleration / speed
  alone at the label frame, fitted on the val windows, no pixels), label_offset
  (0 = the window's label frame, 1 = the next sampled frame, paper §7.1), windows
  int64, perplexity, macro_accuracy, micro_accuracy, response_map, stop_auc,
  intention_map (12 classes, background included; driver_model only),
  intention_map_no_bg, sessions (distinct sessions of the windows), and for
  perplexity, macro/micro accuracy, response and intention mAP a _lo/_hi 95 %
  bootstrap interval resampled by session (EvaluateParams.response_bootstrap).
CONFUSION_TABLE — response and intention confusion counts on the test windows:
  task (response/intention), true int8, pred int8, count int64.
DROID_TABLE — paper Table 4 layout, one row per (split, set, subset, method, scenario):
  variant, split, set (test2 / test2_mid / test2_dense, schemas/labels.py),
  subset ("all" frames, or "predicted_stop": frames the model predicts Stop on),
  method (schemas/scores.py METHODS), scenario (the four Test2 causes, then
  "all"), windows int64 (frames), events int64, acc_50, acc_75, macc each with
  _lo/_hi, candidates (mean per frame), ceiling_50/_75/_macc (perception
  ceiling: share of frames where some candidate is correct), chance_50/_75/_macc
  (expected accuracy of a uniform pick among the candidates), norm_50/_75/_macc
  = (acc − chance) / (ceiling − chance).
DROID_CURVE_TABLE — accuracy vs IoU threshold (subset "all"): variant, split, set,
  method, scenario, threshold, accuracy, ceiling, chance.
PAIRED_TABLE — method-vs-method differences on the same frames: variant, split,
  set, subset, scenario, method, baseline, windows, events, diff_acc_50,
  diff_acc_75, diff_macc (method − baseline) each with _lo/_hi (paired bootstrap).
PLACEBO_TABLE — the placebo control, one row per (split, set): variant, split,
  set, candidates (rows), placebos (built), placebo_clear (share touching no
  object), mean_delta (go_removed − go_baseline over candidates), mean_abs_delta,
  mean_placebo_delta (go_placebo − go_baseline) with _lo/_hi, mean_abs_placebo_delta.
AGREEMENT_TABLE (SynthHDD only; empty elsewhere) — each method's ranking against
  the counterfactual ground truth: variant, split, set, method, predicted_set
  ("top_k": the k highest-ranked candidates, k = number of causal objects;
  "go_flip": candidates whose removal turns the model's Stop into Go, causation
  only), windows (with >= 1 causal object), no_causal (windows without one,
  skipped), top1, precision, recall, multi_causal.
FRAME_LEVEL_TABLE — RiskBench-style per-frame per-object metrics over the scored
  windows that sample the split evenly (stages/metrics/frame_level.py): variant,
  split, rule (bcp / nearest_range), windows, stop_frames, go_frames,
  true_positive, false_positive, false_negative, precision, recall, f1,
  false_alarm_rate.
RISK_SCORES_ALL_TABLE — every clip's risk_scores concatenated (schemas/scores.py).

Tables and figures' data only: the `report` stage draws them (schemas/report.py).
"""
from __future__ import annotations

from schemas import common as CM

SCHEMA_VERSION = "3"  # 3: the report and its figures moved to the `report` artifact

RESPONSE_TABLE = "response_metrics"
CONFUSION_TABLE = "confusion"
DROID_TABLE = "droid_metrics"
DROID_CURVE_TABLE = "droid_curves"
PAIRED_TABLE = "droid_paired"
PLACEBO_TABLE = "placebo"
AGREEMENT_TABLE = "counterfactual_agreement"
FRAME_LEVEL_TABLE = "frame_level"
RISK_SCORES_ALL_TABLE = "risk_scores_all"
# the metric tables, in the order a reader meets them (RISK_SCORES_ALL_TABLE is data, not a metric)
METRIC_TABLES = (RESPONSE_TABLE, CONFUSION_TABLE, DROID_TABLE, DROID_CURVE_TABLE, PAIRED_TABLE, PLACEBO_TABLE,
                 AGREEMENT_TABLE, FRAME_LEVEL_TABLE)

SPLIT_VAL = "val"
SPLIT_TEST = "test"
SPLITS = (SPLIT_VAL, SPLIT_TEST)
SET_TEST1 = "test1"
SET_DEFAULT = "test2"          # the paper's Test2 (schemas/labels.py TEST2_SETS)
SUBSET_ALL = "all"
SUBSET_PREDICTED_STOP = "predicted_stop"
SUBSETS = (SUBSET_ALL, SUBSET_PREDICTED_STOP)
SCENARIO_ALL = "all"

COL_VARIANT = "variant"
COL_SPLIT = CM.COL_SPLIT
COL_SET = "set"
COL_SUBSET = "subset"
COL_WINDOWS = "windows"
COL_EVENTS = "events"
COL_LABEL_OFFSET = "label_offset"
COL_PERPLEXITY = "perplexity"
COL_MACRO_ACCURACY = "macro_accuracy"
COL_MICRO_ACCURACY = "micro_accuracy"
COL_RESPONSE_MAP = "response_map"
COL_STOP_AUC = "stop_auc"
COL_INTENTION_MAP = "intention_map"
COL_INTENTION_MAP_NO_BG = "intention_map_no_bg"
RESPONSE_METHOD_MODEL = "driver_model"
RESPONSE_METHOD_KINEMATICS = "ego_kinematics"
RESPONSE_METHOD_SPEED = "ego_speed"
RESPONSE_METHODS = (RESPONSE_METHOD_MODEL, RESPONSE_METHOD_KINEMATICS, RESPONSE_METHOD_SPEED)

COL_TASK = "task"
COL_TRUE = "true"
COL_PRED = "pred"
COL_COUNT = "count"
CONFUSION_COLUMNS = (COL_TASK, COL_TRUE, COL_PRED, COL_COUNT)
TASK_RESPONSE = "response"
TASK_INTENTION = "intention"

COL_METHOD = "method"
COL_SCENARIO = "scenario"
LO, HI = "_lo", "_hi"
COL_SESSIONS = "sessions"
# Table 2 metrics with a 95% bootstrap interval resampled by session (windows of one drive are
# not independent): <metric>_lo / <metric>_hi
RESPONSE_INTERVAL_METRICS = (COL_PERPLEXITY, COL_MACRO_ACCURACY, COL_MICRO_ACCURACY, COL_RESPONSE_MAP,
                             COL_INTENTION_MAP)
RESPONSE_COLUMNS = (COL_VARIANT, COL_SPLIT, COL_METHOD, COL_LABEL_OFFSET, COL_WINDOWS, COL_PERPLEXITY,
                    COL_MACRO_ACCURACY, COL_MICRO_ACCURACY, COL_RESPONSE_MAP, COL_STOP_AUC, COL_INTENTION_MAP,
                    COL_INTENTION_MAP_NO_BG, COL_SESSIONS,
                    *(m + suffix for m in RESPONSE_INTERVAL_METRICS for suffix in (LO, HI)))

COL_ACC_50 = "acc_50"
COL_ACC_75 = "acc_75"
COL_MACC = "macc"
ACCURACY_COLUMNS = (COL_ACC_50, COL_ACC_75, COL_MACC)
COL_CANDIDATES = "candidates"
# the perception ceiling, chance and chance-normalised value of each accuracy column
COL_CEILING_50, COL_CEILING_75, COL_CEILING_MACC = CEILING_COLUMNS = ("ceiling_50", "ceiling_75", "ceiling_macc")
COL_CHANCE_50, COL_CHANCE_75, COL_CHANCE_MACC = CHANCE_COLUMNS = ("chance_50", "chance_75", "chance_macc")
COL_NORM_50, COL_NORM_75, COL_NORM_MACC = NORM_COLUMNS = ("norm_50", "norm_75", "norm_macc")
DROID_KEY_COLUMNS = (COL_VARIANT, COL_SPLIT, COL_SET, COL_SUBSET, COL_METHOD, COL_SCENARIO)
DROID_COLUMNS = (*DROID_KEY_COLUMNS, COL_WINDOWS, COL_EVENTS,
                 *(c + suffix for c in ACCURACY_COLUMNS for suffix in ("", LO, HI)),
                 COL_CANDIDATES, *CEILING_COLUMNS, *CHANCE_COLUMNS, *NORM_COLUMNS)

COL_THRESHOLD = "threshold"
COL_ACCURACY = "accuracy"
COL_CEILING = "ceiling"
COL_CHANCE = "chance"
DROID_CURVE_COLUMNS = (COL_VARIANT, COL_SPLIT, COL_SET, COL_METHOD, COL_SCENARIO, COL_THRESHOLD, COL_ACCURACY,
                       COL_CEILING, COL_CHANCE)

COL_BASELINE = "baseline"
COL_DIFF_ACC_50, COL_DIFF_ACC_75, COL_DIFF_MACC = DIFF_COLUMNS = tuple(f"diff_{c}" for c in ACCURACY_COLUMNS)
PAIRED_COLUMNS = (COL_VARIANT, COL_SPLIT, COL_SET, COL_SUBSET, COL_SCENARIO, COL_METHOD, COL_BASELINE, COL_WINDOWS,
                  COL_EVENTS, *(c + suffix for c in DIFF_COLUMNS for suffix in ("", LO, HI)))

COL_PLACEBOS = "placebos"
COL_PLACEBO_CLEAR = "placebo_clear"
COL_MEAN_DELTA = "mean_delta"
COL_MEAN_ABS_DELTA = "mean_abs_delta"
COL_MEAN_PLACEBO_DELTA = "mean_placebo_delta"
COL_MEAN_ABS_PLACEBO_DELTA = "mean_abs_placebo_delta"
PLACEBO_COLUMNS = (COL_VARIANT, COL_SPLIT, COL_SET, COL_CANDIDATES, COL_PLACEBOS, COL_PLACEBO_CLEAR,
                   COL_MEAN_DELTA, COL_MEAN_ABS_DELTA, COL_MEAN_PLACEBO_DELTA, COL_MEAN_PLACEBO_DELTA + LO,
                   COL_MEAN_PLACEBO_DELTA + HI, COL_MEAN_ABS_PLACEBO_DELTA)

COL_TOP1 = "top1"
COL_PRECISION = "precision"
COL_RECALL = "recall"
COL_MULTI_CAUSAL = "multi_causal"
COL_NO_CAUSAL = "no_causal"
COL_PREDICTED_SET = "predicted_set"
AGREEMENT_COLUMNS = (COL_VARIANT, COL_SPLIT, COL_SET, COL_METHOD, COL_PREDICTED_SET, COL_WINDOWS, COL_NO_CAUSAL,
                     COL_TOP1, COL_PRECISION, COL_RECALL, COL_MULTI_CAUSAL)
PREDICTED_SET_TOP_K = "top_k"
PREDICTED_SET_GO_FLIP = "go_flip"

COL_RULE = "rule"
RULE_BCP = "bcp"
RULE_NEAREST_RANGE = "nearest_range"
COL_STOP_FRAMES = "stop_frames"
COL_GO_FRAMES = "go_frames"
COL_TRUE_POSITIVE = "true_positive"
COL_FALSE_POSITIVE = "false_positive"
COL_FALSE_NEGATIVE = "false_negative"
COL_F1 = "f1"
COL_FALSE_ALARM_RATE = "false_alarm_rate"
FRAME_LEVEL_COLUMNS = (COL_VARIANT, COL_SPLIT, COL_RULE, COL_WINDOWS, COL_STOP_FRAMES, COL_GO_FRAMES,
                       COL_TRUE_POSITIVE, COL_FALSE_POSITIVE, COL_FALSE_NEGATIVE, COL_PRECISION, COL_RECALL,
                       COL_F1, COL_FALSE_ALARM_RATE)

# ablation table written by `pipeline ablate` (one row per variant; DROID mAcc per scenario
# of each method as columns "<method>/<scenario>/macc", on split test, set test2, all frames)
ABLATION_TABLE = "ablation"
COL_ABLATION = "ablation"
COL_TRAIN_OVERRIDES = "train_overrides"   # JSON of the train params the ablation sets
COL_TRAIN_SECONDS = "train_seconds"       # the train task's wall time
COL_SCORE_SECONDS = "score_seconds"       # the score tasks' wall times summed over clips
