"""Table-1 style statistics of an HDD-layout release (SynthHDD or real HDD with the same tables).

Design note
-----------
Labels are read back from the release's own annotation tables (events,
risk boxes, splits), sampled at 3 fps like HDD, so this checks what a reader
sees rather than what the generator intended.  A sampled frame's intention is
the goal event covering it (background if none), its response Stop if a
stimulus event covers it, its cause the cause event covering it; it is a Test2
frame when its session is a test session, the response is Stop, the cause is
one of TEST2_CAUSES and the risk-box table holds a box at that video frame.
Counts are of windows: sampled frames with at least T-1 sampled frames before
them in the session (T = 20 at 3 fps, labels of the last frame).
"""
from __future__ import annotations

import os

import numpy as np
import pandas as pd

from schemas import hdd_layout as HL
from schemas.labels import WINDOW_LENGTH

LABEL_FPS = 3.0


def _session_frames(root: str) -> dict:
    """session id -> (n_frames, fps) from each session's timestamps.csv."""
    import glob

    out = {}
    for sdir in sorted(glob.glob(os.path.join(root, HL.SESSION_GLOB))):
        ts = os.path.join(sdir, HL.TIMESTAMPS_FILE)
        if not os.path.exists(ts):
            continue
        vids = glob.glob(os.path.join(sdir, HL.VIDEO_GLOB))
        sid = os.path.splitext(os.path.basename(vids[0]))[0] if vids else None
        t = pd.read_csv(ts)
        if sid is None:
            continue
        ms = t["timestamp_ms"].to_numpy()
        fps = 1000.0 / float(np.median(np.diff(ms))) if len(ms) > 1 else HL.SOURCE_FPS
        out[sid] = (len(ms), fps, ms)
    return out


def label_frames(root: str, window: int = WINDOW_LENGTH) -> pd.DataFrame:
    """One row per 3 fps sampled frame: session, split, sampled_idx, timestamp_ms, frame,
    intention, response (go/stop), cause, risk_box, test2, window (bool: a full window ends here)."""
    ev = pd.read_parquet(os.path.join(root, HL.EVENTS_FILE))
    rb = pd.read_parquet(os.path.join(root, HL.RISK_BOXES_FILE))
    splits = {}
    for name, rel in HL.SPLIT_FILES.items():
        with open(os.path.join(root, rel)) as fh:
            for line in fh:
                if line.strip():
                    splits[line.strip()] = name
    boxes = set(zip(rb["session_id"].astype(str), rb["frame"].astype(int)))
    rows = []
    for sid, (n, fps, ms) in _session_frames(root).items():
        dur = ms[-1] / 1000.0 + 1.0 / fps
        t = np.arange(int(np.floor(dur * LABEL_FPS + 1e-6))) / LABEL_FPS
        t = t[t < dur]
        tms = np.round(t * 1000).astype(np.int64)
        frame = np.minimum(np.round(t * fps).astype(np.int64), n - 1)
        e = ev[ev["session_id"].astype(str) == sid]
        intention = np.array(["background"] * len(t), dtype=object)
        response = np.array(["go"] * len(t), dtype=object)
        cause = np.array(["none"] * len(t), dtype=object)
        for r in e.sort_values("start_ms").itertuples(index=False):
            cover = (tms >= r.start_ms) & (tms < r.end_ms)
            if r.layer == HL.LAYER_GOAL:
                intention[cover] = HL.DEFAULT_GOAL_EVENTS.get(int(r.event_type), "background")
            elif r.layer == HL.LAYER_STIMULUS and int(r.event_type) in HL.DEFAULT_STIMULUS_EVENTS:
                response[cover] = "stop"
            elif r.layer == HL.LAYER_CAUSE and int(r.event_type) in HL.DEFAULT_CAUSE_EVENTS:
                cause[cover] = HL.DEFAULT_CAUSE_EVENTS[int(r.event_type)]
        has_box = np.array([(sid, int(f)) in boxes for f in frame])
        split = splits.get(sid, "train")
        test2 = (split == "test") & (response == "stop") & np.isin(cause, HL.TEST2_CAUSES) & has_box
        rows.append(pd.DataFrame({"session": sid, "split": split, "sampled_idx": np.arange(len(t)),
                                  "timestamp_ms": tms, "frame": frame, "intention": intention,
                                  "response": response, "cause": cause, "risk_box": has_box, "test2": test2,
                                  "window": np.arange(len(t)) >= window - 1}))
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()


def table1(root: str, window: int = WINDOW_LENGTH) -> dict:
    """{"intention_response": DataFrame (split, intention) x (go, stop) window counts,
        "test2": Series cause -> Test2 window count}."""
    lf = label_frames(root, window)
    w = lf[lf["window"]]
    split_name = np.where(w["split"] == "test", "test1", "train")
    ir = pd.crosstab([split_name, w["intention"]], w["response"]).reindex(columns=["go", "stop"], fill_value=0)
    ir.index.names = ["split", "intention"]
    t2 = w[w["test2"]].groupby("cause").size().reindex(list(HL.TEST2_CAUSES), fill_value=0)
    return {"intention_response": ir, "test2": t2}


def format_table(tables: dict) -> str:
    ir, t2 = tables["intention_response"], tables["test2"]
    lines = ["intention x response (windows, T=%d at 3 fps)" % WINDOW_LENGTH, ir.to_string(), "",
             "test2 by cause (windows)", t2.to_string(), f"total test2: {int(t2.sum())}"]
    return "\n".join(lines)
