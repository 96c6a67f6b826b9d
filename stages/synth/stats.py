"""Table-1 statistics of an HDD-layout release (SynthHDD, or real HDD with the same tables).

Design note
-----------
The point is to count exactly the frames the pipeline labels and evaluates, so
nothing here has its own rule; every step is the project's function:

- sessions and splits: the folders ``hdd_layout.SESSION_GLOB`` named by
  ``hdd.session_id``; splits from ``hdd.ReleaseReader.splits`` (train / val /
  test, val optional; sessions in no list are skipped, as the reader does);
- sampling: as ``hdd.list_video``: the session's video is probed (demux, no
  decode), ``video.timeline_ms`` builds the ms timeline from timestamps.csv
  (else PTS), ``video.sample_indices`` samples it at LABEL_FPS; timestamps are
  rounded to whole ms as the clips store them;
- labels: ``annotations.events_from_table`` (the events table, default event
  maps), ``frame_labels``, ``stimulus_event_ids``, and ``risk_boxes_for`` +
  ``nearest_boxes`` at the `labels` stage's tolerance (``labels.box_tolerance``);
- Test2: ``metrics.test2_sets.select_test2`` over each session's sampled
  frames in time order (mode ``onset``, the first window ends at T - 1).

Counts are of windows: sampled frames with at least T - 1 sampled frames
before them in the session, labelled by that last frame (label_offset 0).
"""
from __future__ import annotations

import glob
import os

import numpy as np
import pandas as pd

from schemas import common as CM
from schemas import hdd_layout as HL
from schemas import labels as LB
from schemas.labels import WINDOW_LENGTH

LABEL_FPS = 3.0

# label_frames columns (documented there)
COLUMNS = (LB.COL_SESSION, LB.COL_SPLIT, LB.COL_SAMPLED_IDX, LB.COL_TIMESTAMP_MS, CM.COL_FRAME, LB.COL_INTENTION,
           LB.COL_RESPONSE, LB.COL_CAUSE, "risk_box", LB.COL_RISK_TRACK_ID, LB.COL_EVENT_ID,
           *LB.TEST2_SETS.values(), "window")

# session split (clip split) -> window split of the labels windows table
WINDOW_SPLIT = {"train": LB.SPLIT_TRAIN, "val": LB.SPLIT_VAL, "test": LB.SPLIT_TEST1}


def _splits(root: str) -> dict[str, str]:
    """session id -> train | val | test, read by the HDD reader itself."""
    from pipeline.source import SourceEnv
    from stages.sources.hdd import HddParams, ReleaseReader

    env = SourceEnv(name="stats", workdir=root, file_identity=str, cache={}, catalog_dir=root)
    return ReleaseReader(HddParams(root=root), env, "stats", root).splits()


def _table(root: str, rel: str) -> str | None:
    """The release's table at rel, or its .csv twin (the reader's default lookup)."""
    for cand in (rel, os.path.splitext(rel)[0] + ".csv"):
        path = os.path.join(root, cand)
        if os.path.isfile(path):
            return path
    return None


def _sessions(root: str) -> dict[str, str]:
    """session id -> folder, first folder per id (as the reader lists them)."""
    from stages.sources.hdd import session_id

    found: dict[str, str] = {}
    for folder in sorted(glob.glob(os.path.join(root, HL.SESSION_GLOB))):
        if os.path.isdir(folder):
            found.setdefault(session_id(os.path.basename(folder)), folder)
    return found


def _session_frames(sid: str, folder: str, split: str, events_path: str | None, risk_path: str | None,
                    maps, window: int) -> pd.DataFrame | None:
    """label_frames rows of one session (None when its video is missing: the pipeline labels nothing)."""
    from stages.labels import box_tolerance, response_code
    from stages.metrics.test2_sets import select_test2
    from stages.sources import annotations as A
    from stages.sources import video as V

    videos = sorted(glob.glob(os.path.join(folder, HL.VIDEO_GLOB)))
    if not videos:
        return None
    pr = V.probe(videos[0])
    ts_file = os.path.join(folder, HL.TIMESTAMPS_FILE)
    timeline = V.timeline_ms(pr, ts_file if os.path.isfile(ts_file) else None)
    frame = V.sample_indices(timeline, LABEL_FPS)  # (F,) source frames
    tms = np.round(timeline[frame]).astype(np.int64)  # (F,) ms, as stored in the clip meta
    if events_path:
        events = A.events_from_table(events_path, sid, maps)
    else:
        events = pd.DataFrame(columns=list(A.EVENTS_FRAME_COLUMNS))
    intention, raw, cause = A.frame_labels(events, tms, HL.SOURCE_FPS)
    event_id = A.stimulus_event_ids(events, tms, HL.SOURCE_FPS)
    boxes = A.risk_boxes_for(risk_path, sid)
    box, tid = A.nearest_boxes(boxes, frame, box_tolerance(pr.fps, LABEL_FPS))
    response = response_code(raw)
    sets = select_test2(response, cause, box, tid, event_id, mode="onset", first_window_idx=window - 1)
    flagged = split != "train"  # like the windows table: Test2 flags only on val/test sessions
    n = len(frame)
    return pd.DataFrame({
        LB.COL_SESSION: sid, LB.COL_SPLIT: split, LB.COL_SAMPLED_IDX: np.arange(n), LB.COL_TIMESTAMP_MS: tms,
        CM.COL_FRAME: frame, LB.COL_INTENTION: [HL.INTENTION_CLASSES[i] for i in intention],
        LB.COL_RESPONSE: np.where(response == LB.RESPONSE_STOP, "stop", "go"), LB.COL_CAUSE: cause.astype(str),
        "risk_box": np.all(np.isfinite(box), axis=1), LB.COL_RISK_TRACK_ID: tid, LB.COL_EVENT_ID: event_id,
        **{col: sets[name] & flagged for name, col in LB.TEST2_SETS.items()},
        "window": np.arange(n) >= window - 1,
    })


