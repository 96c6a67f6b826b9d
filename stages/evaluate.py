"""`evaluate` stage (fan-in over the test clips): metric tables, figures and the HTML report.

Reads every test clip's `score` artifact (risk_scores + predictions), its
`labels` (windows, counterfactual ground truth) and its `frames` (only the few
frames shown in the report).  Writes the tables of schemas/evaluation.py, the
figures and the report.

Choices where the paper is silent:
- Test1 = the windows whose split is ``test1`` and whose response is labelled
  (on SynthHDD/HDD the test clips' windows).  Intention mAP is reported both
  with and without the background class.
- Test2 = the windows flagged ``test2`` whose cause is one of the four
  scenarios and whose ground-truth risk box is finite.  A window the score
  stage did not intervene on (no tracklet, or not predicted Stop in the
  ``predicted_stop`` mode) counts as a miss (IoU 0) for every method: the
  denominator is always every Test2 window.
- The pick of a method is its rank-1 tracklet; IoU against the window's risk
  box, both in source px.
- Counterfactual agreement: see stages/metrics/droid.py; the predicted causal
  set is the top-k (k = number of causal objects) for every method, and also
  the "go_flip" set for Causation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.stage import Stage, StageContext
from schemas import evaluation as EV
from schemas import frames as FR
from schemas import labels as LB
from schemas import scores as SC
from schemas.hdd_layout import TEST2_CAUSES
from stages.metrics import response as RM
from stages.metrics.droid import (
    IOU_THRESHOLDS,
    box_iou,
    droid_accuracy,
    summarize_agreement,
    window_agreement,
)
from stages.report.html import build_report


@dataclass(frozen=True)
class EvaluateParams:
    samples: int = 6           # sample windows shown in the report (Fig. 7 / Fig. 8)
    match_iou: float = 0.5     # tracklet <-> ground-truth instance match threshold (counterfactual)


# ---------------------------------------------------------------- Test1 ----

def response_table(predictions: pd.DataFrame, variant: str) -> pd.DataFrame:
    """Paper Table 2 columns from the baseline predictions of the Test1 windows."""
    test1 = predictions[(predictions[SC.COL_SPLIT] == "test1") & (predictions[SC.COL_RESPONSE] >= 0)]
    probs = test1[[SC.COL_P_GO, SC.COL_P_STOP]].to_numpy(np.float64).reshape(-1, 2)
    labels = test1[SC.COL_RESPONSE].to_numpy(np.int64)
    row = {EV.COL_VARIANT: variant, EV.COL_SPLIT: "test1", EV.COL_WINDOWS: int(len(test1))}
    if len(test1):
        m = RM.response_metrics(probs, labels)
        intention_probs = np.stack(test1[SC.COL_INTENTION_PROB].to_numpy()).astype(np.float64)
        intention = test1[SC.COL_INTENTION].to_numpy(np.int64)
        row.update({
            EV.COL_PERPLEXITY: m["perplexity"], EV.COL_MACRO_ACCURACY: m["macro_accuracy"],
            EV.COL_MICRO_ACCURACY: m["micro_accuracy"], EV.COL_RESPONSE_MAP: m["response_map"],
            EV.COL_INTENTION_MAP: RM.intention_map(intention_probs, intention).value,
            EV.COL_INTENTION_MAP_NO_BG: RM.intention_map(intention_probs, intention, include_background=False).value,
        })
    return pd.DataFrame([row], columns=list(EV.RESPONSE_COLUMNS))


def confusion_table(predictions: pd.DataFrame) -> pd.DataFrame:
    """Response and intention confusion counts over the Test1 windows (long format)."""
    test1 = predictions[(predictions[SC.COL_SPLIT] == "test1") & (predictions[SC.COL_RESPONSE] >= 0)]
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

def test2_windows(windows: pd.DataFrame) -> pd.DataFrame:
    """The evaluable Test2 windows: flagged, one of the four scenarios, finite GT box."""
    if windows.empty:
        return windows
    ok = windows[LB.COL_TEST2].astype(bool) & windows[LB.COL_CAUSE].isin(TEST2_CAUSES)
    ok &= np.isfinite(windows[list(LB.RISK_BOX)].to_numpy(np.float64)).all(axis=1)
    return windows[ok]


def droid_picks(risk: pd.DataFrame, windows: pd.DataFrame) -> pd.DataFrame:
    """One row per (Test2 window, method): scenario and IoU of the rank-1 pick (0 if none)."""
    test2 = test2_windows(windows)
    top = risk[risk[SC.COL_RANK] == 1] if len(risk) else risk
    by_key = {(c, int(f), m): row for c, f, m, row in
              zip(top[SC.COL_CLIP_ID], top[SC.COL_WINDOW_END_FRAME], top[SC.COL_METHOD],
                  top[list(SC.BOX)].to_numpy(np.float64))} if len(top) else {}
    rows = []
    for clip_id, end_frame, cause, gt in zip(test2[LB.COL_CLIP_ID], test2[LB.COL_WINDOW_END_FRAME],
                                              test2[LB.COL_CAUSE], test2[list(LB.RISK_BOX)].to_numpy(np.float64)):
        for method in SC.METHODS:
            box = by_key.get((clip_id, int(end_frame), method))
            iou = float(box_iou(box[None], gt[None])[0, 0]) if box is not None else 0.0
            rows.append({LB.COL_CLIP_ID: clip_id, LB.COL_WINDOW_END_FRAME: int(end_frame), EV.COL_METHOD: method,
                         EV.COL_SCENARIO: cause, "iou": iou, "picked": box is not None})
    return pd.DataFrame(rows, columns=[LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME, EV.COL_METHOD, EV.COL_SCENARIO,
                                       "iou", "picked"])


def droid_tables(picks: pd.DataFrame, variant: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(DROID_TABLE, DROID_CURVE_TABLE): per method x scenario (+ "all")."""
    rows, curves = [], []
    for method in SC.METHODS:
        mine = picks[picks[EV.COL_METHOD] == method]
        for scenario in (*TEST2_CAUSES, EV.SCENARIO_ALL):
            sub = mine if scenario == EV.SCENARIO_ALL else mine[mine[EV.COL_SCENARIO] == scenario]
            acc = droid_accuracy(sub["iou"].to_numpy())
            rows.append({EV.COL_VARIANT: variant, EV.COL_METHOD: method, EV.COL_SCENARIO: scenario,
                         EV.COL_WINDOWS: acc.n, EV.COL_ACC_50: acc.acc_50, EV.COL_ACC_75: acc.acc_75,
                         EV.COL_MACC: acc.macc})
            for t, a in zip(IOU_THRESHOLDS, acc.curve):
                curves.append({EV.COL_VARIANT: variant, EV.COL_METHOD: method, EV.COL_SCENARIO: scenario,
                               EV.COL_THRESHOLD: t, EV.COL_ACCURACY: a})
    return (pd.DataFrame(rows, columns=list(EV.DROID_COLUMNS)),
            pd.DataFrame(curves, columns=list(EV.DROID_CURVE_COLUMNS)))


