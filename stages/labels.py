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
frame + label_offset.  Split: train / val / test1 by the session list (clip
split train / val / test).  The Test2 sets (test2, test2_mid, test2_dense;
stages/metrics/test2_sets.py) are flagged on val and test windows only.

Test2 needs a whole session: "the first frame of the event at which the risk
object carries the box" may lie in an earlier clip.  So the labels are
computed over the session's whole sampled timeline -- the clip itself when it
is the session's only clip, otherwise rebuilt from the session's
timestamps.csv with the project's sampling rule and checked against the
clip's own frames -- and the flags of the clip's own windows are read off it.
Without a timestamps file a multi-clip session falls back to the clip's own
frames (logged): an event that began in an earlier clip can then be counted
again here.  Per frame also: the Stop event id, and the ego's speed and
acceleration from the session's CAN table (the ego-kinematics baseline).
SynthHDD clips also get the counterfactual table of every window in a Test2
set and of every Stop window of any split (what counterfactual-supervised
training reads, stages/training/augment.py).  Unlabelled `videos` sessions get intention = response = -1 on every window.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.stage import Stage, StageContext, source_facet
from schemas import hdd_layout as HL
from schemas import labels as LB
from schemas import synth as SY
from stages.metrics.test2_sets import MODES as TEST2_MODES
from stages.metrics.test2_sets import select_test2
from stages.sources import annotations as A
from stages.sources import clips as C
from stages.sources import video as V
from stages.sources.errors import AnnotationError, ClipError
from stages.sources.labels_table import table_frame_labels
from stages.sources.meta import ClipMeta, ReleaseClipMeta, VideosClipMeta

log = logging.getLogger("stages.labels")


@dataclass(frozen=True)
class LabelsParams:
    label_offset: int = 0  # window label = frame (end + offset); 1 = next-frame variant
    window: int = LB.WINDOW_LENGTH  # T
    fps: float = 3.0  # must equal the frames stage's and the source's sampling rate
    # how `test2` picks its frames (stages/metrics/test2_sets.py): onset | annotated |
    # auto = onset where the source has dense risk boxes (SynthHDD ground truth), else annotated
    test2_frame: str = "auto"

    def __post_init__(self):
        if self.test2_frame not in ("auto", *TEST2_MODES):
            raise ValueError(f"labels: test2_frame must be auto or one of {TEST2_MODES}, got {self.test2_frame!r}")


FRAMES_SCHEMA = pa.schema([
    (LB.COL_SAMPLED_IDX, pa.int32()), (LB.COL_SOURCE_FRAME, pa.int64()), (LB.COL_TIMESTAMP_MS, pa.int64()),
    (LB.COL_INTENTION, pa.int8()), (LB.COL_RESPONSE, pa.int8()), (LB.COL_RESPONSE_RAW, pa.string()),
    (LB.COL_CAUSE, pa.string()), *[(c, pa.float32()) for c in LB.RISK_BOX], (LB.COL_RISK_TRACK_ID, pa.int64()),
    (LB.COL_EVENT_ID, pa.int64()), (LB.COL_EGO_SPEED, pa.float32()), (LB.COL_EGO_ACCEL, pa.float32()),
], metadata={"schema_version": LB.SCHEMA_VERSION})

WINDOWS_SCHEMA = pa.schema([
    (LB.COL_SESSION, pa.string()), (LB.COL_CLIP_ID, pa.string()), (LB.COL_WINDOW_END_IDX, pa.int32()),
    (LB.COL_WINDOW_END_FRAME, pa.int64()), (LB.COL_TIMESTAMP_MS, pa.int64()), (LB.COL_INTENTION, pa.int8()),
    (LB.COL_RESPONSE, pa.int8()), (LB.COL_CAUSE, pa.string()), (LB.COL_SPLIT, pa.string()),
    (LB.COL_TEST2, pa.bool_()), *[(c, pa.float32()) for c in LB.RISK_BOX], (LB.COL_RISK_TRACK_ID, pa.int64()),
    (LB.COL_EVENT_ID, pa.int64()), (LB.COL_TEST2_MID, pa.bool_()), (LB.COL_TEST2_DENSE, pa.bool_()),
    (LB.COL_RESPONSE_NEXT, pa.int8()), (LB.COL_EGO_SPEED, pa.float32()), (LB.COL_EGO_ACCEL, pa.float32()),
], metadata={"schema_version": LB.SCHEMA_VERSION})

