"""Rendered counterfactual windows (stages/synth/counterfactual_video.py) on the tiny release."""
from __future__ import annotations

import glob
import os

import cv2
import numpy as np
import pandas as pd
import pytest

from schemas import hdd_layout as HL
from schemas import synth as SY
from stages.synth import counterfactual_video as CV
from stages.synth import session_infos

WINDOW_SOURCE_FRAMES = 64  # 20 frames at 3 fps on a 10 fps video: the last 6.3 s


@pytest.fixture(scope="module")
def worlds(tiny_params):
    return {i.session_id: CV.session_world(i, tiny_params) for i in session_infos(tiny_params)}


def _truth_table(release: str, session_id: str, name: str) -> pd.DataFrame:
    return pd.read_parquet(os.path.join(release, HL.GROUND_TRUTH_DIR, session_id, name))


def _counterfactual_rows(release: str, worlds) -> pd.DataFrame:
    """Every session's counterfactual table, with its session id."""
    return pd.concat([_truth_table(release, s, SY.COUNTERFACTUAL_TABLE).assign(session_id=s) for s in worlds])


def test_session_world_rebuilds_the_written_session(tiny_release, worlds):
    for sid, w in worlds.items():
        for name, table in ((SY.EGO_TABLE, w.ego), (SY.AGENTS_TABLE, w.agents), (SY.APPEARANCE_TABLE, w.appearance)):
            pd.testing.assert_frame_equal(_truth_table(tiny_release, sid, name), table.reset_index(drop=True),
                                          obj=f"{sid}/{name}")


def test_removed_has_no_pixel_of_the_object_and_every_other_object_where_it_was(tiny_release, worlds):
    cf = _counterfactual_rows(tiny_release, worlds)
    rows = cf[cf[SY.COL_IS_RISK]].groupby("session_id").head(1)
    assert len(rows) >= 2
    checked = 0
    for r in rows.itertuples(index=False):
        w, k, end = worlds[r.session_id], int(r.instance_id), int(r.frame)
        factual, removed = w.scene(), CV.removed_scene(w, k)
        for f in range(max(end - WINDOW_SOURCE_FRAMES + 1, 0), end + 1, 9):
            a, b = factual.render(f, truth=True), removed.render(f, truth=True)
            was_k = a[SY.INSTANCE] == k
            assert not (b[SY.INSTANCE] == k).any(), (r.session_id, f)
            for key in (SY.INSTANCE, SY.SEMANTIC, SY.DEPTH):
                np.testing.assert_array_equal(a[key][~was_k], b[key][~was_k], err_msg=f"{r.session_id} {f} {key}")
            # the colour pass fills polygons far to near, the truth pass z-buffers: their edges may
            # disagree by a pixel, so the picture changes only within one pixel of k's mask
            near_k = cv2.dilate(was_k.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            np.testing.assert_array_equal(a["image"][~near_k], b["image"][~near_k], err_msg=f"{r.session_id} {f}")
            if was_k.any():
                # what was behind k is drawn there instead: the road, a building, the sky, or another object
                assert (b[SY.DEPTH][was_k] > a[SY.DEPTH][was_k]).all()
                checked += 1
            # every other object's box is where it was; one k hid completely may appear
            fb, rb = factual.boxes(f), removed.boxes(f)
            others = fb[fb[SY.COL_INSTANCE_ID] != k].set_index(SY.COL_INSTANCE_ID)[list(SY.BOX)]
            assert k not in set(rb[SY.COL_INSTANCE_ID]) and set(others.index) <= set(rb[SY.COL_INSTANCE_ID])
            pd.testing.assert_frame_equal(rb.set_index(SY.COL_INSTANCE_ID)[list(SY.BOX)].loc[others.index], others)
    assert checked >= 2


def test_rendered_frames_carry_the_videos_own_noise(tiny_release, worlds):
    sid = sorted(worlds)[0]
    w = worlds[sid]
    video = glob.glob(os.path.join(tiny_release, w.info.folder, os.path.dirname(HL.TIMESTAMPS_FILE), "*.mp4"))[0]
    frames = [30, 41]
    rendered = CV.render_frames(w, w.scene(), frames)
    cap = cv2.VideoCapture(video)
    decoded = {}
    for f in range(max(frames) + 1):
        ok, img = cap.read()
        assert ok
        decoded[f] = img
    for q, f in enumerate(frames):
        clean = w.scene().render(f)["image"]
        to_rendered = np.abs(decoded[f].astype(int) - rendered[q].astype(int)).mean()
        to_clean = np.abs(decoded[f].astype(int) - clean.astype(int)).mean()
        # the same gains and noise frame as the video: what is left is H.264's loss
        assert to_rendered < 0.75 * to_clean, (f, to_rendered, to_clean)


def test_resimulated_response_agrees_with_the_counterfactual_table(tiny_release, worlds):
    cf = _counterfactual_rows(tiny_release, worlds)
    agree, total, moved = 0, 0, 0
    for r in cf.groupby(["session_id", SY.COL_FRAME]).head(3).itertuples(index=False):
        w, k, end = worlds[r.session_id], int(r.instance_id), int(r.frame)
        start = max(end - WINDOW_SOURCE_FRAMES + 1, 0)
        res = CV.resimulated(w, k, start, end)
        # before the window nothing changes; the world's other objects are where they were
        pd.testing.assert_frame_equal(res.ego.iloc[:start].reset_index(drop=True),
                                      w.ego.iloc[:start].reset_index(drop=True))
        assert k not in set(res.scene.agents[SY.COL_INSTANCE_ID])
        pd.testing.assert_frame_equal(res.scene.agents, CV.removed_scene(w, k).agents)
        expected = HL.RESPONSE_STOP if r.ego_stops_without else HL.RESPONSE_GO
        agree += res.response == expected
        total += 1
        if res.response == HL.RESPONSE_GO:
            # without its cause the ego drives on: by the last frame it is ahead of where it stopped
            ahead = np.hypot(res.ego[SY.COL_X].iloc[end] - w.ego[SY.COL_X].iloc[start],
                             res.ego[SY.COL_Y].iloc[end] - w.ego[SY.COL_Y].iloc[start])
            factual = np.hypot(w.ego[SY.COL_X].iloc[end] - w.ego[SY.COL_X].iloc[start],
                               w.ego[SY.COL_Y].iloc[end] - w.ego[SY.COL_Y].iloc[start])
            moved += ahead > factual + 0.5
    # the table re-simulates from CF_LEAD_S before the event, a window from its first frame: nearly always the same
    assert total >= 20 and agree / total >= 0.9, (agree, total)
    assert moved >= 1


def test_counterfactual_scene_names_its_kinds_and_checks_the_window(worlds):
    w = worlds[sorted(worlds)[0]]
    k = int(w.agents[SY.COL_INSTANCE_ID].iloc[0])
    scene, response = CV.counterfactual_scene(w, SY.CF_VIDEO_REMOVED, k, 0, 10)
    assert response is None and k not in set(scene.agents[SY.COL_INSTANCE_ID])
    _, response = CV.counterfactual_scene(w, SY.CF_VIDEO_RESIMULATED, k, 0, 10)
    assert response in HL.RESPONSE_CLASSES
    with pytest.raises(ValueError, match="inpainted"):
        CV.counterfactual_scene(w, "inpainted", k, 0, 10)
    with pytest.raises(ValueError, match=w.info.session_id):
        CV.resimulated(w, k, 5, w.n_frames)