def label_frames(root: str, window: int = WINDOW_LENGTH) -> pd.DataFrame:
    """One row per sampled frame (3 fps) of every session in a split; see the module note for how.

    Columns: session; split (the session's: train / val / test); sampled_idx (within the
    session); timestamp_ms (from its first frame); frame (source frame); intention (class
    name); response ("stop" for a stop or deviate event, else "go"); cause (class name);
    risk_box (bool: a risk box labels this frame); risk_track_id (-1 = none / unknown);
    event_id (the Stop/Deviate event, -1 = none); test2, test2_mid, test2_dense (bool, the
    frame is in that Test2 set; always False on train sessions); window (bool: a full
    window of `window` sampled frames ends here).
    """
    from stages.sources.annotations import event_maps

    split_of = _splits(root)
    events_path = _table(root, HL.EVENTS_FILE)
    risk_path = _table(root, HL.RISK_BOXES_FILE)
    maps = event_maps()
    rows = []
    for sid, folder in _sessions(root).items():
        if sid not in split_of:
            continue
        part = _session_frames(sid, folder, split_of[sid], events_path, risk_path, maps, window)
        if part is not None:
            rows.append(part)
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=list(COLUMNS))


def table1(root: str, window: int = WINDOW_LENGTH) -> dict:
    """The paper's Table 1 over the windows the pipeline evaluates:

    "intention_response": DataFrame indexed by (split, intention), columns go / stop: window
        counts, split = the windows-table split (train / val / test1 = the train / val / test
        sessions' windows);
    "test2": Series cause (hdd_layout.TEST2_CAUSES) -> windows of the pinned `test2` set of
        the test sessions;
    "test2_sets": {set name (schemas.labels.TEST2_SETS) -> such a Series}.
    """
    lf = label_frames(root, window)
    w = lf[lf["window"].astype(bool)]
    split = w[LB.COL_SPLIT].map(WINDOW_SPLIT).rename(LB.COL_SPLIT)
    ir = (w.groupby([split, w[LB.COL_INTENTION], w[LB.COL_RESPONSE]]).size()
          .unstack(LB.COL_RESPONSE, fill_value=0).reindex(columns=["go", "stop"], fill_value=0))
    ir = ir.reindex([s for s in WINDOW_SPLIT.values() if s in set(split)], level=0)  # train, val, test1
    ir.columns.name = LB.COL_RESPONSE
    test = w[w[LB.COL_SPLIT] == "test"]
    sets = {name: _by_cause(test[test[col].astype(bool)]) for name, col in LB.TEST2_SETS.items()}
    return {"intention_response": ir, "test2": sets["test2"], "test2_sets": sets}  # not a column: a set name


def _by_cause(frames: pd.DataFrame) -> pd.Series:
    """Rows per Test2 cause (hdd_layout.TEST2_CAUSES order, 0 where none)."""
    counts = {c: int((frames[LB.COL_CAUSE] == c).sum()) for c in HL.TEST2_CAUSES}
    return pd.Series(counts, dtype=np.int64).rename_axis(LB.COL_CAUSE)


def format_table(tables: dict) -> str:
    ir, t2 = tables["intention_response"], tables["test2"]  # not a column: a table1() key
    sets = tables.get("test2_sets", {"test2": t2})
    lines = ["intention x response (windows, T=%d at 3 fps; train / val / test1 sessions)" % WINDOW_LENGTH,
             ir.to_string(), "",
             "test2 by cause (windows of test sessions: one per stop event and risk object)", t2.to_string(),
             f"total test2: {int(t2.sum())}",
             "test2 sets: " + ", ".join(f"{name} {int(s.sum())}" for name, s in sets.items())]
    return "\n".join(lines)