COUNTERFACTUAL_SCHEMA = pa.schema([
    (LB.COL_WINDOW_END_FRAME, pa.int64()), (LB.COL_INSTANCE_ID, pa.int64()), (LB.COL_CLASS, pa.string()),
    *[(c, pa.float32()) for c in LB.BOX], (LB.COL_CAUSAL, pa.bool_()),
], metadata={"schema_version": LB.SCHEMA_VERSION})


def box_tolerance(source_fps: float | None, sample_fps: float) -> int:
    """Half a sample period in source frames: a box labels the sample it falls closest to."""
    fps = float(source_fps or HL.SOURCE_FPS)
    return max(1, int(round(fps / float(sample_fps) / 2)))


def session_frame_labels(meta: ClipMeta, frames: np.ndarray, ts: np.ndarray):
    """Per sampled frame: intention (F,) int8, response_raw (F,) object, cause (F,) object,
    risk box (F, 4) float32 (NaN = none), risk track id (F,) int64, event id (F,) int64."""
    n = len(frames)
    box = np.full((n, 4), np.nan, np.float32)
    tid = np.full(n, -1, np.int64)
    event = np.full(n, LB.NO_EVENT, np.int64)
    if isinstance(meta, ReleaseClipMeta):
        events = A.session_events(meta)
        event_fps = float(meta.event_fps or HL.SOURCE_FPS)
        intention, raw, cause = A.frame_labels(events, ts, event_fps)
        event = A.stimulus_event_ids(events, ts, event_fps)
        boxes = A.risk_boxes_for(meta.risk_boxes, meta.session, meta.trust_pickle)
        box, tid = A.nearest_boxes(boxes, frames, box_tolerance(meta.source_fps, meta.sample_fps))
    elif isinstance(meta, VideosClipMeta) and meta.labels:
        intention, raw, cause = table_frame_labels(meta.labels, meta.label_keys or (meta.session,), frames, ts)
    else:
        intention = np.full(n, -1, np.int8)
        raw = np.array([""] * n, object)
        cause = np.array(["none"] * n, object)
    return intention, raw, cause, box, tid, event


def session_timeline(meta: ClipMeta) -> tuple[np.ndarray, np.ndarray, int]:
    """(source frames, ms) of the sampled frames to label and the clip's first frame in them.

    The whole session when it can be known (see module note), else the clip's own
    frames plus its lookahead.
    """
    frames, ts = meta.sampled_arrays()
    clip_view = (np.concatenate([frames, np.asarray(meta.lookahead_source_frames, np.int64)]),
                 np.concatenate([ts, np.asarray(meta.lookahead_timestamps_ms, np.int64)]), 0)
    first = int(meta.first_sampled_index)
    if first == 0 and meta.last_clip:
        return clip_view  # the clip is the session
    ts_file, n, fps = meta.timestamps, meta.n_frames, meta.source_fps
    if ts_file and n and fps:
        timeline = V.timeline_from_csv(ts_file, int(n), float(fps))
        if timeline is not None:
            sampled = V.sample_indices(timeline, float(meta.sample_fps))
            if np.array_equal(sampled[first:first + len(frames)], frames):
                return sampled, np.round(timeline[sampled]).astype(np.int64), first
            log.warning("labels: session %s: sampling %s does not reproduce the clip's frames; "
                        "Test2 onsets are found within the clip only", meta.session, ts_file)
            return clip_view
    log.warning("labels: session %s has several clips and no timestamps file; Test2 onsets are found "
                "within each clip only", meta.session)
    return clip_view


def ego_kinematics(meta: ClipMeta, source_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) float32 ego speed (m/s) and acceleration (m/s^2) at each source frame from the
    session's CAN table (nearest row by frame); NaN without a CAN table."""
    n = len(source_frames)
    speed, accel = np.full(n, np.nan, np.float32), np.full(n, np.nan, np.float32)
    path = meta.can if isinstance(meta, ReleaseClipMeta) else None
    if not path or n == 0:
        return speed, accel
    try:
        can = pd.read_parquet(path, columns=[SY.COL_FRAME, SY.COL_SPEED_MPS, SY.COL_ACCEL_MPS2])
    except Exception as exc:  # pyarrow raises several types for a bad file
        raise AnnotationError(f"{path}: cannot read the CAN table (frame, speed_mps, accel_mps2): {exc}") from exc
    if len(can) == 0:
        return speed, accel
    can = can.sort_values(SY.COL_FRAME, kind="stable")
    cf = can[SY.COL_FRAME].to_numpy(np.int64)
    f = np.asarray(source_frames, np.int64)
    right = np.clip(np.searchsorted(cf, f), 0, len(cf) - 1)
    left = np.clip(right - 1, 0, len(cf) - 1)
    pick = np.where(np.abs(cf[right] - f) < np.abs(cf[left] - f), right, left)
    return can[SY.COL_SPEED_MPS].to_numpy(np.float32)[pick], can[SY.COL_ACCEL_MPS2].to_numpy(np.float32)[pick]