def agreement_table(risk: pd.DataFrame, windows: pd.DataFrame, counterfactual: pd.DataFrame, variant: str,
                    match_iou: float = 0.5) -> pd.DataFrame:
    """Counterfactual agreement per method (SynthHDD); empty without a counterfactual table."""
    if counterfactual is None or counterfactual.empty or risk.empty:
        return pd.DataFrame(columns=list(EV.AGREEMENT_COLUMNS))
    test2 = test2_windows(windows)
    keys = set(zip(test2[LB.COL_CLIP_ID], test2[LB.COL_WINDOW_END_FRAME].astype(int)))
    gt_groups = {k: g for k, g in counterfactual.groupby([LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME])}
    risk_groups = {k: g for k, g in risk.groupby([SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME, SC.COL_METHOD])}
    results = {(m, s): [] for m in SC.METHODS for s in (EV.PREDICTED_SET_TOP_K,)}
    results[(SC.METHOD_CAUSATION, EV.PREDICTED_SET_GO_FLIP)] = []
    for clip_id, end_frame in sorted(keys):
        gt = gt_groups.get((clip_id, end_frame))
        if gt is None:
            continue
        gt_boxes = gt[list(LB.BOX)].to_numpy(np.float64)
        gt_causal = gt[LB.COL_CAUSAL].to_numpy(bool)
        k = int(gt_causal.sum())
        for (method, pset), acc in results.items():
            g = risk_groups.get((clip_id, end_frame, method))
            if g is None:  # not intervened on: nothing ranked, nothing predicted
                g = risk.iloc[0:0]
            boxes = g[list(SC.BOX)].to_numpy(np.float64)
            scores = g[SC.COL_RISK_SCORE].to_numpy(np.float64)
            if pset == EV.PREDICTED_SET_GO_FLIP:
                predicted = g[SC.COL_GO_REMOVED].to_numpy(np.float64) > 0.5
            else:
                predicted = g[SC.COL_RANK].to_numpy() <= k
            acc.append(window_agreement(boxes, scores, predicted, gt_boxes, gt_causal, match_iou))
    rows = []
    for (method, pset), acc in results.items():
        s = summarize_agreement(acc)
        rows.append({EV.COL_VARIANT: variant, EV.COL_METHOD: method, EV.COL_WINDOWS: s.n, EV.COL_TOP1: s.top1,
                     EV.COL_PRECISION: s.precision, EV.COL_RECALL: s.recall, EV.COL_MULTI_CAUSAL: s.multi_causal,
                     EV.COL_PREDICTED_SET: pset})
    return pd.DataFrame(rows, columns=list(EV.AGREEMENT_COLUMNS))


# ---------------------------------------------------------------- loading ----

def _concat(frames: list[pd.DataFrame], columns) -> pd.DataFrame:
    frames = [f for f in frames if f is not None and len(f)]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=list(columns))


