"""The paper's tables as text-cell DataFrames, shared by `pipeline summary` and the HTML report.

Table 2 (driver response) and Table 4 (risk object identification) in the
paper's layout, every number with its n, every accuracy with its 95 % event
bootstrap interval, a scenario with no frames shown as "—" (never 0.000).
Table 4 is one block per scenario (the paper's column groups): rows are the
methods, columns Acc@0.5 / Acc@0.75 / mAcc with intervals and the normalised
mAcc; the block's caption line gives frames, events, candidates per frame,
the perception ceiling and the chance level.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from schemas import evaluation as EV
from schemas.hdd_layout import TEST2_CAUSES

DASH = "—"


def num(value, digits: int = 3) -> str:
    """A number, or "—" for NaN / None."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return DASH
    return f"{v:.{digits}f}" if np.isfinite(v) else DASH


def with_interval(value, lo, hi, digits: int = 3) -> str:
    """'0.523 [0.410, 0.630]', or just the value without an interval, or "—"."""
    if num(value, digits) == DASH:
        return DASH
    if num(lo, digits) == DASH or num(hi, digits) == DASH:
        return num(value, digits)
    return f"{num(value, digits)} [{num(lo, digits)}, {num(hi, digits)}]"


def table2(response: pd.DataFrame, split: str = EV.SPLIT_TEST) -> pd.DataFrame:
    """Paper Table 2 rows of one split (model and ego-kinematics baselines, both label offsets), with the
    session-bootstrap interval where the table has one."""
    if response is None or response.empty:
        return pd.DataFrame()
    sub = response[response[EV.COL_SPLIT] == split]
    cols = [(EV.COL_PERPLEXITY, "perplexity"), (EV.COL_MACRO_ACCURACY, "macro acc"),
            (EV.COL_MICRO_ACCURACY, "micro acc"), (EV.COL_RESPONSE_MAP, "response mAP"),
            (EV.COL_STOP_AUC, "Stop AUC"), (EV.COL_INTENTION_MAP, "intention mAP")]
    rows = []
    for r in sub.itertuples(index=False):
        d = r._asdict()
        rows.append({"method": d[EV.COL_METHOD], "label": "t" if d[EV.COL_LABEL_OFFSET] == 0 else
                     f"t+{d[EV.COL_LABEL_OFFSET]}", "n": int(d[EV.COL_WINDOWS])
                     if np.isfinite(d[EV.COL_WINDOWS]) else 0,
                     **{label: with_interval(d[c], d.get(c + EV.LO), d.get(c + EV.HI)) for c, label in cols}})
    return pd.DataFrame(rows)


def table4_blocks(droid: pd.DataFrame, split: str = EV.SPLIT_TEST, set_name: str = EV.SET_DEFAULT,
                  subset: str = EV.SUBSET_ALL) -> list[tuple[str, pd.DataFrame]]:
    """[(caption, block)] per scenario (the four causes, then all) of one (split, set, subset)."""
    if droid is None or droid.empty:
        return []
    sub = droid[(droid[EV.COL_SPLIT] == split) & (droid[EV.COL_SET] == set_name) & (droid[EV.COL_SUBSET] == subset)]
    out = []
    for scenario in (*TEST2_CAUSES, EV.SCENARIO_ALL):
        rows = sub[sub[EV.COL_SCENARIO] == scenario]
        if rows.empty:
            continue
        first = rows.iloc[0]
        n = int(first[EV.COL_WINDOWS])
        caption = (f"{scenario}: n = {n} frames, {int(first[EV.COL_EVENTS])} events, "
                   f"{num(first[EV.COL_CANDIDATES], 2)} candidates/frame, perception ceiling mAcc "
                   f"{num(first[EV.COL_CEILING_MACC])} (Acc@0.5 {num(first[EV.COL_CEILING_50])}), chance mAcc "
                   f"{num(first[EV.COL_CHANCE_MACC])}")
        block = pd.DataFrame([{
            "method": r[EV.COL_METHOD],
            "Acc@0.5": with_interval(r[EV.COL_ACC_50], r[EV.COL_ACC_50 + EV.LO], r[EV.COL_ACC_50 + EV.HI]),
            "Acc@0.75": with_interval(r[EV.COL_ACC_75], r[EV.COL_ACC_75 + EV.LO], r[EV.COL_ACC_75 + EV.HI]),
            "mAcc": with_interval(r[EV.COL_MACC], r[EV.COL_MACC + EV.LO], r[EV.COL_MACC + EV.HI]),
            "norm mAcc": num(r[EV.COL_NORM_MACC]),
        } for _, r in rows.iterrows()])
        out.append((caption, block))
    return out


def paired_block(paired: pd.DataFrame, split: str = EV.SPLIT_TEST, set_name: str = EV.SET_DEFAULT,
                 subset: str = EV.SUBSET_ALL, scenario: str = EV.SCENARIO_ALL) -> pd.DataFrame:
    """Each paired comparison of stages/evaluate.py (causal methods minus every other, attention read-outs
    minus the model-free rules), mAcc with the paired interval."""
    if paired is None or paired.empty:
        return pd.DataFrame()
    sub = paired[(paired[EV.COL_SPLIT] == split) & (paired[EV.COL_SET] == set_name)
                 & (paired[EV.COL_SUBSET] == subset) & (paired[EV.COL_SCENARIO] == scenario)]
    return pd.DataFrame([{
        "method": r[EV.COL_METHOD], "minus": r[EV.COL_BASELINE], "n": int(r[EV.COL_WINDOWS]),
        "Δ mAcc": with_interval(r[EV.COL_DIFF_MACC], r[EV.COL_DIFF_MACC + EV.LO], r[EV.COL_DIFF_MACC + EV.HI]),
        "Δ Acc@0.5": with_interval(r[EV.COL_DIFF_ACC_50], r[EV.COL_DIFF_ACC_50 + EV.LO], r[EV.COL_DIFF_ACC_50 + EV.HI]),
    } for _, r in sub.iterrows()])


def text_table(df: pd.DataFrame) -> str:
    """A left-aligned plain-text rendering (no index)."""
    if df is None or df.empty:
        return "(no rows)"
    cells = [list(map(str, df.columns))] + [[str(v) for v in row] for row in df.itertuples(index=False)]
    widths = [max(len(r[i]) for r in cells) for i in range(len(cells[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells)
