"""`evaluate` stage (fan-in over the val and test clips): the paper's tables, with intervals and controls.

Reads every val/test clip's `score` artifact (risk_scores + predictions +
score_info) and its `labels` (windows, counterfactual ground truth).  Writes the
tables of schemas/evaluation.py, no presentation: the `report` stage
(stages/report/stage.py) draws them.  Every table is computed
for the val sessions (tuning) and the test sessions (reporting) separately.

The protocol, where the paper leaves room:
- Test1 = the labelled windows of the test sessions.  Besides the model, two
  rows need no pixels: logistic regressions of Stop on the ego's speed and
  acceleration (and on speed alone) at the label frame, fitted on the val
  windows -- a model that cannot beat its own speedometer has learnt little.
  Rows for the window's label frame and for the next sampled frame (§7.1).
- Test2 sets: schemas/labels.py (test2 = one frame per (Stop event, risk
  object); test2_mid; test2_dense), each reported and named in every table.
- A method's pick is its rank-1 row; it counts only if it is a candidate
  (a tracklet matched to a detection at the label frame); a frame with no
  candidate, or one the score stage did not reach, is a miss for every method
  (IoU 0): the denominator is always every frame of the set.
- Correct = IoU(pick, ground-truth box) strictly greater than the threshold.
- Beside each accuracy: the perception ceiling and the chance level of the
  same candidates, and (acc − chance) / (ceiling − chance); with 1.5–2
  candidates per frame chance alone scores high.
- Intervals resample events (stages/metrics/bootstrap.py); method differences
  use the same draws for both methods (paired).
- `predicted_stop` subset: frames where the model's own P(go) < 0.5 --
  attributing a cause when the model already says Go means nothing.
- Frame-level metrics (stages/metrics/frame_level.py) use only the scored
  windows that sample the split evenly: every window in `windows: all`, the
  every-k-th windows of `frame_stride` k; none otherwise (the table is empty).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.stage import Stage, StageContext
from schemas import evaluation as EV
from schemas import labels as LB
from schemas import scores as SC
from schemas import train as TR
from schemas.hdd_layout import TEST2_CAUSES
from stages.evaluation_inputs import load_label_tables, load_score_tables
from stages.metrics import bootstrap as BS
from stages.metrics import frame_level as FL
from stages.metrics import response as RM
from stages.metrics.droid import (
    IOU_THRESHOLDS,
    box_iou,
    candidate_ceiling,
    correct_at_thresholds,
    go_flip,
    summarize_agreement,
    window_agreement,
)

SPLIT_WINDOWS = {EV.SPLIT_VAL: LB.SPLIT_VAL, EV.SPLIT_TEST: LB.SPLIT_TEST1}  # table split -> window split
# the methods compared with every other on the same frames (PAIRED_TABLE): the paper's and, where
# the model has one, the single-shot head (against causal inference and the proximity rules)
PAIRED_METHODS = (SC.METHOD_CAUSATION, SC.METHOD_CAUSATION_PLACEBO, SC.METHOD_SINGLE_SHOT)
# the attention read-outs (Table 4's correlation rows) compared with the model-free rules only: whether a
# read-out beats proximity is what its row asks; against every method the table would grow for no question
READOUT_METHODS = (SC.METHOD_CORRELATION, SC.METHOD_PIXEL_ATTENTION, SC.METHOD_OBJECT_ATTENTION,
                   SC.METHOD_DRIVER_ATTENTION)
RULE_METHODS = (SC.METHOD_RANDOM, SC.METHOD_NEAREST, SC.METHOD_LARGEST_BOX, SC.METHOD_HOLE_VOLUME)


def paired_comparisons(methods) -> list[tuple[str, str]]:
    """(method, baseline) pairs of PAIRED_TABLE among the methods present, in a fixed order."""
    methods = list(methods)
    pairs = [(m, o) for m in PAIRED_METHODS if m in methods for o in methods if o != m]
    pairs += [(m, o) for m in READOUT_METHODS if m in methods for o in RULE_METHODS if o in methods]
    return pairs


I50, I75 = IOU_THRESHOLDS.index(0.5), IOU_THRESHOLDS.index(0.75)


@dataclass(frozen=True)
class EvaluateParams:
    match_iou: float = 0.5          # tracklet <-> ground-truth instance match threshold (counterfactual)
    bootstrap: int = BS.DEFAULT_REPLICATES  # replicates per interval
    response_bootstrap: int = 200   # Table 2 intervals (each replicate recomputes every metric)
    bootstrap_seed: int = 0
    level: float = BS.DEFAULT_LEVEL
    bcp_go_threshold: float = 0.5   # frame-level BCP rule: P(go) below this ...
    bcp_delta: float = 0.2          # ... and removal raises P(go) by more than this
    range_m: float = 10.0           # frame-level nearest_range rule (RiskBench)

    def __post_init__(self):
        if self.bootstrap < 0 or not 0.0 < self.level < 1.0:
            raise ValueError(f"evaluate: bootstrap must be >= 0 and level in (0, 1); got {self.bootstrap}, "
                             f"{self.level}")


# ---------------------------------------------------------------- Test1 ----

def _logistic_fit(features: np.ndarray, labels: np.ndarray):
    """A fitted sklearn LogisticRegression, or None when the data cannot fit one."""
    from sklearn.linear_model import LogisticRegression

    ok = np.all(np.isfinite(features), axis=1) & (labels >= 0)
    if ok.sum() < 2 or len(np.unique(labels[ok])) < 2:
        return None
    return LogisticRegression().fit(features[ok], labels[ok])


def _point_metrics(probs: np.ndarray, labels: np.ndarray, intention=None) -> dict:
    m = RM.response_metrics(probs, labels)
    out = {EV.COL_PERPLEXITY: m[TR.METRIC_PERPLEXITY], EV.COL_MACRO_ACCURACY: m[TR.METRIC_MACRO_ACCURACY],
           EV.COL_MICRO_ACCURACY: m[TR.METRIC_MICRO_ACCURACY], EV.COL_RESPONSE_MAP: m[TR.METRIC_RESPONSE_MAP]}
    if intention is not None:
        out[EV.COL_INTENTION_MAP] = RM.intention_map(*intention).value
    return out


def _response_intervals(probs, labels, intention, sessions, replicates: int, seed: int, level: float) -> dict:
    """_lo/_hi of the Table 2 metrics, resampling sessions with replacement (all windows of a drawn
    session, as often as it is drawn); NaN with fewer than two sessions."""
    rs = BS.resampling(sessions, replicates, seed)
    names = [m for m in EV.RESPONSE_INTERVAL_METRICS if intention is not None or m != EV.COL_INTENTION_MAP]
    if rs.n_groups < 2 or not replicates:
        return {m + suffix: float("nan") for m in names for suffix in (EV.LO, EV.HI)}
    rows_of = [np.flatnonzero(rs.row_group == g) for g in range(rs.n_groups)]
    values = np.full((replicates, len(names)), np.nan)
    for r in range(replicates):
        idx = np.concatenate([np.tile(rows_of[g], int(c)) for g, c in enumerate(rs.weights[r]) if c])
        sub = None if intention is None else (intention[0][idx], intention[1][idx])
        point = _point_metrics(probs[idx], labels[idx], sub)
        values[r] = [point[m] for m in names]
    lo, hi = BS.percentile_interval(values, level)
    out = {}
    for j, m in enumerate(names):
        out[m + EV.LO], out[m + EV.HI] = float(lo[j]), float(hi[j])
    return out


def _response_row(probs: np.ndarray, labels: np.ndarray, intention=None, sessions=None,
                  params: EvaluateParams | None = None) -> dict:
    from sklearn.metrics import roc_auc_score

    keep = (labels >= 0) & np.all(np.isfinite(probs), axis=1)
    probs, labels = probs[keep], labels[keep]
    row = {EV.COL_WINDOWS: int(len(labels))}
    if not len(labels):
        return row
    if sessions is not None:
        sessions = np.asarray(sessions)[keep]
        row[EV.COL_SESSIONS] = int(len(np.unique(sessions)))
    m = RM.response_metrics(probs, labels)
    row.update({EV.COL_PERPLEXITY: m[TR.METRIC_PERPLEXITY], EV.COL_MACRO_ACCURACY: m[TR.METRIC_MACRO_ACCURACY],
                EV.COL_MICRO_ACCURACY: m[TR.METRIC_MICRO_ACCURACY], EV.COL_RESPONSE_MAP: m[TR.METRIC_RESPONSE_MAP],
                EV.COL_STOP_AUC: (float(roc_auc_score(labels, probs[:, 1])) if len(np.unique(labels)) == 2
                                  else float("nan"))})
    if intention is not None:
        probs_i, labels_i = intention[0][keep], intention[1][keep]
        row[EV.COL_INTENTION_MAP] = RM.intention_map(probs_i, labels_i).value
        row[EV.COL_INTENTION_MAP_NO_BG] = RM.intention_map(probs_i, labels_i, include_background=False).value
        intention = (probs_i, labels_i)
    if sessions is not None and params is not None:
        row.update(_response_intervals(probs, labels, intention, sessions, params.response_bootstrap,
                                       params.bootstrap_seed, params.level))
    return row


def response_table(predictions: pd.DataFrame, windows: pd.DataFrame, variant: str,
                   params: EvaluateParams | None = None) -> pd.DataFrame:
    """Paper Table 2 rows: the model and the ego-kinematics baselines, per split and label offset,
    with session-resampled intervals (``params``; None = EvaluateParams())."""
    params = params or EvaluateParams()
    keys = [LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME]
    extra = [c for c in (LB.COL_RESPONSE_NEXT, LB.COL_EGO_SPEED, LB.COL_EGO_ACCEL) if c in windows.columns]
    merged = predictions.merge(windows[keys + extra], on=keys, how="left") if len(predictions) else predictions
    for c in (LB.COL_RESPONSE_NEXT, LB.COL_EGO_SPEED, LB.COL_EGO_ACCEL):
        if c not in merged.columns:
            merged[c] = -1 if c == LB.COL_RESPONSE_NEXT else np.nan
    label_cols = {0: SC.COL_RESPONSE, 1: LB.COL_RESPONSE_NEXT}
    kin = {EV.RESPONSE_METHOD_KINEMATICS: [LB.COL_EGO_SPEED, LB.COL_EGO_ACCEL],
           EV.RESPONSE_METHOD_SPEED: [LB.COL_EGO_SPEED]}
    # the kinematics rows need no model: fitted on every labelled val window, scored on the split's windows
    for c in (LB.COL_RESPONSE_NEXT, LB.COL_EGO_SPEED, LB.COL_EGO_ACCEL):
        if c not in windows.columns:
            windows = windows.assign(**{c: -1 if c == LB.COL_RESPONSE_NEXT else np.nan})
    val = windows[windows[LB.COL_SPLIT] == LB.SPLIT_VAL] if len(windows) else windows
    rows = []
    for split, window_split in SPLIT_WINDOWS.items():
        part = merged[merged[SC.COL_SPLIT] == window_split] if len(merged) else merged
        part_w = windows[windows[LB.COL_SPLIT] == window_split] if len(windows) else windows
        for offset, label_col in label_cols.items():
            labels = part[label_col].fillna(-1).to_numpy(np.int64) if len(part) else np.zeros(0, np.int64)
            base = {EV.COL_VARIANT: variant, EV.COL_SPLIT: split, EV.COL_LABEL_OFFSET: offset}
            probs = part[[SC.COL_P_GO, SC.COL_P_STOP]].to_numpy(np.float64).reshape(-1, 2)
            intention = ((np.stack(part[SC.COL_INTENTION_PROB].to_numpy()).astype(np.float64),
                          part[SC.COL_INTENTION].to_numpy(np.int64)) if len(part) else None)
            sessions = part[SC.COL_SESSION].to_numpy() if len(part) else np.zeros(0, object)
            rows.append({**base, EV.COL_METHOD: EV.RESPONSE_METHOD_MODEL,
                         **_response_row(probs, labels, intention if offset == 0 else None, sessions, params)})
            for method, cols in kin.items():
                fit_labels = val[label_col].fillna(-1).to_numpy(np.int64) if len(val) else np.zeros(0, np.int64)
                model = _logistic_fit(val[cols].to_numpy(np.float64), fit_labels) if len(val) else None
                row = {**base, EV.COL_METHOD: method, EV.COL_WINDOWS: 0}
                if model is not None and len(part_w):
                    x = part_w[cols].to_numpy(np.float64)
                    p = np.full((len(part_w), 2), np.nan)
                    ok = np.all(np.isfinite(x), axis=1)
                    if ok.any():
                        stop = model.predict_proba(x[ok])[:, list(model.classes_).index(LB.RESPONSE_STOP)]
                        p[ok] = np.stack([1.0 - stop, stop], axis=1)
                    row.update(_response_row(p, part_w[label_col].fillna(-1).to_numpy(np.int64),
                                             sessions=part_w[LB.COL_SESSION].to_numpy(), params=params))
                rows.append(row)
    return pd.DataFrame(rows, columns=list(EV.RESPONSE_COLUMNS))


def confusion_table(predictions: pd.DataFrame) -> pd.DataFrame:
    """Response and intention confusion counts over the Test1 windows (long format)."""
    test1 = predictions[(predictions[SC.COL_SPLIT] == LB.SPLIT_TEST1) & (predictions[SC.COL_RESPONSE] >= 0)]
    frames = []
    if len(test1):
        pred_resp = np.where(test1[SC.COL_P_GO].to_numpy() >= test1[SC.COL_P_STOP].to_numpy(), 0, 1)
        frames.append(pd.DataFrame({EV.COL_TASK: EV.TASK_RESPONSE, EV.COL_TRUE: test1[SC.COL_RESPONSE].to_numpy(),
                                    EV.COL_PRED: pred_resp}))
        labelled = test1[test1[SC.COL_INTENTION] >= 0]
        if len(labelled):
            pred_int = np.stack(labelled[SC.COL_INTENTION_PROB].to_numpy()).argmax(axis=1)
            frames.append(pd.DataFrame({EV.COL_TASK: EV.TASK_INTENTION,
                                        EV.COL_TRUE: labelled[SC.COL_INTENTION].to_numpy(), EV.COL_PRED: pred_int}))
    if not frames:
        return pd.DataFrame(columns=list(EV.CONFUSION_COLUMNS))
    long = pd.concat(frames, ignore_index=True)
    out = long.groupby([EV.COL_TASK, EV.COL_TRUE, EV.COL_PRED]).size().reset_index(name=EV.COL_COUNT)
    return out.astype({EV.COL_TRUE: "int8", EV.COL_PRED: "int8", EV.COL_COUNT: "int64"})


# ---------------------------------------------------------------- Test2 ----

# which Test2 sets a clip's interventions cover, by its score `windows` mode (stages/score.py):
# a frame of a set its clip did not score would count as a miss of every method
SETS_SCORED_BY_MODE = {"test2": ("test2", "test2_mid"), "test2_dense": tuple(LB.TEST2_SETS),
                       "all": tuple(LB.TEST2_SETS), "predicted_stop": tuple(LB.TEST2_SETS)}


def set_frames(windows: pd.DataFrame, split: str, set_name: str,
               sampling: dict[str, tuple[str, int]] | None = None) -> pd.DataFrame:
    """The frames of one Test2 set on one split's sessions, with their event key; with
    ``sampling`` (clip_id -> (score windows mode, stride)) only the clips whose mode scored it."""
    flag = LB.TEST2_SETS[set_name]
    if windows.empty or flag not in windows.columns:
        return windows.iloc[0:0].assign(event_key=pd.Series(dtype=str))
    sel = windows[(windows[LB.COL_SPLIT] == SPLIT_WINDOWS[split]) & windows[flag].astype(bool)
                  & windows[LB.COL_CAUSE].isin(TEST2_CAUSES)]
    if sampling:
        covered = [c for c, (mode, _) in sampling.items() if set_name in SETS_SCORED_BY_MODE.get(mode, ())]
        sel = sel[sel[LB.COL_CLIP_ID].isin(covered)]
    sel = sel[np.isfinite(sel[list(LB.RISK_BOX)].to_numpy(np.float64)).all(axis=1)]
    event = sel[LB.COL_EVENT_ID].to_numpy(np.int64) if LB.COL_EVENT_ID in sel else np.full(len(sel), -1)
    # a frame outside any event (possible in test2_dense) is its own unit
    key = [f"{s}/e{e}" if e != LB.NO_EVENT else f"{c}/f{f}" for s, e, c, f in
           zip(sel[LB.COL_SESSION], event, sel[LB.COL_CLIP_ID], sel[LB.COL_WINDOW_END_FRAME])]
    return sel.assign(event_key=key).reset_index(drop=True)


@dataclass(frozen=True)
class FrameResults:
    """Per frame of a set: what every method got, and what its candidates allow."""

    frames: pd.DataFrame            # the set's frames (set_frames), row order of everything below
    correct: dict[str, np.ndarray]  # method -> (F, K) bool correct at IOU_THRESHOLDS
    ceiling: np.ndarray             # (F, K) bool
    chance: np.ndarray              # (F, K) float
    candidates: np.ndarray          # (F,) int
    predicted_stop: np.ndarray      # (F,) bool, the model's P(go) < 0.5


def scored_methods(risk: pd.DataFrame) -> list[str]:
    """SC.METHODS, then the optional methods the risk table holds (the attention read-outs exist
    only for their variants, driver attention only with saliency maps), in SC.ALL_METHODS order."""
    present = set(risk[SC.COL_METHOD].unique()) if len(risk) else set()
    return [m for m in SC.ALL_METHODS if m in SC.METHODS or m in present]


def frame_results(risk: pd.DataFrame, predictions: pd.DataFrame, frames: pd.DataFrame) -> FrameResults:
    keys = list(zip(frames[LB.COL_CLIP_ID], frames[LB.COL_WINDOW_END_FRAME].astype(int)))
    gt = frames[list(LB.RISK_BOX)].to_numpy(np.float64)
    cand_rows = risk[(risk[SC.COL_METHOD] == SC.METHOD_CAUSATION) & risk[SC.COL_CANDIDATE].astype(bool)] \
        if len(risk) else risk
    cand_boxes = {k: g[list(SC.BOX)].to_numpy(np.float64)
                  for k, g in cand_rows.groupby([SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME])} if len(cand_rows) else {}
    cand_ious = [box_iou(cand_boxes[k], g[None])[:, 0] if k in cand_boxes else np.zeros(0)
                 for k, g in zip(keys, gt)]
    ceiling, chance = candidate_ceiling(cand_ious)
    top = risk[(risk[SC.COL_RANK] == 1) & risk[SC.COL_CANDIDATE].astype(bool)] if len(risk) else risk
    picks = {(c, int(f), m): b for c, f, m, b in zip(top[SC.COL_CLIP_ID], top[SC.COL_WINDOW_END_FRAME],
                                                     top[SC.COL_METHOD], top[list(SC.BOX)].to_numpy(np.float64))}
    correct = {}
    for method in scored_methods(risk):
        ious = np.array([float(box_iou(picks[(c, f, method)][None], g[None])[0, 0]) if (c, f, method) in picks
                         else 0.0 for (c, f), g in zip(keys, gt)])
        correct[method] = correct_at_thresholds(ious)
    p_go = {(c, int(f)): p for c, f, p in zip(predictions[SC.COL_CLIP_ID], predictions[SC.COL_WINDOW_END_FRAME],
                                               predictions[SC.COL_P_GO])} if len(predictions) else {}
    base = {(c, int(f)): p for c, f, p in zip(risk[SC.COL_CLIP_ID], risk[SC.COL_WINDOW_END_FRAME],
                                              risk[SC.COL_GO_BASELINE])} if len(risk) else {}
    predicted_stop = np.array([float(p_go.get(k, base.get(k, np.nan))) < 0.5 for k in keys], bool)
    return FrameResults(frames, correct, ceiling, chance, np.array([len(i) for i in cand_ious], np.int64),
                        predicted_stop)


def _summary3(matrix: np.ndarray) -> np.ndarray:
    """(F, K) per-threshold values -> (F, 3): at 0.5, at 0.75, mean over thresholds."""
    m = np.asarray(matrix, dtype=np.float64)
    return np.stack([m[:, I50], m[:, I75], m.mean(axis=1)], axis=1) if len(m) else np.zeros((0, 3))


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


def droid_tables(results: dict[tuple[str, str], FrameResults], variant: str, params: EvaluateParams):
    """(DROID_TABLE, DROID_CURVE_TABLE, PAIRED_TABLE) over every (split, set) of ``results``."""
    rows, curves, paired = [], [], []
    for (split, set_name), res in results.items():
        scen = res.frames[LB.COL_CAUSE].astype(str).to_numpy()
        for subset in EV.SUBSETS:
            in_subset = np.ones(len(scen), bool) if subset == EV.SUBSET_ALL else res.predicted_stop
            for scenario in (*TEST2_CAUSES, EV.SCENARIO_ALL):
                sel = in_subset & ((scen == scenario) if scenario != EV.SCENARIO_ALL else True)
                events = res.frames["event_key"].to_numpy()[sel]
                rs = BS.resampling(events, params.bootstrap, params.bootstrap_seed)
                n = int(sel.sum())
                ceiling = _summary3(res.ceiling[sel]).mean(axis=0) if n else _nan3()
                chance = _summary3(res.chance[sel]).mean(axis=0) if n else _nan3()
                key = {EV.COL_VARIANT: variant, EV.COL_SPLIT: split, EV.COL_SET: set_name, EV.COL_SUBSET: subset,
                       EV.COL_SCENARIO: scenario}
                summaries = {m: _summary3(res.correct[m][sel]) for m in res.correct}
                for method in res.correct:
                    vals = summaries[method]
                    acc = vals.mean(axis=0) if n else _nan3()
                    lo, hi = BS.mean_interval(vals, rs, params.level) if n else (_nan3(), _nan3())
                    with np.errstate(invalid="ignore", divide="ignore"):
                        norm = np.where(ceiling - chance > 0, (acc - chance) / (ceiling - chance), np.nan)
                    row = {**key, EV.COL_METHOD: method, EV.COL_WINDOWS: n, EV.COL_EVENTS: rs.n_groups,
                           EV.COL_CANDIDATES: float(res.candidates[sel].mean()) if n else float("nan")}
                    for j, col in enumerate(EV.ACCURACY_COLUMNS):
                        row[col], row[col + EV.LO], row[col + EV.HI] = float(acc[j]), float(lo[j]), float(hi[j])
                    for cols, values in ((EV.CEILING_COLUMNS, ceiling), (EV.CHANCE_COLUMNS, chance),
                                         (EV.NORM_COLUMNS, norm)):
                        row.update({c: float(v) for c, v in zip(cols, values)})
                    rows.append(row)
                    if subset == EV.SUBSET_ALL:
                        acc_t = res.correct[method][sel].mean(axis=0) if n else np.full(len(IOU_THRESHOLDS), np.nan)
                        ceil_t = res.ceiling[sel].mean(axis=0) if n else acc_t
                        chance_t = res.chance[sel].mean(axis=0) if n else acc_t
                        for t, a, c, r in zip(IOU_THRESHOLDS, acc_t, ceil_t, chance_t):
                            curves.append({EV.COL_VARIANT: variant, EV.COL_SPLIT: split, EV.COL_SET: set_name,
                                           EV.COL_METHOD: method, EV.COL_SCENARIO: scenario, EV.COL_THRESHOLD: t,
                                           EV.COL_ACCURACY: float(a), EV.COL_CEILING: float(c),
                                           EV.COL_CHANCE: float(r)})
                for method, other in paired_comparisons(res.correct):
                    if n:
                        d, lo, hi = BS.paired_difference_interval(summaries[method], summaries[other], rs,
                                                                  params.level)
                    else:
                        d, lo, hi = _nan3(), _nan3(), _nan3()
                    row = {**key, EV.COL_METHOD: method, EV.COL_BASELINE: other,
                           EV.COL_WINDOWS: n, EV.COL_EVENTS: rs.n_groups}
                    for j, col in enumerate(EV.DIFF_COLUMNS):
                        row[col], row[col + EV.LO], row[col + EV.HI] = float(d[j]), float(lo[j]), float(hi[j])
                    paired.append(row)
    return (pd.DataFrame(rows, columns=list(EV.DROID_COLUMNS)),
            pd.DataFrame(curves, columns=list(EV.DROID_CURVE_COLUMNS)),
            pd.DataFrame(paired, columns=list(EV.PAIRED_COLUMNS)))


def placebo_table(risk: pd.DataFrame, results: dict[tuple[str, str], FrameResults], variant: str,
                  params: EvaluateParams) -> pd.DataFrame:
    """The placebo control per (split, set): mean Δ of removing the object vs a same-size hole."""
    rows = []
    cand = risk[(risk[SC.COL_METHOD] == SC.METHOD_CAUSATION) & risk[SC.COL_CANDIDATE].astype(bool)] \
        if len(risk) else risk
    for (split, set_name), res in results.items():
        keys = res.frames[[LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME, "event_key"]]
        sub = cand.merge(keys, left_on=[SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME],
                         right_on=[LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME], how="inner") if len(cand) else cand
        delta = (sub[SC.COL_GO_REMOVED] - sub[SC.COL_GO_BASELINE]).to_numpy(np.float64) if len(sub) else np.zeros(0)
        placebo = (sub[SC.COL_GO_PLACEBO] - sub[SC.COL_GO_BASELINE]).to_numpy(np.float64) if len(sub) else delta
        built = np.isfinite(placebo)
        rs = BS.resampling(sub["event_key"].to_numpy()[built] if len(sub) else np.zeros(0, str),
                           params.bootstrap, params.bootstrap_seed)
        lo, hi = BS.mean_interval(placebo[built], rs, params.level) if built.any() else (_nan3(), _nan3())
        mean = lambda v: float(np.mean(v)) if len(v) else float("nan")  # noqa: E731
        rows.append({EV.COL_VARIANT: variant, EV.COL_SPLIT: split, EV.COL_SET: set_name,
                     EV.COL_CANDIDATES: int(len(sub)), EV.COL_PLACEBOS: int(built.sum()),
                     EV.COL_PLACEBO_CLEAR: mean(sub[SC.COL_PLACEBO_CLEAR].to_numpy(bool)[built]) if len(sub) else
                     float("nan"),
                     EV.COL_MEAN_DELTA: mean(delta), EV.COL_MEAN_ABS_DELTA: mean(np.abs(delta)),
                     EV.COL_MEAN_PLACEBO_DELTA: mean(placebo[built]),
                     EV.COL_MEAN_PLACEBO_DELTA + EV.LO: float(lo[0]), EV.COL_MEAN_PLACEBO_DELTA + EV.HI: float(hi[0]),
                     EV.COL_MEAN_ABS_PLACEBO_DELTA: mean(np.abs(placebo[built]))})
    return pd.DataFrame(rows, columns=list(EV.PLACEBO_COLUMNS))


def agreement_table(risk: pd.DataFrame, results: dict[tuple[str, str], FrameResults], counterfactual,
                    variant: str, match_iou: float = 0.5) -> pd.DataFrame:
    """Counterfactual agreement per (split, set, method) (SynthHDD); empty without a counterfactual table."""
    if counterfactual is None or counterfactual.empty or risk.empty:
        return pd.DataFrame(columns=list(EV.AGREEMENT_COLUMNS))
    gt_groups = {k: g for k, g in counterfactual.groupby([LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME])}
    cand = risk[risk[SC.COL_CANDIDATE].astype(bool)]
    risk_groups = {k: g for k, g in cand.groupby([SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME, SC.COL_METHOD])}
    empty = cand.iloc[0:0]
    rows = []
    for (split, set_name), res in results.items():
        keys = list(zip(res.frames[LB.COL_CLIP_ID], res.frames[LB.COL_WINDOW_END_FRAME].astype(int)))
        sets = [(m, EV.PREDICTED_SET_TOP_K) for m in scored_methods(risk)] + \
            [(SC.METHOD_CAUSATION, EV.PREDICTED_SET_GO_FLIP)]
        for method, pset in sets:
            acc = []
            for key in keys:
                gt = gt_groups.get(key)
                if gt is None:
                    continue
                gt_causal = gt[LB.COL_CAUSAL].to_numpy(bool)
                g = risk_groups.get((*key, method), empty)  # not reached by the score stage: nothing ranked
                if pset == EV.PREDICTED_SET_GO_FLIP:
                    predicted = go_flip(g[SC.COL_GO_BASELINE].to_numpy(), g[SC.COL_GO_REMOVED].to_numpy())
                else:
                    predicted = g[SC.COL_RANK].to_numpy() <= int(gt_causal.sum())
                acc.append(window_agreement(g[list(SC.BOX)].to_numpy(np.float64),
                                            -g[SC.COL_RANK].to_numpy(np.float64), predicted,
                                            gt[list(LB.BOX)].to_numpy(np.float64), gt_causal, match_iou))
            s = summarize_agreement(acc)
            rows.append({EV.COL_VARIANT: variant, EV.COL_SPLIT: split, EV.COL_SET: set_name, EV.COL_METHOD: method,
                         EV.COL_PREDICTED_SET: pset, EV.COL_WINDOWS: s.n, EV.COL_NO_CAUSAL: s.no_causal,
                         EV.COL_TOP1: s.top1, EV.COL_PRECISION: s.precision, EV.COL_RECALL: s.recall,
                         EV.COL_MULTI_CAUSAL: s.multi_causal})
    return pd.DataFrame(rows, columns=list(EV.AGREEMENT_COLUMNS))


def frame_level_windows(risk: pd.DataFrame, sampling: dict[str, tuple[str, int]]) -> pd.DataFrame:
    """The risk rows of the windows that sample their clip evenly (see module note).

    sampling: clip_id -> (score windows mode, frame_stride)."""
    if risk.empty:
        return risk
    ok = np.zeros(len(risk), bool)
    for clip_id, (mode, stride) in sampling.items():
        mine = (risk[SC.COL_CLIP_ID] == clip_id).to_numpy()
        if mode == "all":
            ok |= mine
        elif stride and stride > 0:
            ok |= mine & (risk[SC.COL_WINDOW_END_IDX].to_numpy() % stride == 0)
    return risk[ok]


def frame_level_table(risk: pd.DataFrame, windows: pd.DataFrame, sampling, variant: str,
                      params: EvaluateParams) -> pd.DataFrame:
    """RiskBench-style per-frame metrics of the BCP and range rules (stages/metrics/frame_level.py)."""
    rows = []
    scored = frame_level_windows(risk, sampling)
    cand = scored[(scored[SC.COL_METHOD] == SC.METHOD_CAUSATION) & scored[SC.COL_CANDIDATE].astype(bool)] \
        if len(scored) else scored
    groups = {k: g for k, g in cand.groupby([SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME])} if len(cand) else {}
    scored_keys = set(zip(scored[SC.COL_CLIP_ID], scored[SC.COL_WINDOW_END_FRAME].astype(int))) if len(scored) else set()
    for split, window_split in SPLIT_WINDOWS.items():
        w = windows[(windows[LB.COL_SPLIT] == window_split) & (windows[LB.COL_RESPONSE] >= 0)] if len(windows) \
            else windows
        keys = [k for k in zip(w[LB.COL_CLIP_ID], w[LB.COL_WINDOW_END_FRAME].astype(int)) if k in scored_keys] \
            if len(w) else []
        if len(w):
            w = w.set_index([LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME])
        stop = np.array([w.loc[k, LB.COL_RESPONSE] == LB.RESPONSE_STOP for k in keys], bool)
        gt = (np.stack([w.loc[k, list(LB.RISK_BOX)].to_numpy(np.float64) for k in keys]) if keys
              else np.zeros((0, 4)))
        for rule in (EV.RULE_BCP, EV.RULE_NEAREST_RANGE):
            flagged = []
            for k in keys:
                g = groups.get(k)
                if g is None:
                    flagged.append(np.zeros((0, 4)))
                    continue
                if rule == EV.RULE_BCP:
                    hit = FL.bcp_flags(g[SC.COL_GO_BASELINE].to_numpy(), g[SC.COL_GO_REMOVED].to_numpy(),
                                       params.bcp_go_threshold, params.bcp_delta)
                else:
                    hit = FL.range_flags(g[SC.COL_DISTANCE].to_numpy(), params.range_m)
                flagged.append(g[list(SC.BOX)].to_numpy(np.float64)[hit])
            c = FL.frame_counts(stop, gt, flagged, params.match_iou)
            rows.append({EV.COL_VARIANT: variant, EV.COL_SPLIT: split, EV.COL_RULE: rule, EV.COL_WINDOWS: len(keys),
                         EV.COL_STOP_FRAMES: c.stop_frames, EV.COL_GO_FRAMES: c.go_frames,
                         EV.COL_TRUE_POSITIVE: c.true_positive, EV.COL_FALSE_POSITIVE: c.false_positive,
                         EV.COL_FALSE_NEGATIVE: c.false_negative, EV.COL_PRECISION: c.precision,
                         EV.COL_RECALL: c.recall, EV.COL_F1: c.f1, EV.COL_FALSE_ALARM_RATE: c.false_alarm_rate})
    return pd.DataFrame(rows, columns=list(EV.FRAME_LEVEL_COLUMNS))


def compute_tables(risk, predictions, windows, counterfactual, variant, params: EvaluateParams | None = None,
                   sampling: dict | None = None) -> dict[str, pd.DataFrame]:
    """Every table of schemas/evaluation.py from the concatenated score and label tables."""
    params = params or EvaluateParams()
    results = {(split, set_name): frame_results(risk, predictions, set_frames(windows, split, set_name, sampling))
               for split in EV.SPLITS for set_name in LB.TEST2_SETS}
    droid, curves, paired = droid_tables(results, variant, params)
    return {
        EV.RESPONSE_TABLE: response_table(predictions, windows, variant, params),
        EV.CONFUSION_TABLE: confusion_table(predictions),
        EV.DROID_TABLE: droid,
        EV.DROID_CURVE_TABLE: curves,
        EV.PAIRED_TABLE: paired,
        EV.PLACEBO_TABLE: placebo_table(risk, results, variant, params),
        EV.AGREEMENT_TABLE: agreement_table(risk, results, counterfactual, variant, params.match_iou),
        EV.FRAME_LEVEL_TABLE: frame_level_table(risk, windows, sampling or {}, variant, params),
    }


def run(ctx: StageContext) -> dict:
    params: EvaluateParams = ctx.params
    scores = ctx.inputs["score"]
    if not scores:
        raise ValueError("evaluate: no score artifact among the val/test clips (is any clip in those splits?)")
    risk, predictions = load_score_tables(scores)
    windows, counterfactual = load_label_tables(ctx.inputs.get("labels", {}), scores.keys())
    infos = {c: scores[c].json(SC.SCORE_INFO) for c in scores}
    variant = "+".join(sorted({info.get(SC.INFO_VARIANT, "?") for info in infos.values()}))
    sampling = {c: (info.get(SC.INFO_WINDOWS_MODE, ""), int(info.get(SC.INFO_FRAME_STRIDE, 0) or 0)) for c, info in infos.items()}
    tables = compute_tables(risk, predictions, windows, counterfactual, variant, params, sampling)
    for name, df in tables.items():
        ctx.out.write_table(name, pa.Table.from_pandas(df, preserve_index=False))
    fingerprint = str(risk[SC.COL_MODEL_FINGERPRINT].iloc[0]) if len(risk) else ""
    schema = SC.risk_scores_schema(fingerprint)
    ctx.out.write_table(EV.RISK_SCORES_ALL_TABLE, pa.Table.from_pandas(risk, schema=schema, preserve_index=False)
                        if len(risk) else schema.empty_table())
    droid = tables[EV.DROID_TABLE]
    main = droid[(droid[EV.COL_SPLIT] == EV.SPLIT_TEST) & (droid[EV.COL_SET] == EV.SET_DEFAULT)
                 & (droid[EV.COL_SUBSET] == EV.SUBSET_ALL) & (droid[EV.COL_SCENARIO] == EV.SCENARIO_ALL)]
    summary = {"clips": len(scores), "test2_frames": int(main[EV.COL_WINDOWS].max()) if len(main) else 0}
    for method, macc in zip(main[EV.COL_METHOD], main[EV.COL_MACC]):
        summary[f"macc_{method}"] = float(macc)
    return summary


STAGE = Stage(
    name="evaluate",
    run=run,
    version="3",
    inputs=("score", "labels"),
    params=EvaluateParams,
    fan_in=True,
    splits=("val", "test"),
    schema_version=EV.SCHEMA_VERSION,
    description="Test1 response + ego-kinematics rows, Test2 sets with intervals, ceilings, placebo, "
                "counterfactual agreement, frame-level metrics (tables only; the `report` stage draws them)",
)
