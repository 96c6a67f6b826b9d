"""The written release: HDD layout, video, labels, determinism, counterfactual (splits and stats:
test_splits_and_stats.py)."""
from __future__ import annotations

import filecmp
import glob
import json
import os
import re

import cv2
import numpy as np
import pandas as pd

from schemas import hdd_layout as HL
from schemas import synth as SY
from stages.synth import SynthParams, generate
from stages.synth.stats import label_frames


def _sessions(root):
    return sorted(glob.glob(os.path.join(root, HL.SESSION_GLOB)))


def test_layout_and_session_ids(tiny_release, tiny_params):
    assert os.path.exists(os.path.join(tiny_release, SY.SUCCESS_MARKER))
    sdirs = _sessions(tiny_release)
    assert len(sdirs) == tiny_params.sessions
    ids = []
    for sdir in sdirs:
        m = re.match(r"(\d{8})/(\d{4})-(\d{2})-(\d{2})-(\d{2})-(\d{2})-(\d{2})_new_0\.75$",
                     os.path.relpath(sdir, tiny_release))
        assert m, sdir
        sid = m.group(2) + m.group(3) + m.group(4) + m.group(5) + m.group(6)
        assert m.group(1) == sid[:8]
        vids = glob.glob(os.path.join(sdir, HL.VIDEO_GLOB))
        assert [os.path.basename(v) for v in vids] == [f"{sid}.mp4"]
        for rel in (HL.TIMESTAMPS_FILE, HL.CAN_FILE, HL.CALIBRATION_FILE):
            assert os.path.exists(os.path.join(sdir, rel)), rel
        gt = os.path.join(tiny_release, HL.GROUND_TRUTH_DIR, sid)
        for name in (SY.CAMERA_FILE, SY.EGO_TABLE, SY.AGENTS_TABLE, SY.APPEARANCE_TABLE, SY.COUNTERFACTUAL_TABLE,
                     SY.ROUTE_TABLE, SY.LIGHTS_TABLE, SY.CONSTRAINTS_TABLE):
            assert os.path.exists(os.path.join(gt, name)), name
        cal = json.load(open(os.path.join(sdir, HL.CALIBRATION_FILE)))
        assert cal["width"] == tiny_params.size[0] and abs(cal["K"][0][0] - 160 / np.tan(np.radians(40))) < 1e-6
        can = pd.read_parquet(os.path.join(sdir, HL.CAN_FILE))
        assert list(can.columns) == list(SY.CAN_COLUMNS)
        ids.append(sid)
    assert len(set(ids)) == len(ids)
    split = {}
    for name, rel in HL.SPLIT_FILES.items():
        for line in open(os.path.join(tiny_release, rel)):
            split[line.strip()] = name
    assert sorted(split) == sorted(ids) and set(split.values()) == {"train", "val", "test"}
    ev = pd.read_parquet(os.path.join(tiny_release, HL.EVENTS_FILE))
    assert list(ev.columns) == list(HL.EVENT_COLUMNS)
    assert set(ev["layer"]) <= {HL.LAYER_GOAL, HL.LAYER_STIMULUS, HL.LAYER_CAUSE}
    assert set(ev.loc[ev.layer == HL.LAYER_STIMULUS, "event_type"]) <= set(HL.DEFAULT_STIMULUS_EVENTS)
    assert set(ev.loc[ev.layer == HL.LAYER_CAUSE, "event_type"]) <= set(HL.DEFAULT_CAUSE_EVENTS)
    assert (ev["end_ms"] > ev["start_ms"]).all()
    rb = pd.read_parquet(os.path.join(tiny_release, HL.RISK_BOXES_FILE))
    assert list(rb.columns) == list(HL.RISK_BOX_COLUMNS)
    assert set(rb["cause"]) <= set(HL.TEST2_CAUSES)


def test_video_decodes_with_opencv_and_pyav(tiny_release, tiny_params):
    import av

    n_expected = int(tiny_params.duration * tiny_params.fps)
    for sdir in _sessions(tiny_release):
        vid = glob.glob(os.path.join(sdir, HL.VIDEO_GLOB))[0]
        cap = cv2.VideoCapture(vid)
        n = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            assert img.shape == (tiny_params.size[1], tiny_params.size[0], 3)
            n += 1
        assert n == n_expected
        with av.open(vid) as c:
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        assert len(frames) == n_expected
        ts = pd.read_csv(os.path.join(sdir, HL.TIMESTAMPS_FILE))
        assert len(ts) == n_expected and ts["timestamp_ms"].is_monotonic_increasing
        # the picture moves: consecutive frames differ, and not all pixels are sky
        assert np.abs(frames[10].astype(int) - frames[30].astype(int)).mean() > 2


