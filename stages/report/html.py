"""The static HTML report: metric tables and figures in one self-contained file.

No server and no external assets: figures are embedded as PNG data URIs (and
also returned as bytes so that the caller can write them beside the HTML).
Every table and figure has a stable ``id`` (``table-<name>``, ``fig-<name>``)
listed in REPORT_TABLES / the returned figure names, which is what the tests
check and what a reader can link to.

Layout (test sessions; the val sessions' numbers are in the Parquet tables):
1. Driver response (Test1) — paper Table 2 with the ego-kinematics rows; PR
   curves; confusion matrices.
2. Risk object identification (Test2) — paper Table 4, one block per scenario
   (stages/report/paper_tables.py), for the test2 set, its predicted-Stop
   subset, test2_mid and test2_dense; paired differences; the placebo control;
   accuracy vs IoU.
3. Counterfactual agreement (SynthHDD only) and frame-level metrics.
4. Sessions — a linked page per session (stages/report/sessions.py).
5. Sample windows — Fig. 8 (risk-score bars, no-intervention Go line) and
   Fig. 7 (Causation vs Correlation picks vs ground truth).

Sample windows: up to ``samples`` Test2 windows that have scored tracklets,
evenly spaced over the (clip, window end frame) order — deterministic, and not
cherry-picked.
"""
from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd

from schemas import evaluation as EV
from schemas import fidelity as FI
from schemas import labels as LB
from schemas import report as RP
from schemas import scores as SC
from schemas.hdd_layout import INTENTION_CLASSES, RESPONSE_CLASSES
from stages.metrics.fidelity import fidelity_caption, fidelity_rows
from stages.report import paper_tables as PT
from stages.report.sessions import session_pages, sessions_index_html

REPORT_TABLES = (EV.RESPONSE_TABLE, EV.DROID_TABLE, EV.PAIRED_TABLE, EV.PLACEBO_TABLE, EV.AGREEMENT_TABLE,
                 EV.FRAME_LEVEL_TABLE)
FIG_ACCURACY_CURVES = "accuracy_vs_iou"
FIG_RESPONSE_PR = "response_pr"
FIG_CONFUSION_RESPONSE = "confusion_response"
FIG_CONFUSION_INTENTION = "confusion_intention"
FIG_RISK_PREFIX = "risk_scores_"   # + sample number (Fig. 8)
FIG_PICKS_PREFIX = "picks_"        # + sample number (Fig. 7)

# frame_getter(clip_id, sampled_idx) -> (image (H, W, 3) uint8, scale (2,) source px -> image px) or None
FrameGetter = Callable[[str, int], "tuple[np.ndarray, np.ndarray] | None"]


@dataclass
class Report:
    html: str
    figures: dict[str, bytes] = field(default_factory=dict)  # name -> PNG
    pages: dict[str, str] = field(default_factory=dict)      # file name -> html: a page per session

    def files(self) -> dict[str, bytes]:
        """Every file of the report by its name in the report's folder: the page, figures, session pages."""
        return {RP.REPORT_FILE: self.html.encode(),
                **{f"{RP.FIGURE_PREFIX}{name}.png": png for name, png in self.figures.items()},
                **{name: page.encode() for name, page in self.pages.items()}}


