"""The `labels` stage on the HDD fixture: per-frame labels, windows, splits, Test2."""
from __future__ import annotations

import os

import pandas as pd
import pytest

import stages.labels as labels_stage
from schemas import hdd_layout as HL
from schemas import labels as LB
from stages.sources.errors import ClipError
from stages.sources.hdd import HddParams, HddSource, ReleaseReader
from stages.sources.videos import VideosParams, VideosSource
from tests.sources.hddfix import EVENTS_A, SESSION_A, SESSION_B, build_release
from tests.sources.localctx import make_env, run_stage
from tests.sources.videogen import write_video

N_SAMPLED = 60  # 600 frames at 30 fps sampled at 3 fps


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return build_release(tmp_path_factory.mktemp("hdd"))


@pytest.fixture(scope="module")
def hdd_clips(release, tmp_path_factory):
    env = make_env(tmp_path_factory.mktemp("wd"), release)
    return HddSource(HddParams(root=release, clip_seconds=10), env).clips()


def run_all(clips, tmp_path, params=labels_stage.LabelsParams()):
    out = {}
    for c in clips:
        _, reader, _ = run_stage(labels_stage.STAGE, c, params, tmp_path / c.clip_id)
        out[c.clip_id] = (c, reader.table(LB.FRAMES_TABLE).to_pandas(), reader.table(LB.WINDOWS_TABLE).to_pandas())
    return out


def expected_intention_a(source_frame: int) -> int:
    """Reference labels of session A straight from EVENTS_A (HDD frames = int(ms * 0.03))."""
    label = 0
    for layer, ident, s, e in EVENTS_A:
        if layer == "goal" and int(s * 0.03) <= source_frame <= int(e * 0.03):
            label = HL.INTENTION_CLASSES.index(HL.DEFAULT_GOAL_EVENTS[ident])
    return label


def test_per_frame_labels_match_the_events(hdd_clips, tmp_path):
    res = run_all([c for c in hdd_clips if c.session == SESSION_A], tmp_path)
    seen = {}
    for clip, frames, _ in res.values():
        for f, i in zip(frames[LB.COL_SOURCE_FRAME], frames[LB.COL_INTENTION]):
            assert seen.setdefault(int(f), int(i)) == int(i)  # clips that overlap agree
    assert sorted(seen) == list(range(0, 600, 10))
    assert all(seen[f] == expected_intention_a(f) for f in seen)
    # the intersection-passing event (frames 270..420) crosses the clip boundaries at 300 and 410
    ip = HL.INTENTION_CLASSES.index("intersection passing")
    assert [f for f in seen if seen[f] == ip] == list(range(270, 421, 10))


