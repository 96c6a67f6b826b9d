"""Per-frame label tables of the `videos` source (CSV/Parquet).

Design note.  The table is normalised once: a ``session`` key (from a
``session`` column, else the ``video`` file name), a position (``frame`` or
``timestamp_ms``), intention as a class index (names accepted), response raw
text (go/stop/deviate; 0/1 accepted) and cause.  A sampled frame takes the
last labelled row at or before it (``merge_asof`` backward); frames before the
first row are unlabelled (intention -1, response "").
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from schemas import hdd_layout as HL
from schemas import video_labels as VL
from stages.sources.annotations import session_key
from stages.sources.errors import AnnotationError


def _intention(value) -> int:
    if pd.isna(value):
        return -1
    text = str(value).strip().lower()
    if text in HL.INTENTION_CLASSES:
        return HL.INTENTION_CLASSES.index(text)
    try:
        i = int(float(text))
    except ValueError:
        raise AnnotationError(f"unknown intention {value!r}; expected 0..{len(HL.INTENTION_CLASSES) - 1} "
                              f"or one of {HL.INTENTION_CLASSES}") from None
    if not -1 <= i < len(HL.INTENTION_CLASSES):
        raise AnnotationError(f"intention {i} out of range 0..{len(HL.INTENTION_CLASSES) - 1}")
    return i


def _response(value) -> str:
    if pd.isna(value):
        return ""
    text = str(value).strip().lower()
    if text in ("go", "stop", "deviate"):
        return text
    if text in ("0", "0.0"):
        return "go"
    if text in ("1", "1.0"):
        return "stop"
    raise AnnotationError(f"unknown response {value!r}; expected go/stop/deviate or 0/1")


def read_labels_table(path: str) -> pd.DataFrame:
    try:
        table = pd.read_parquet(path) if path.lower().endswith((".parquet", ".pq")) else pd.read_csv(path)
    except Exception as exc:  # readers raise many types for a bad file
        raise AnnotationError(f"{path}: cannot read labels table ({type(exc).__name__}: {exc})") from exc
    if VL.COL_SESSION in table:
        table[VL.COL_SESSION] = table[VL.COL_SESSION].map(session_key)
    elif VL.COL_VIDEO in table:
        table[VL.COL_SESSION] = table[VL.COL_VIDEO].map(lambda v: str(v).strip())
    else:
        raise AnnotationError(f"{path}: labels table needs a 'session' or 'video' column")
    if VL.COL_FRAME not in table and VL.COL_TIMESTAMP_MS not in table:
        raise AnnotationError(f"{path}: labels table needs a 'frame' or 'timestamp_ms' column")
    try:
        table[VL.COL_INTENTION] = table[VL.COL_INTENTION].map(_intention) if VL.COL_INTENTION in table else -1
        table[VL.COL_RESPONSE] = table[VL.COL_RESPONSE].map(_response) if VL.COL_RESPONSE in table else ""
    except AnnotationError as exc:
        raise AnnotationError(f"{path}: {exc}") from None
    table[VL.COL_CAUSE] = (table[VL.COL_CAUSE].fillna("none").astype(str).str.lower() if VL.COL_CAUSE in table
                           else "none")
    return table


def table_frame_labels(path: str, keys, source_frames: np.ndarray, timestamps_ms: np.ndarray):
    """(intention int8 (F,), response_raw (F,) object, cause (F,) object) for one session."""
    table = read_labels_table(path)
    rows = table[table[VL.COL_SESSION].isin([session_key(k) for k in keys])]
    n = len(source_frames)
    on = VL.COL_FRAME if VL.COL_FRAME in rows else VL.COL_TIMESTAMP_MS
    query = pd.DataFrame({"pos": np.asarray(source_frames if on == VL.COL_FRAME else timestamps_ms, np.int64),
                          "order": np.arange(n)})
    if len(rows) == 0:
        return np.full(n, -1, np.int8), np.array([""] * n, object), np.array(["none"] * n, object)
    right = rows[[on, VL.COL_INTENTION, VL.COL_RESPONSE, VL.COL_CAUSE]].rename(columns={on: "pos"})
    right["pos"] = pd.to_numeric(right["pos"], errors="coerce")
    right = right.dropna(subset=["pos"]).astype({"pos": np.int64}).sort_values("pos", kind="stable")
    merged = pd.merge_asof(query.sort_values("pos"), right, on="pos", direction="backward").sort_values("order")
    intention = merged[VL.COL_INTENTION].fillna(-1).to_numpy().astype(np.int8)
    response = merged[VL.COL_RESPONSE].fillna("").to_numpy(object)
    cause = merged[VL.COL_CAUSE].fillna("none").to_numpy(object)
    return intention, response, cause