def load_score_tables(score_readers) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(risk_scores, predictions) of every clip, concatenated."""
    risk, preds = [], []
    for clip_id in sorted(score_readers):
        reader = score_readers[clip_id]
        risk.append(reader.table(SC.RISK_SCORES_TABLE).to_pandas())
        preds.append(reader.table(SC.PREDICTIONS_TABLE).to_pandas())
    return _concat(risk, SC.RISK_SCORES_COLUMNS), _concat(preds, SC.PREDICTIONS_COLUMNS)


def load_label_tables(label_readers, clip_ids) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(windows, counterfactual) of the given clips; counterfactual gains a clip_id column."""
    windows, cf = [], []
    for clip_id in sorted(clip_ids):
        reader = label_readers.get(clip_id)
        if reader is None:
            continue
        if reader.exists(LB.WINDOWS_TABLE):
            windows.append(reader.table(LB.WINDOWS_TABLE).to_pandas())
        if reader.exists(LB.COUNTERFACTUAL_TABLE):
            table = reader.table(LB.COUNTERFACTUAL_TABLE).to_pandas()
            table[LB.COL_CLIP_ID] = clip_id
            cf.append(table)
    return _concat(windows, (LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME)), (pd.concat(cf, ignore_index=True)
                                                                         if cf else None)


def frame_getter(frames_readers):
    """(clip_id, sampled_idx) -> (perception-size RGB, source px -> image px scale)."""
    def get(clip_id: str, idx: int):
        reader = frames_readers.get(clip_id) if frames_readers else None
        if reader is None:
            return None
        attrs = reader.attrs()
        image = np.asarray(reader.array(FR.RGB_PERCEPTION)[idx])
        sw, sh = attrs[FR.ATTR_SOURCE_SIZE]
        return image, np.array([image.shape[1] / sw, image.shape[0] / sh])
    return get


def compute_tables(risk, predictions, windows, counterfactual, variant, match_iou=0.5) -> dict[str, pd.DataFrame]:
    picks = droid_picks(risk, windows)
    droid, curves = droid_tables(picks, variant)
    return {
        EV.RESPONSE_TABLE: response_table(predictions, variant),
        EV.CONFUSION_TABLE: confusion_table(predictions),
        EV.DROID_TABLE: droid,
        EV.DROID_CURVE_TABLE: curves,
        EV.AGREEMENT_TABLE: agreement_table(risk, windows, counterfactual, variant, match_iou),
    }


def run(ctx: StageContext) -> dict:
    params: EvaluateParams = ctx.params
    scores = ctx.inputs["score"]
    if not scores:
        raise ValueError("evaluate: no score artifact among the test clips (is any clip in the test split?)")
    risk, predictions = load_score_tables(scores)
    windows, counterfactual = load_label_tables(ctx.inputs.get("labels", {}), scores.keys())
    variants = {scores[c].json(SC.SCORE_INFO).get("variant", "?") for c in scores}
    variant = "+".join(sorted(variants))
    tables = compute_tables(risk, predictions, windows, counterfactual, variant, params.match_iou)
    for name, df in tables.items():
        ctx.out.write_table(name, pa.Table.from_pandas(df, preserve_index=False))
    fingerprint = str(risk[SC.COL_MODEL_FINGERPRINT].iloc[0]) if len(risk) else ""
    schema = SC.risk_scores_schema(fingerprint)
    ctx.out.write_table(EV.RISK_SCORES_ALL_TABLE, pa.Table.from_pandas(risk, schema=schema, preserve_index=False)
                        if len(risk) else schema.empty_table())
    report = build_report(tables, risk, predictions, windows, frame_getter(ctx.inputs.get("frames")),
                          params.samples, title=f"DROID report — {variant}")
    ctx.out.write_bytes(EV.REPORT_FILE, report.html.encode())
    for name, png in report.figures.items():
        ctx.out.write_bytes(f"{EV.FIGURE_PREFIX}{name}.png", png)
    droid = tables[EV.DROID_TABLE]
    summary = {"clips": len(scores), "test2_windows": int(droid[EV.COL_WINDOWS].max()) if len(droid) else 0}
    for method in SC.METHODS:
        row = droid[(droid[EV.COL_METHOD] == method) & (droid[EV.COL_SCENARIO] == EV.SCENARIO_ALL)]
        if len(row):
            summary[f"macc_{method}"] = float(row[EV.COL_MACC].iloc[0])
    return summary


STAGE = Stage(
    name="evaluate",
    run=run,
    version="1",
    inputs=("score", "labels", "frames"),
    params=EvaluateParams,
    fan_in=True,
    splits=("test",),
    schema_version=EV.SCHEMA_VERSION,
    code=("stages.metrics.droid", "stages.metrics.response", "stages.report.html", "stages.report.figures"),
    description="Test1 response metrics, Test2 DROID accuracy, counterfactual agreement, HTML report",
)
