"""The `labels` stage: HDDS per-frame labels and the windows table (paper section 3).

Design note.  Works from the clip's meta only (no decoding): the sampled
source frames and timestamps the source computed with the shared sampling
rule, plus the next `window` sampled frames of the session (for
``label_offset`` > 0 at the clip's end).

Per sampled frame: intention = goal layer (background where none), response
= Stop where the stimulus layer says stop *or deviate* (the raw value is kept
in response_raw), cause = cause layer, risk box = the risk-box table's box at
the nearest labelled source frame within half a sample period.  Windows are
the T-frame windows lying in the clip (the source cut clips so that each
window lies in exactly one clip); a window's labels are those of its last
frame + label_offset.  Split: train / test1 by the session list; test2 = a
test-session window whose label frame has a Test2 cause and a risk box.
SynthHDD clips also get the counterfactual table of their test2 windows.
Unlabelled `videos` sessions get intention = response = -1 on every window.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.stage import Stage, StageContext, source_facet
from schemas import hdd_layout as L
from schemas import labels as LS
from stages.sources import annotations as A
from stages.sources import clips as C
from stages.sources.errors import AnnotationError, ClipError
from stages.sources.labels_table import table_frame_labels


@dataclass(frozen=True)
class LabelsParams:
    label_offset: int = 0  # window label = frame (end + offset); 1 = next-frame variant
    window: int = LS.WINDOW_LENGTH  # T
    fps: float = 3.0  # must equal the frames stage's and the source's sampling rate


FRAMES_SCHEMA = pa.schema([
    (LS.COL_SAMPLED_IDX, pa.int32()), (LS.COL_SOURCE_FRAME, pa.int64()), (LS.COL_TIMESTAMP_MS, pa.int64()),
    (LS.COL_INTENTION, pa.int8()), (LS.COL_RESPONSE, pa.int8()), (LS.COL_RESPONSE_RAW, pa.string()),
    (LS.COL_CAUSE, pa.string()), *[(c, pa.float32()) for c in LS.RISK_BOX], (LS.COL_RISK_TRACK_ID, pa.int64()),
], metadata={"schema_version": LS.SCHEMA_VERSION})

WINDOWS_SCHEMA = pa.schema([
    (LS.COL_SESSION, pa.string()), (LS.COL_CLIP_ID, pa.string()), (LS.COL_WINDOW_END_IDX, pa.int32()),
    (LS.COL_WINDOW_END_FRAME, pa.int64()), (LS.COL_TIMESTAMP_MS, pa.int64()), (LS.COL_INTENTION, pa.int8()),
    (LS.COL_RESPONSE, pa.int8()), (LS.COL_CAUSE, pa.string()), (LS.COL_SPLIT, pa.string()),
    (LS.COL_TEST2, pa.bool_()), *[(c, pa.float32()) for c in LS.RISK_BOX], (LS.COL_RISK_TRACK_ID, pa.int64()),
], metadata={"schema_version": LS.SCHEMA_VERSION})

COUNTERFACTUAL_SCHEMA = pa.schema([
    (LS.COL_WINDOW_END_FRAME, pa.int64()), (LS.COL_INSTANCE_ID, pa.int64()), (LS.COL_CLASS, pa.string()),
    *[(c, pa.float32()) for c in LS.BOX], (LS.COL_CAUSAL, pa.bool_()),
], metadata={"schema_version": LS.SCHEMA_VERSION})


def box_tolerance(meta) -> int:
    """Half a sample period in source frames: a box labels the sample it falls closest to."""
    fps = float(meta.get("source_fps") or L.SOURCE_FPS)
    return max(1, int(round(fps / float(meta.get("sample_fps", 3.0)) / 2)))


def session_frame_labels(meta, frames: np.ndarray, ts: np.ndarray):
    """Per sampled frame: intention (F,) int8, response_raw (F,) object, cause (F,) object,
    risk box (F, 4) float32 (NaN = none), risk track id (F,) int64."""
    kind = meta.get("label_kind", "none")
    n = len(frames)
    box = np.full((n, 4), np.nan, np.float32)
    tid = np.full(n, -1, np.int64)
    ann = meta.get("annotations") or {}
    if kind == "events":
        events = A.session_events(meta)
        intention, raw, cause = A.frame_labels(events, ts, float(meta.get("event_fps") or L.SOURCE_FPS))
        boxes = A.risk_boxes_for(ann.get("risk_boxes"), meta["session"], bool(ann.get("trust_pickle")))
        box, tid = A.nearest_boxes(boxes, frames, box_tolerance(meta))
    elif kind == "table":
        intention, raw, cause = table_frame_labels(ann["labels"], ann.get("label_keys", [meta["session"]]),
                                                   frames, ts)
    else:
        intention = np.full(n, -1, np.int8)
        raw = np.array([""] * n, object)
        cause = np.array(["none"] * n, object)
    return intention, raw, cause, box, tid


def response_code(raw: np.ndarray) -> np.ndarray:
    """(F,) int8: Stop for stop *and* deviate (HDDS), Go for go, -1 unlabelled."""
    out = np.full(len(raw), -1, np.int8)
    out[np.isin(raw, ["stop", "deviate"])] = LS.RESPONSE_STOP
    out[raw == "go"] = LS.RESPONSE_GO
    return out


def counterfactual_rows(path: str, label_frames: np.ndarray, end_frames: np.ndarray, tolerance: int) -> pa.Table:
    """Counterfactual rows of the test2 windows: the cf sample nearest each window's label frame."""
    cf = pd.read_parquet(path)
    need = ["frame", "instance_id", "class", "x1", "y1", "x2", "y2", "causal"]
    missing = [c for c in need if c not in cf.columns]
    if missing:
        raise AnnotationError(f"{path}: counterfactual table lacks columns {missing}")
    cf_frames = np.unique(cf["frame"].to_numpy(np.int64))
    parts = []
    for lf, ef in zip(label_frames, end_frames):
        if len(cf_frames) == 0:
            break
        j = int(np.argmin(np.abs(cf_frames - lf)))
        if abs(int(cf_frames[j]) - int(lf)) > tolerance:
            continue
        rows = cf[cf["frame"] == cf_frames[j]]
        parts.append(pd.DataFrame({LS.COL_WINDOW_END_FRAME: np.full(len(rows), ef, np.int64),
                                   LS.COL_INSTANCE_ID: rows["instance_id"].to_numpy(np.int64),
                                   LS.COL_CLASS: rows["class"].astype(str).to_numpy(),
                                   **{b: rows[s].to_numpy(np.float32) for b, s in zip(LS.BOX, need[3:7])},
                                   LS.COL_CAUSAL: rows["causal"].to_numpy(bool)}))
    df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame({f.name: [] for f in COUNTERFACTUAL_SCHEMA})
    return pa.Table.from_pandas(df, schema=COUNTERFACTUAL_SCHEMA, preserve_index=False)