def test_video_matches_the_truth_rendering(tiny_release):
    from stages.synth.truth import SessionTruth

    sid = sorted(os.listdir(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR)))[0]
    truth = SessionTruth.load(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR, sid))
    vid = glob.glob(os.path.join(tiny_release, "*", "*", "camera", "center", f"{sid}.mp4"))[0]
    cap = cv2.VideoCapture(vid)
    for _ in range(41):
        ok, img = cap.read()
    clean = truth.image(40)
    # noise, exposure and compression only: the mean absolute difference stays small
    assert np.abs(img.astype(int) - clean.astype(int)).mean() < 14


def test_deterministic_tables(tiny_release, tiny_params, tmp_path):
    other = str(tmp_path / "again")
    generate(other, tiny_params)
    names = [HL.EVENTS_FILE, HL.RISK_BOXES_FILE, *HL.SPLIT_FILES.values()]
    for sid in os.listdir(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR)):
        for n in (SY.EGO_TABLE, SY.AGENTS_TABLE, SY.APPEARANCE_TABLE, SY.COUNTERFACTUAL_TABLE, SY.ROUTE_TABLE,
                  SY.CAMERA_FILE, SY.LIGHTS_TABLE, SY.CONSTRAINTS_TABLE):
            names.append(os.path.join(HL.GROUND_TRUTH_DIR, sid, n))
    for rel in names:
        assert filecmp.cmp(os.path.join(tiny_release, rel), os.path.join(other, rel), shallow=False), rel
    # a different seed gives different labels
    diff = str(tmp_path / "seed")
    generate(diff, SynthParams(**{**tiny_params.__dict__, "seed": tiny_params.seed + 1, "sessions": 1,
                                  "duration": 10.0}))
    a = pd.read_parquet(os.path.join(diff, HL.EVENTS_FILE))
    assert not a.equals(pd.read_parquet(os.path.join(tiny_release, HL.EVENTS_FILE)).iloc[: len(a)])


def test_generate_is_idempotent(tiny_release, tiny_params):
    before = os.path.getmtime(os.path.join(tiny_release, SY.SUCCESS_MARKER))
    summary = generate(tiny_release, tiny_params)
    assert os.path.getmtime(os.path.join(tiny_release, SY.SUCCESS_MARKER)) == before
    assert summary["sessions"] == tiny_params.sessions


def test_risk_object_is_on_the_planned_path(tiny_release):
    rb = pd.read_parquet(os.path.join(tiny_release, HL.RISK_BOXES_FILE))
    assert len(rb) > 0
    checked = 0
    for sid, g in rb.groupby("session_id"):
        gt = os.path.join(tiny_release, HL.GROUND_TRUTH_DIR, sid)
        route = pd.read_parquet(os.path.join(gt, SY.ROUTE_TABLE))
        agents = pd.read_parquet(os.path.join(gt, SY.AGENTS_TABLE))
        ego = pd.read_parquet(os.path.join(gt, SY.EGO_TABLE)).set_index("frame")
        fps = 1000.0 / ego["timestamp_ms"].diff().median()
        pts = route[["x", "y"]].to_numpy()
        for r in g.iloc[:: max(len(g) // 10, 1)].itertuples(index=False):
            e = ego.loc[r.frame]
            j = int(np.argmin(np.hypot(pts[:, 0] - e.x, pts[:, 1] - e.y)))
            ahead = pts[j: j + 60]
            # the risk object is on the path ahead now or within the next 4 s
            a = agents[(agents.instance_id == r.track_id) & (agents.frame >= r.frame) &
                       (agents.frame <= r.frame + int(4 * fps))]
            assert len(a)
            d = np.hypot(a.x.to_numpy()[:, None] - ahead[None, :, 0], a.y.to_numpy()[:, None] - ahead[None, :, 1])
            assert d.min() < 3.5, (sid, r.frame, r.cause, d.min())
            checked += 1
    assert checked > 0


def test_counterfactual_table(tiny_release):
    cfs = []
    for sid in os.listdir(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR)):
        cf = pd.read_parquet(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR, sid, SY.COUNTERFACTUAL_TABLE))
        assert list(cf.columns) == list(SY.COUNTERFACTUAL_COLUMNS)
        assert (cf["causal"] == ~cf["ego_stops_without"]).all()
        cfs.append(cf)
    cf = pd.concat(cfs)
    assert len(cf) > 0
    risk = cf[cf.is_risk]
    other = cf[~cf.is_risk]
    assert len(risk) and len(other)
    assert risk["causal"].mean() >= 0.9
    assert other["causal"].mean() <= 0.05


def test_label_frames_have_several_intentions(tiny_release):
    lf = label_frames(tiny_release)
    assert lf["intention"].nunique() >= 3
    assert set(lf["response"]) == {"go", "stop"}