def test2_mode(params, meta: ClipMeta) -> str:
    """onset / annotated for this clip (see LabelsParams.test2_frame)."""
    if params.test2_frame != "auto":
        return params.test2_frame
    return "onset" if meta.ground_truth_dir else "annotated"


def response_code(raw: np.ndarray) -> np.ndarray:
    """(F,) int8: Stop for stop *and* deviate (HDDS), Go for go, -1 unlabelled."""
    out = np.full(len(raw), -1, np.int8)
    out[np.isin(raw, ["stop", "deviate"])] = LB.RESPONSE_STOP
    out[raw == "go"] = LB.RESPONSE_GO
    return out


def counterfactual_rows(path: str, label_frames: np.ndarray, end_frames: np.ndarray, tolerance: int) -> pa.Table:
    """Counterfactual rows of the given windows: the cf sample nearest each window's label frame."""
    cf = pd.read_parquet(path)
    need = [SY.COL_FRAME, SY.COL_INSTANCE_ID, SY.COL_CLASS, *SY.BOX, SY.COL_CAUSAL]
    missing = [c for c in need if c not in cf.columns]
    if missing:
        raise AnnotationError(f"{path}: counterfactual table lacks columns {missing}")
    cf_frames = np.unique(cf[SY.COL_FRAME].to_numpy(np.int64))
    parts = []
    for lf, ef in zip(label_frames, end_frames):
        if len(cf_frames) == 0:
            break
        j = int(np.argmin(np.abs(cf_frames - lf)))
        if abs(int(cf_frames[j]) - int(lf)) > tolerance:
            continue
        rows = cf[cf[SY.COL_FRAME] == cf_frames[j]]
        parts.append(pd.DataFrame({LB.COL_WINDOW_END_FRAME: np.full(len(rows), ef, np.int64),
                                   LB.COL_INSTANCE_ID: rows[SY.COL_INSTANCE_ID].to_numpy(np.int64),
                                   LB.COL_CLASS: rows[SY.COL_CLASS].astype(str).to_numpy(),
                                   **{b: rows[s].to_numpy(np.float32) for b, s in zip(LB.BOX, SY.BOX)},
                                   LB.COL_CAUSAL: rows[SY.COL_CAUSAL].to_numpy(bool)}))
    df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame({f.name: [] for f in COUNTERFACTUAL_SCHEMA})
    return pa.Table.from_pandas(df, schema=COUNTERFACTUAL_SCHEMA, preserve_index=False)