def test_deviate_is_stop_and_windows_take_the_last_frame(hdd_clips, tmp_path):
    res = run_all([c for c in hdd_clips if c.session == SESSION_A], tmp_path)
    frames = pd.concat([f for _, f, _ in res.values()]).drop_duplicates(LB.COL_SOURCE_FRAME).set_index(
        LB.COL_SOURCE_FRAME)
    assert frames.loc[210:240, LB.COL_RESPONSE_RAW].tolist() == ["deviate"] * 4
    assert frames.loc[210:240, LB.COL_RESPONSE].tolist() == [LB.RESPONSE_STOP] * 4
    assert frames.loc[450:480, LB.COL_RESPONSE_RAW].tolist() == ["stop"] * 4
    assert frames.loc[450:480, LB.COL_CAUSE].tolist() == ["congestion"] * 4
    assert frames[LB.COL_RESPONSE].sum() == 8
    windows = pd.concat([w for _, _, w in res.values()])
    # each window (end 19..59 in the session) belongs to exactly one clip
    ends = sorted(windows[LB.COL_WINDOW_END_FRAME] // 10)
    assert ends == list(range(19, N_SAMPLED))
    for _, w in windows.iterrows():
        assert w[LB.COL_RESPONSE] == frames.loc[w[LB.COL_WINDOW_END_FRAME], LB.COL_RESPONSE]
        assert w[LB.COL_INTENTION] == frames.loc[w[LB.COL_WINDOW_END_FRAME], LB.COL_INTENTION]
    assert set(windows[LB.COL_SPLIT]) == {"train"} and not windows[LB.COL_TEST2].any()
    stop_ends = sorted(windows.loc[windows[LB.COL_RESPONSE] == 1, LB.COL_WINDOW_END_FRAME])
    assert stop_ends == [210, 220, 230, 240, 450, 460, 470, 480]


def test_test_split_and_test2_windows(hdd_clips, tmp_path):
    res = run_all([c for c in hdd_clips if c.session == SESSION_B], tmp_path)
    windows = pd.concat([w for _, _, w in res.values()])
    assert set(windows[LB.COL_SPLIT]) == {"test1"}
    t2 = windows[windows[LB.COL_TEST2]]
    # stop for crossing pedestrian 12-13 s (frames 360..390) with risk boxes at 360..390
    assert sorted(t2[LB.COL_WINDOW_END_FRAME]) == [360, 370, 380, 390]
    assert set(t2[LB.COL_CAUSE]) == {"crossing pedestrian"} and set(t2[LB.COL_RESPONSE]) == {1}
    assert t2[list(LB.RISK_BOX)].values.tolist() == [[10, 20, 50, 90]] * 4
    assert set(t2[LB.COL_RISK_TRACK_ID]) == {7}
    intent = windows.set_index(LB.COL_WINDOW_END_FRAME)[LB.COL_INTENTION]
    assert intent.loc[190:270].tolist() == [HL.INTENTION_CLASSES.index("right turn")] * 9  # EAF goal id 0


def test_label_offset_uses_the_next_frame_across_the_clip_end(hdd_clips, tmp_path):
    a = [c for c in hdd_clips if c.session == SESSION_A]
    base = run_all(a, tmp_path / "o0")
    nxt = run_all(a, tmp_path / "o1", labels_stage.LabelsParams(label_offset=1))
    frames = pd.concat([f for _, f, _ in base.values()]).drop_duplicates(LB.COL_SOURCE_FRAME).set_index(
        LB.COL_SOURCE_FRAME)
    w1 = pd.concat([w for _, _, w in nxt.values()])
    assert sorted(w1[LB.COL_WINDOW_END_FRAME] // 10) == list(range(19, N_SAMPLED - 1))  # the last has no next
    for _, w in w1.iterrows():
        assert w[LB.COL_RESPONSE] == frames.loc[w[LB.COL_WINDOW_END_FRAME] + 10, LB.COL_RESPONSE]
    # clip 0's last window (end frame 290) takes frame 300's label from the lookahead
    assert 290 in set(nxt[f"{SESSION_A}_000000"][2][LB.COL_WINDOW_END_FRAME])


def test_bad_offset_and_window_mismatch(hdd_clips, tmp_path):
    with pytest.raises(ClipError, match="label_offset"):
        run_stage(labels_stage.STAGE, hdd_clips[0], labels_stage.LabelsParams(label_offset=40), tmp_path / "a")
    with pytest.raises(ClipError, match="window"):
        run_stage(labels_stage.STAGE, hdd_clips[0], labels_stage.LabelsParams(window=16), tmp_path / "b")


def test_counterfactual_table_for_ground_truth_sessions(tmp_path):
    root = build_release(tmp_path / "rel")
    gt = os.path.join(root, "ground_truth", SESSION_B)
    os.makedirs(gt)
    pd.DataFrame({"event_id": [0, 0, 0], "response": ["stop"] * 3, "frame": [370, 370, 500],
                  "timestamp_ms": [12333, 12333, 16667], "instance_id": [7, 9, 7], "class": ["person", "car", "person"],
                  "x1": [10.0, 100, 10], "y1": [20.0, 50, 20], "x2": [50.0, 150, 50], "y2": [90.0, 80, 90],
                  "visible_fraction": [1.0, 1, 1], "is_risk": [True, False, True],
                  "ego_stops_without": [False, True, False], "causal": [True, False, True]}).to_parquet(
        os.path.join(gt, "counterfactual.parquet"))
    env = make_env(tmp_path / "wd", root)
    clips = ReleaseReader(HddParams(root=root, clip_seconds=10, sessions=(SESSION_B,)), env, "synth", root,
                          ground_truth=True).clips()
    assert clips[0].meta.ground_truth_dir == gt
    rows = []
    for c in clips:
        _, reader, _ = run_stage(labels_stage.STAGE, c, labels_stage.LabelsParams(), tmp_path / c.clip_id)
        rows.append(reader.table(LB.COUNTERFACTUAL_TABLE).to_pandas())
    cf = pd.concat(rows)
    # only the test2 window ending at 370 has a cf sample within half a period
    assert cf[LB.COL_WINDOW_END_FRAME].tolist() == [370, 370]
    assert cf.set_index(LB.COL_INSTANCE_ID)[LB.COL_CAUSAL].to_dict() == {7: True, 9: False}


def test_counterfactual_table_covers_every_stop_window_of_a_train_session(tmp_path):
    """Train sessions have no Test2 windows; their Stop windows still get the truth (what
    `augment: counterfactual` trains with), their Go windows none."""
    root = build_release(tmp_path / "rel")
    gt = os.path.join(root, "ground_truth", SESSION_A)
    os.makedirs(gt)
    # cf samples at 460 (inside A's stop, frames 450..480) and at 300 (a Go frame)
    pd.DataFrame({"event_id": [0, 0, 1], "response": ["stop"] * 3, "frame": [460, 460, 300],
                  "timestamp_ms": [15333, 15333, 10000], "instance_id": [3, 4, 3], "class": ["car"] * 3,
                  "x1": [10.0, 100, 10], "y1": [20.0, 50, 20], "x2": [50.0, 150, 50], "y2": [90.0, 80, 90],
                  "visible_fraction": [1.0, 1, 1], "is_risk": [True, False, True],
                  "ego_stops_without": [False, True, False], "causal": [True, False, True]}).to_parquet(
        os.path.join(gt, "counterfactual.parquet"))
    env = make_env(tmp_path / "wd", root)
    clips = ReleaseReader(HddParams(root=root, clip_seconds=10, sessions=(SESSION_A,)), env, "synth", root,
                          ground_truth=True).clips()
    cf, windows = [], []
    for c in clips:
        _, reader, _ = run_stage(labels_stage.STAGE, c, labels_stage.LabelsParams(), tmp_path / c.clip_id)
        cf.append(reader.table(LB.COUNTERFACTUAL_TABLE).to_pandas())
        windows.append(reader.table(LB.WINDOWS_TABLE).to_pandas())
    cf, windows = pd.concat(cf), pd.concat(windows)
    assert set(windows[LB.COL_SPLIT]) == {LB.SPLIT_TRAIN} and not windows[LB.COL_TEST2].any()
    stop_ends = windows[windows[LB.COL_RESPONSE] == LB.RESPONSE_STOP][LB.COL_WINDOW_END_FRAME]
    assert 460 in set(stop_ends)
    # the Stop window ending at 460 has both objects; the Go window at 300 none (its sample is not asked for)
    assert sorted(cf[LB.COL_WINDOW_END_FRAME].tolist()) == [460, 460]
    assert cf.set_index(LB.COL_INSTANCE_ID)[LB.COL_CAUSAL].to_dict() == {3: True, 4: False}


def test_videos_source_labels_table_and_unlabelled(tmp_path):
    folder = tmp_path / "vids"
    folder.mkdir()
    write_video(folder / "drive one.mp4", 300, fps=30)
    write_video(folder / "other.mkv", 300, fps=30)
    labels = tmp_path / "labels.csv"
    pd.DataFrame({"video": ["drive one.mp4"] * 3, "frame": [0, 200, 250],
                  "intention": ["background", "left turn", 0], "response": ["go", "deviate", 0],
                  "split": ["train"] * 3}).to_csv(labels, index=False)
    env = make_env(tmp_path / "wd", tmp_path)
    clips = {c.session: c for c in VideosSource(VideosParams(path=str(folder), labels=str(labels)), env).clips()}
    assert sorted(clips) == ["drive_one", "other"]
    assert clips["drive_one"].split == "train" and clips["other"].split == "test"
    _, reader, _ = run_stage(labels_stage.STAGE, clips["drive_one"], labels_stage.LabelsParams(), tmp_path / "a")
    fr = reader.table(LB.FRAMES_TABLE).to_pandas().set_index(LB.COL_SOURCE_FRAME)
    assert fr.loc[[190, 200, 240, 250], LB.COL_INTENTION].tolist() == [0, 2, 2, 0]
    assert fr.loc[[190, 200, 240, 250], LB.COL_RESPONSE].tolist() == [0, 1, 1, 0]
    _, reader, _ = run_stage(labels_stage.STAGE, clips["other"], labels_stage.LabelsParams(), tmp_path / "b")
    w = reader.table(LB.WINDOWS_TABLE).to_pandas()
    assert len(w) == 11 and set(w[LB.COL_RESPONSE]) == {-1} and set(w[LB.COL_INTENTION]) == {-1}
    assert set(w[LB.COL_SPLIT]) == {"test1"}


def test_videos_source_val_split_gives_val_windows(tmp_path):
    folder = tmp_path / "vids"
    folder.mkdir()
    write_video(folder / "a.mp4", 300, fps=30)
    labels = tmp_path / "labels.csv"
    pd.DataFrame({"video": ["a.mp4"], "frame": [0], "response": ["go"], "split": ["Val"]}).to_csv(labels, index=False)
    env = make_env(tmp_path / "wd", tmp_path)
    (clip,) = VideosSource(VideosParams(path=str(folder), labels=str(labels)), env).clips()
    assert clip.split == "val"
    _, reader, _ = run_stage(labels_stage.STAGE, clip, labels_stage.LabelsParams(), tmp_path / "a")
    assert set(reader.table(LB.WINDOWS_TABLE).to_pandas()[LB.COL_SPLIT]) == {LB.SPLIT_VAL}
