"""Loading the per-clip tables that `evaluate` and `report` both read (no metric, no drawing).

The two stages share these loaders so that neither imports the other.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from schemas import frames as FR
from schemas import labels as LB
from schemas import scores as SC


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