def run(ctx: StageContext) -> dict:
    clip, p = ctx.clip, ctx.params
    C.check_meta(clip)
    C.check_sampling(clip, p.fps, p.window, stage="labels")
    if not -(p.window - 1) <= p.label_offset <= p.window:
        raise ClipError(f"labels: label_offset must be in [-{p.window - 1}, {p.window}], got {p.label_offset}")
    meta = clip.meta
    frames, ts = meta.sampled_arrays()  # (F,), (F,)
    n = len(frames)
    # session-level arrays (see module note); the clip's frame i is session frame first + i
    all_frames, all_ts, first = session_timeline(meta)
    intention, raw, cause, box, tid, event = session_frame_labels(meta, all_frames, all_ts)
    response = response_code(raw)
    speed, accel = ego_kinematics(meta, all_frames)
    own = slice(first, first + n)

    ctx.out.write_table(LB.FRAMES_TABLE, pa.table({
        LB.COL_SAMPLED_IDX: np.arange(n, dtype=np.int32), LB.COL_SOURCE_FRAME: frames,
        LB.COL_TIMESTAMP_MS: ts, LB.COL_INTENTION: intention[own], LB.COL_RESPONSE: response[own],
        LB.COL_RESPONSE_RAW: pa.array([str(x) for x in raw[own]], pa.string()),
        LB.COL_CAUSE: pa.array([str(x) for x in cause[own]], pa.string()),
        **{c: box[own, i] for i, c in enumerate(LB.RISK_BOX)}, LB.COL_RISK_TRACK_ID: tid[own],
        LB.COL_EVENT_ID: event[own], LB.COL_EGO_SPEED: speed[own], LB.COL_EGO_ACCEL: accel[own],
    }, schema=FRAMES_SCHEMA), schema=FRAMES_SCHEMA)

    ends = np.arange(p.window - 1, n, dtype=np.int64)  # local end idx of every window in the clip
    lab = first + ends + p.label_offset  # session idx of each window's label frame
    keep = (lab >= 0) & (lab < len(all_frames))  # label frame past the session's end: no label, no window
    ends, lab = ends[keep], lab[keep]
    is_test = clip.split != LB.SPLIT_TRAIN
    sets = select_test2(response, cause, box, tid, event, test2_mode(p, meta),
                        first_window_idx=p.window - 1 + p.label_offset)
    flags = {name: (sets[name][lab] & is_test) if len(lab) else np.zeros(0, bool) for name in LB.TEST2_SETS}
    nxt = lab + 1
    response_next = np.where(nxt < len(all_frames), response[np.minimum(nxt, len(all_frames) - 1)], -1)
    split = {LB.SPLIT_TRAIN: LB.SPLIT_TRAIN, LB.SPLIT_VAL: LB.SPLIT_VAL}.get(clip.split, LB.SPLIT_TEST1)
    m = len(ends)
    windows = pa.table({
        LB.COL_SESSION: pa.array([clip.session] * m, pa.string()),
        LB.COL_CLIP_ID: pa.array([clip.clip_id] * m, pa.string()),
        LB.COL_WINDOW_END_IDX: ends.astype(np.int32), LB.COL_WINDOW_END_FRAME: frames[ends],
        LB.COL_TIMESTAMP_MS: ts[ends], LB.COL_INTENTION: intention[lab], LB.COL_RESPONSE: response[lab],
        LB.COL_CAUSE: pa.array([str(x) for x in cause[lab]], pa.string()),
        LB.COL_SPLIT: pa.array([split] * m, pa.string()),
        LB.COL_TEST2: pa.array(flags[LB.COL_TEST2], pa.bool_()),
        **{c: box[lab, i] for i, c in enumerate(LB.RISK_BOX)}, LB.COL_RISK_TRACK_ID: tid[lab],
        LB.COL_EVENT_ID: event[lab],
        LB.COL_TEST2_MID: pa.array(flags[LB.COL_TEST2_MID], pa.bool_()),
        LB.COL_TEST2_DENSE: pa.array(flags[LB.COL_TEST2_DENSE], pa.bool_()),
        LB.COL_RESPONSE_NEXT: response_next.astype(np.int8),
        LB.COL_EGO_SPEED: speed[lab], LB.COL_EGO_ACCEL: accel[lab],
    }, schema=WINDOWS_SCHEMA)
    ctx.out.write_table(LB.WINDOWS_TABLE, windows, schema=WINDOWS_SCHEMA)

    cf_path = meta.counterfactual if isinstance(meta, ReleaseClipMeta) else None
    n_cf = 0
    if cf_path:
        sel = (flags[LB.COL_TEST2] | flags[LB.COL_TEST2_MID] | flags[LB.COL_TEST2_DENSE]
               | (response[lab] == LB.RESPONSE_STOP))
        cf = counterfactual_rows(cf_path, all_frames[lab[sel]], frames[ends[sel]],
                                 box_tolerance(meta.source_fps, meta.sample_fps))
        ctx.out.write_table(LB.COUNTERFACTUAL_TABLE, cf, schema=COUNTERFACTUAL_SCHEMA)
        n_cf = cf.num_rows
    return {"frames": n, "windows": m, **{name: int(np.sum(f)) for name, f in flags.items()},
            "stop_windows": int(np.sum(response[lab] == LB.RESPONSE_STOP)), "counterfactual_rows": n_cf}


STAGE = Stage(name="labels", run=run, version="3", inputs=(source_facet(C.LABELS_FACET),), params=LabelsParams,
              schema_version=LB.SCHEMA_VERSION,
              description="HDDS per-frame labels and windows (train/val/test1, the Test2 sets, ego kinematics)")
