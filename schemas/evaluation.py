"""`evaluate` artifact (fan-in over the test clips): metric tables, figures, the HTML report.

Parquet tables (fractions in [0, 1]; perplexity in nats; NaN = undefined):

RESPONSE_TABLE — paper Table 2 columns, one row per model variant:
  variant, split (test1), windows int64, perplexity, macro_accuracy,
  micro_accuracy, response_map, intention_map (12 classes, background included),
  intention_map_no_bg.
CONFUSION_TABLE — response and intention confusion counts (long format):
  task (response/intention), true int8, pred int8, count int64.
DROID_TABLE — paper Tables 4/5 layout, one row per (variant, method, scenario):
  variant, method (causation/correlation/random), scenario (the four Test2
  causes, then "all"), windows int64, acc_50, acc_75, macc.
DROID_CURVE_TABLE — accuracy-vs-IoU: variant, method, scenario, threshold, accuracy.
AGREEMENT_TABLE (SynthHDD only; empty elsewhere) — agreement of each method's
  ranking with the counterfactual ground truth: variant, method, windows
  (with >= 1 causal object), top1, precision, recall, multi_causal (windows
  with several causal objects), predicted_set (how the predicted causal set is
  chosen: "top_k" = the k highest ranked with k = number of causal objects;
  "go_flip" = tracklets whose removal makes P(go) > 0.5, causation only).
RISK_SCORES_ALL_TABLE — every clip's risk_scores concatenated (schemas/scores.py),
  one file for analysts.

Files: REPORT_FILE (self-contained HTML, figures embedded as PNG data URIs) and
each figure as ``fig_<name>.png``.
"""
from __future__ import annotations

SCHEMA_VERSION = "1"

RESPONSE_TABLE = "response_metrics"
CONFUSION_TABLE = "confusion"
DROID_TABLE = "droid_metrics"
DROID_CURVE_TABLE = "droid_curves"
AGREEMENT_TABLE = "counterfactual_agreement"
RISK_SCORES_ALL_TABLE = "risk_scores_all"
REPORT_FILE = "report.html"
FIGURE_PREFIX = "fig_"

COL_VARIANT = "variant"
COL_SPLIT = "split"
COL_WINDOWS = "windows"
COL_PERPLEXITY = "perplexity"
COL_MACRO_ACCURACY = "macro_accuracy"
COL_MICRO_ACCURACY = "micro_accuracy"
COL_RESPONSE_MAP = "response_map"
COL_INTENTION_MAP = "intention_map"
COL_INTENTION_MAP_NO_BG = "intention_map_no_bg"
RESPONSE_COLUMNS = (COL_VARIANT, COL_SPLIT, COL_WINDOWS, COL_PERPLEXITY, COL_MACRO_ACCURACY,
                    COL_MICRO_ACCURACY, COL_RESPONSE_MAP, COL_INTENTION_MAP, COL_INTENTION_MAP_NO_BG)

COL_TASK = "task"
COL_TRUE = "true"
COL_PRED = "pred"
COL_COUNT = "count"
CONFUSION_COLUMNS = (COL_TASK, COL_TRUE, COL_PRED, COL_COUNT)
TASK_RESPONSE = "response"
TASK_INTENTION = "intention"

COL_METHOD = "method"
COL_SCENARIO = "scenario"
COL_ACC_50 = "acc_50"
COL_ACC_75 = "acc_75"
COL_MACC = "macc"
DROID_COLUMNS = (COL_VARIANT, COL_METHOD, COL_SCENARIO, COL_WINDOWS, COL_ACC_50, COL_ACC_75, COL_MACC)
SCENARIO_ALL = "all"

COL_THRESHOLD = "threshold"
COL_ACCURACY = "accuracy"
DROID_CURVE_COLUMNS = (COL_VARIANT, COL_METHOD, COL_SCENARIO, COL_THRESHOLD, COL_ACCURACY)

COL_TOP1 = "top1"
COL_PRECISION = "precision"
COL_RECALL = "recall"
COL_MULTI_CAUSAL = "multi_causal"
COL_PREDICTED_SET = "predicted_set"
AGREEMENT_COLUMNS = (COL_VARIANT, COL_METHOD, COL_WINDOWS, COL_TOP1, COL_PRECISION, COL_RECALL,
                     COL_MULTI_CAUSAL, COL_PREDICTED_SET)
PREDICTED_SET_TOP_K = "top_k"
PREDICTED_SET_GO_FLIP = "go_flip"

# ablation table written by `pipeline ablate` (one row per variant; DROID mAcc per scenario
# of the causation method as columns "macc/<scenario>")
ABLATION_TABLE = "ablation"
COL_ABLATION = "ablation"