def _fmt(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "—" if not np.isfinite(value) else f"{value:.3f}"
    return html.escape(str(value))


def _table_html(df: pd.DataFrame, table_id: str, caption: str) -> str:
    if df is None or df.empty:
        body = "<p><em>no rows</em></p>"
    else:
        head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
        rows = "".join("<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in row) + "</tr>"
                       for row in df.itertuples(index=False))
        body = f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"
    return f'<section id="table-{table_id}"><h3>{html.escape(caption)}</h3>{body}</section>'


def _figure_html(name: str, png: bytes, caption: str) -> str:
    data = base64.b64encode(png).decode()
    return (f'<figure id="fig-{name}"><img alt="{html.escape(name)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _only(df: pd.DataFrame | None, **eq) -> pd.DataFrame | None:
    """Rows of ``df`` whose columns equal the given values (columns it lacks are ignored)."""
    if df is None or df.empty:
        return df
    keep = np.ones(len(df), bool)
    for col, value in eq.items():
        if col in df.columns:
            keep &= (df[col] == value).to_numpy()
    return df[keep]


def droid_paper_layout(droid: pd.DataFrame) -> pd.DataFrame:
    """DROID_TABLE (one split, set and subset) pivoted as the paper's Table 4: one row per
    (variant, method), columns scenario x {n, Acc@0.5, Acc@0.75, mAcc}."""
    if droid is None or droid.empty:
        return pd.DataFrame()
    wide = droid.pivot_table(index=[EV.COL_VARIANT, EV.COL_METHOD], columns=EV.COL_SCENARIO,
                             values=[EV.COL_ACC_50, EV.COL_ACC_75, EV.COL_MACC, EV.COL_WINDOWS], sort=False,
                             dropna=False)
    scenarios = list(dict.fromkeys(droid[EV.COL_SCENARIO]))
    out = pd.DataFrame(index=wide.index)
    for s in scenarios:
        for metric, label in ((EV.COL_WINDOWS, "n"), (EV.COL_ACC_50, "Acc@0.5"), (EV.COL_ACC_75, "Acc@0.75"),
                              (EV.COL_MACC, "mAcc")):
            if (metric, s) in wide.columns:
                out[f"{s} {label}"] = wide[(metric, s)].to_numpy()
    return out.reset_index()


def _table4_html(droid: pd.DataFrame, set_name: str, subset: str, table_id: str, title: str) -> str:
    blocks = PT.table4_blocks(droid, EV.SPLIT_TEST, set_name, subset)
    parts = [f'<section id="table-{table_id}"><h3>{html.escape(title)}</h3>']
    if not blocks:
        parts.append("<p><em>no rows</em></p>")
    for caption, block in blocks:
        parts.append(_table_html(block, f"{table_id}-{caption.split(':')[0].replace(' ', '_')}", caption))
    parts.append("</section>")
    return "".join(parts)


def _confusion_matrix(confusion: pd.DataFrame, task: str, n: int) -> np.ndarray:
    m = np.zeros((n, n), np.int64)
    if confusion is None or confusion.empty:
        return m
    sub = confusion[confusion[EV.COL_TASK] == task]
    for t, p, c in zip(sub[EV.COL_TRUE], sub[EV.COL_PRED], sub[EV.COL_COUNT]):
        if 0 <= t < n and 0 <= p < n:
            m[int(t), int(p)] += int(c)
    return m


def sample_windows(risk: pd.DataFrame, samples: int) -> list[tuple[str, int]]:
    """Up to ``samples`` (clip_id, window_end_frame) Test2 windows, evenly spaced."""
    if risk is None or risk.empty or samples <= 0:
        return []
    test2 = risk[risk[SC.COL_TEST2]]
    keys = sorted(set(zip(test2[SC.COL_CLIP_ID], test2[SC.COL_WINDOW_END_FRAME].astype(int))))
    if not keys:
        return []
    picks = np.unique(np.linspace(0, len(keys) - 1, num=min(samples, len(keys))).round().astype(int))
    return [keys[i] for i in picks]


def _sample_sections(risk, windows, frame_getter, samples, figs) -> list[str]:
    from stages.report import figures

    parts = []
    for n, (clip_id, end_frame) in enumerate(sample_windows(risk, samples)):
        rows = risk[(risk[SC.COL_CLIP_ID] == clip_id) & (risk[SC.COL_WINDOW_END_FRAME] == end_frame)]
        causation = rows[rows[SC.COL_METHOD] == SC.METHOD_CAUSATION].sort_values(SC.COL_TRACK_ID)
        correlation = rows[rows[SC.COL_METHOD] == SC.METHOD_CORRELATION]
        end_idx = int(causation[SC.COL_WINDOW_END_IDX].iloc[0])
        got = frame_getter(clip_id, end_idx) if frame_getter else None
        if got is None:
            continue
        image, scale = got
        gt = None
        if windows is not None and not windows.empty:
            w = windows[(windows[LB.COL_CLIP_ID] == clip_id) & (windows[LB.COL_WINDOW_END_FRAME] == end_frame)]
            if len(w):
                gt = w[list(LB.RISK_BOX)].to_numpy(float)[0]
                cause = str(w[LB.COL_CAUSE].iloc[0])
            else:
                cause = ""
        else:
            cause = ""
        boxes = causation[list(SC.BOX)].to_numpy(float)
        title = f"{clip_id} frame {end_frame} {cause}"
        name = f"{FIG_RISK_PREFIX}{n}"
        figs[name] = figures.risk_score_figure(
            image, scale, causation[SC.COL_TRACK_ID].to_numpy(), boxes,
            causation[SC.COL_GO_REMOVED].to_numpy(float), float(causation[SC.COL_GO_BASELINE].iloc[0]), gt, title)
        parts.append(_figure_html(name, figs[name], f"Risk scores (Fig. 8 style): {title}"))

        def top(df):
            best = df[df[SC.COL_RANK] == 1]
            return best[list(SC.BOX)].to_numpy(float)[0] if len(best) else None

        name = f"{FIG_PICKS_PREFIX}{n}"
        figs[name] = figures.picks_figure(image, scale, gt, top(causation), top(correlation), title)
        parts.append(_figure_html(name, figs[name],
                                  f"Causation (green) vs Correlation (blue) vs ground truth (red): {title}"))
    return parts


def build_report(tables: dict[str, pd.DataFrame], risk: pd.DataFrame, predictions: pd.DataFrame,
                 windows: pd.DataFrame | None, frame_getter: FrameGetter | None, samples: int = 6,
                 title: str = "DROID report", fidelity: dict | None = None) -> Report:
    """Render the report.

    tables: EV table name -> DataFrame; risk: all risk_scores rows; predictions:
    all PREDICTIONS_TABLE rows; windows: the labels windows (for GT boxes and causes);
    fidelity: the `fidelity` artifact's FIDELITY_SUMMARY (schemas/fidelity.py), where
    the catalog renders SynthHDD counterfactual clips.
    """
    from stages.report import figures  # matplotlib: only when a report is drawn

    figs: dict[str, bytes] = {}
    parts = [f"<h1>{html.escape(title)}</h1>"]

    parts.append("<h2>Driver response prediction (Test1)</h2>")
    parts.append(_table_html(PT.table2(tables.get(EV.RESPONSE_TABLE)), EV.RESPONSE_TABLE,
                             "Paper Table 2 on the test sessions: the model and the ego-kinematics baselines "
                             "(fitted on val; no pixels), label at the window's last frame (t) and the next "
                             "(t+1); perplexity = mean NLL, nats"))
    test1 = predictions
    if predictions is not None and not predictions.empty:
        test1 = predictions[(predictions[SC.COL_SPLIT] == LB.SPLIT_TEST1) & (predictions[SC.COL_RESPONSE] >= 0)]
    if test1 is not None and not test1.empty:
        figs[FIG_RESPONSE_PR] = figures.pr_curves_figure(test1[SC.COL_P_GO], test1[SC.COL_P_STOP],
                                                         test1[SC.COL_RESPONSE])
        parts.append(_figure_html(FIG_RESPONSE_PR, figs[FIG_RESPONSE_PR], "Response precision-recall (Test1)"))
    confusion = tables.get(EV.CONFUSION_TABLE)
    for name, task, labels in ((FIG_CONFUSION_RESPONSE, EV.TASK_RESPONSE, RESPONSE_CLASSES),
                               (FIG_CONFUSION_INTENTION, EV.TASK_INTENTION, INTENTION_CLASSES)):
        m = _confusion_matrix(confusion, task, len(labels))
        if m.sum():
            figs[name] = figures.confusion_figure(m, labels, f"{task} confusion (Test1)")
            parts.append(_figure_html(name, figs[name], f"{task} confusion matrix, rows = truth (Test1)"))

    parts.append("<h2>Risk object identification (Test2)</h2>")
    droid = tables.get(EV.DROID_TABLE)
    parts.append(_table4_html(droid, EV.SET_DEFAULT, EV.SUBSET_ALL, EV.DROID_TABLE,
                              "Paper Table 4 on test2 (one frame per Stop event and risk object); correct = "
                              "IoU > threshold; 95% intervals resampled by event"))
    parts.append(_table4_html(droid, EV.SET_DEFAULT, EV.SUBSET_PREDICTED_STOP, f"{EV.DROID_TABLE}-predicted_stop",
                              "test2, only the frames the model itself predicts Stop on"))
    for set_name in ("test2_mid", "test2_dense"):
        parts.append(_table_html(droid_paper_layout(_only(droid, split=EV.SPLIT_TEST, set=set_name,
                                                          subset=EV.SUBSET_ALL)),
                                 f"{EV.DROID_TABLE}-{set_name}", f"Table 4 layout on {set_name}"))
    parts.append(_table_html(PT.paired_block(tables.get(EV.PAIRED_TABLE)), EV.PAIRED_TABLE,
                             "Paired differences on test2 (same frames, same bootstrap draws), all scenarios"))
    parts.append(_table_html(_only(tables.get(EV.PLACEBO_TABLE), split=EV.SPLIT_TEST), EV.PLACEBO_TABLE,
                             "Placebo control: P(go) change from removing each candidate vs a same-size hole "
                             "where there is no object"))
    curves = _only(tables.get(EV.DROID_CURVE_TABLE), split=EV.SPLIT_TEST, set=EV.SET_DEFAULT)
    if curves is not None and not curves.empty:
        figs[FIG_ACCURACY_CURVES] = figures.accuracy_curves_figure(curves)
        parts.append(_figure_html(FIG_ACCURACY_CURVES, figs[FIG_ACCURACY_CURVES],
                                  "Accuracy vs IoU threshold per scenario (test2)"))

    parts.append("<h2>Counterfactual agreement (SynthHDD)</h2>")
    parts.append(_table_html(_only(tables.get(EV.AGREEMENT_TABLE), split=EV.SPLIT_TEST), EV.AGREEMENT_TABLE,
                             "Ranking vs counterfactual ground truth (top-1, precision/recall of the causal set)"))
    parts.append(_table_html(_only(tables.get(EV.FRAME_LEVEL_TABLE), split=EV.SPLIT_TEST), EV.FRAME_LEVEL_TABLE,
                             "Frame-level (RiskBench style): per-object precision/recall/F1 inside Stop frames, "
                             "false-alarm rate on Go frames"))

    parts.append("<h2>Intervention fidelity (SynthHDD counterfactual video)</h2>")
    if fidelity:
        parts.append(_table_html(fidelity_rows(fidelity), FI.FIDELITY_TABLE,
                                 fidelity_caption(fidelity) + "; P(go) after masking vs on the window rendered "
                                 "without the object (removed) and with the ego re-simulated without it; "
                                 "95% intervals resampled by session"))
    else:
        parts.append("<p><em>no counterfactual clips: a synth source renders them with "
                     "<code>counterfactual_video</code></em></p>")

    parts.append("<h2>Sessions</h2>")
    parts.append(sessions_index_html(risk))

    parts.append("<h2>Sample windows</h2>")
    samples_html = _sample_sections(risk, windows, frame_getter, samples, figs)
    parts.extend(samples_html or ["<p><em>no scored Test2 window</em></p>"])

    style = ("body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
             "font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
             "figure{display:inline-block;margin:6px}img{max-width:100%}")
    doc = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
           f"<style>{style}</style></head><body>{''.join(parts)}</body></html>")
    return Report(html=doc, figures=figs, pages=session_pages(risk, windows, title))