def run(ctx: StageContext) -> dict:
    clip, p = ctx.clip, ctx.params
    C.check_meta(clip)
    C.check_sampling(clip, p.fps, p.window, stage="labels")
    if not -(p.window - 1) <= p.label_offset <= p.window:
        raise ClipError(f"labels: label_offset must be in [-{p.window - 1}, {p.window}], got {p.label_offset}")
    meta = clip.meta
    frames, ts = C.sampled_arrays(meta)  # (F,), (F,)
    n = len(frames)
    all_frames = np.concatenate([frames, np.asarray(meta.get("lookahead_source_frames", []), np.int64)])
    all_ts = np.concatenate([ts, np.asarray(meta.get("lookahead_timestamps_ms", []), np.int64)])
    intention, raw, cause, box, tid = session_frame_labels(meta, all_frames, all_ts)
    response = response_code(raw)

    ctx.out.write_table(LS.FRAMES_TABLE, pa.table({
        LS.COL_SAMPLED_IDX: np.arange(n, dtype=np.int32), LS.COL_SOURCE_FRAME: frames,
        LS.COL_TIMESTAMP_MS: ts, LS.COL_INTENTION: intention[:n], LS.COL_RESPONSE: response[:n],
        LS.COL_RESPONSE_RAW: pa.array([str(x) for x in raw[:n]], pa.string()),
        LS.COL_CAUSE: pa.array([str(x) for x in cause[:n]], pa.string()),
        **{c: box[:n, i] for i, c in enumerate(LS.RISK_BOX)}, LS.COL_RISK_TRACK_ID: tid[:n],
    }, schema=FRAMES_SCHEMA), schema=FRAMES_SCHEMA)

    ends = np.arange(p.window - 1, n, dtype=np.int64)  # local end idx of every window in the clip
    lab = ends + p.label_offset
    keep = lab < len(all_frames)  # label frame past the session's end: no label, no window
    ends, lab = ends[keep], lab[keep]
    is_test = clip.split != "train"
    test2 = (is_test & np.isin(cause[lab].astype(str), L.TEST2_CAUSES) & np.all(np.isfinite(box[lab]), axis=1)
             if len(lab) else np.zeros(0, bool))
    m = len(ends)
    windows = pa.table({
        LS.COL_SESSION: pa.array([clip.session] * m, pa.string()),
        LS.COL_CLIP_ID: pa.array([clip.clip_id] * m, pa.string()),
        LS.COL_WINDOW_END_IDX: ends.astype(np.int32), LS.COL_WINDOW_END_FRAME: frames[ends],
        LS.COL_TIMESTAMP_MS: ts[ends], LS.COL_INTENTION: intention[lab], LS.COL_RESPONSE: response[lab],
        LS.COL_CAUSE: pa.array([str(x) for x in cause[lab]], pa.string()),
        LS.COL_SPLIT: pa.array([("test1" if is_test else "train")] * m, pa.string()),
        LS.COL_TEST2: pa.array(test2, pa.bool_()),
        **{c: box[lab, i] for i, c in enumerate(LS.RISK_BOX)}, LS.COL_RISK_TRACK_ID: tid[lab],
    }, schema=WINDOWS_SCHEMA)
    ctx.out.write_table(LS.WINDOWS_TABLE, windows, schema=WINDOWS_SCHEMA)

    cf_path = (meta.get("annotations") or {}).get("counterfactual")
    n_cf = 0
    if cf_path:
        sel = np.asarray(test2, bool)
        cf = counterfactual_rows(cf_path, all_frames[lab[sel]], frames[ends[sel]], box_tolerance(meta))
        ctx.out.write_table(LS.COUNTERFACTUAL_TABLE, cf, schema=COUNTERFACTUAL_SCHEMA)
        n_cf = cf.num_rows
    return {"frames": n, "windows": m, "test2": int(np.sum(test2)), "stop_windows":
            int(np.sum(response[lab] == LS.RESPONSE_STOP)), "counterfactual_rows": n_cf}


STAGE = Stage(name="labels", run=run, version="1", inputs=(source_facet(C.LABELS_FACET),), params=LabelsParams,
              schema_version=LS.SCHEMA_VERSION,
              code=("stages.sources.annotations", "stages.sources.labels_table", "stages.sources.clips"),
              description="HDDS per-frame labels and windows (train/test1/test2)")
