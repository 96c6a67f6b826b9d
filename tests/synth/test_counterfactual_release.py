"""Counterfactual releases (stages/synth/counterfactual_release.py) and their clips in the `synth` source."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.api import Project
from schemas import hdd_layout as HL
from schemas import synth as SY
from schemas import tracks as TK
from stages.sources.video import sample_indices
from stages.synth import counterfactual_release as CR
from stages.synth.truth import SessionTruth

SAMPLE_FPS, WINDOW = 3.0, 20


@pytest.fixture(scope="module")
def cf_release(tiny_release, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("cf") / "release-cf")
    summary = CR.build_counterfactual_release(tiny_release, out, SY.CF_VIDEO_KINDS, 6, SAMPLE_FPS, WINDOW)
    return out, summary


def _factual_ego(release: str, sid: str) -> pd.DataFrame:
    return pd.read_parquet(os.path.join(release, HL.GROUND_TRUTH_DIR, sid, SY.EGO_TABLE))


def test_aligned_start_samples_the_factual_window():
    ts = np.arange(600) * 100.0  # 10 fps
    sampled = sample_indices(ts, SAMPLE_FPS)
    for end in sampled[[19, 20, 21, 40, 77]]:
        first, last = CR.aligned_start(ts, int(end), SAMPLE_FPS, WINDOW)
        own = sample_indices(ts[first:last + 1], SAMPLE_FPS) + first
        at = int(np.nonzero(sampled == end)[0][0])
        np.testing.assert_array_equal(own[-WINDOW:], sampled[at - WINDOW + 1: at + 1])
        assert own[-1] == end and first <= sampled[at - WINDOW + 1]
    with pytest.raises(ValueError, match="frame 101"):
        CR.aligned_start(ts, 101, SAMPLE_FPS, WINDOW)   # 101 is not a sampled frame
    with pytest.raises(ValueError, match="frame 10"):
        CR.aligned_start(ts, 10, SAMPLE_FPS, WINDOW)    # too early for a whole window


def test_one_session_per_frame_object_and_kind(tiny_release, cf_release):
    root, summary = cf_release
    index = pd.read_parquet(os.path.join(root, SY.CF_WINDOWS_TABLE))
    assert list(index.columns) == list(SY.CF_WINDOW_COLUMNS)
    assert summary["frames"] == 6 == index.groupby([SY.COL_SESSION_ID, SY.COL_FRAME]).ngroups
    with open(os.path.join(tiny_release, HL.SPLIT_FILES["test"])) as fh:
        assert set(index[SY.COL_SESSION_ID]) <= {x.strip() for x in fh}
    risk = pd.read_parquet(os.path.join(tiny_release, HL.RISK_BOXES_FILE))
    for (sid, end), g in index.groupby([SY.COL_SESSION_ID, SY.COL_FRAME]):
        truth = SessionTruth.load(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR, sid))
        visible = truth.boxes(int(end))
        visible = set(visible[visible[SY.COL_VISIBLE_FRACTION] > 0][SY.COL_INSTANCE_ID])
        for kind in SY.CF_VIDEO_KINDS:
            assert set(g[g[SY.COL_CF_KIND] == kind][SY.COL_INSTANCE_ID]) == visible
        reference = g[g[SY.COL_CF_KIND] == SY.CF_FACTUAL]
        assert len(reference) == 1 and reference[SY.COL_INSTANCE_ID].iloc[0] == SY.CF_NO_OBJECT
        labelled = risk[(risk[HL.COL_SESSION_ID] == sid) & (risk[SY.COL_FRAME] == end)]["track_id"]
        assert set(g[g[SY.COL_IS_RISK]][SY.COL_INSTANCE_ID]) == set(labelled)
    # without the labelled cause the re-simulated ego goes; without a bystander it still stops
    assert (index[index[SY.COL_IS_RISK]][SY.COL_RESPONSE] == HL.RESPONSE_GO).all()
    bystanders = index[~index[SY.COL_IS_RISK] & (index[SY.COL_CF_KIND] != SY.CF_FACTUAL)]
    assert len(bystanders) and (bystanders[SY.COL_RESPONSE] == HL.RESPONSE_STOP).mean() >= 0.8
    assert CR.build_counterfactual_release(tiny_release, root, SY.CF_VIDEO_KINDS, 6, SAMPLE_FPS, WINDOW) == summary


def test_each_session_is_its_window_without_the_object(tiny_release, cf_release):
    root, _ = cf_release
    index = pd.read_parquet(os.path.join(root, SY.CF_WINDOWS_TABLE))
    for row in index.itertuples(index=False):
        gt = os.path.join(root, HL.GROUND_TRUTH_DIR, row.cf_session_id)
        with open(os.path.join(gt, SY.CF_WINDOW_FILE)) as fh:
            assert json.load(fh) == dict(zip(index.columns, tuple(row)))
        truth = SessionTruth.load(gt)
        agents = pd.read_parquet(os.path.join(gt, SY.AGENTS_TABLE))
        assert row.instance_id not in set(agents[SY.COL_INSTANCE_ID])
        factual = _factual_ego(tiny_release, row.session_id)
        ego = pd.read_parquet(os.path.join(gt, SY.EGO_TABLE))
        ts = factual[SY.COL_TIMESTAMP_MS].to_numpy(float)
        own = sample_indices(ego[SY.COL_TIMESTAMP_MS].to_numpy(float), SAMPLE_FPS) + row.start_frame
        sampled = sample_indices(ts, SAMPLE_FPS)
        at = int(np.nonzero(sampled == row.frame)[0][0])
        # its own sampling picks the factual window's frames, the last one the Test2 frame
        np.testing.assert_array_equal(own[-WINDOW:], sampled[at - WINDOW + 1: at + 1])
        rows = factual[factual[SY.COL_FRAME].between(row.start_frame, row.start_frame + len(ego) - 1)]
        if row.cf_kind in (SY.CF_VIDEO_REMOVED, SY.CF_FACTUAL):
            # the factual camera path, frame for frame
            np.testing.assert_allclose(ego[SY.COL_X].to_numpy(), rows[SY.COL_X].to_numpy())
            np.testing.assert_allclose(ego[SY.COL_YAW].to_numpy(), rows[SY.COL_YAW].to_numpy())
        local_end = int(row.frame - row.start_frame)
        assert local_end < len(ego) and not (truth.render(local_end, (80, 45))[SY.INSTANCE] == row.instance_id).any()
    cap = cv2.VideoCapture(os.path.join(root, index.cf_session_id.iloc[0], "camera", "center",
                                        f"{index.cf_session_id.iloc[0]}.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == len(pd.read_parquet(os.path.join(root, HL.GROUND_TRUTH_DIR, index.cf_session_id.iloc[0],
                                                 SY.EGO_TABLE)))


def test_resimulated_session_leaves_the_factual_path_without_the_cause(tiny_release, cf_release):
    root, _ = cf_release
    index = pd.read_parquet(os.path.join(root, SY.CF_WINDOWS_TABLE))
    causes = index[index[SY.COL_IS_RISK] & (index[SY.COL_CF_KIND] == SY.CF_VIDEO_RESIMULATED)]
    assert len(causes)
    apart = []
    for row in causes.itertuples(index=False):
        ego = pd.read_parquet(os.path.join(root, HL.GROUND_TRUTH_DIR, row.cf_session_id, SY.EGO_TABLE))
        factual = _factual_ego(tiny_release, row.session_id).set_index(SY.COL_FRAME)
        end = int(row.frame - row.start_frame)
        # it starts where the film starts, and never brakes harder for k than the film did
        assert np.hypot(ego[SY.COL_X].iloc[0] - factual[SY.COL_X].loc[row.start_frame],
                        ego[SY.COL_Y].iloc[0] - factual[SY.COL_Y].loc[row.start_frame]) < 1e-6
        assert ego[SY.COL_SPEED_MPS].iloc[end] >= factual[SY.COL_SPEED_MPS].loc[row.frame] - 0.05
        apart.append(np.hypot(ego[SY.COL_X].iloc[end] - factual[SY.COL_X].loc[row.frame],
                              ego[SY.COL_Y].iloc[end] - factual[SY.COL_Y].loc[row.frame]))
    # a frame at the very start of a stop barely differs yet; later ones end metres away
    assert max(apart) > 1.0, apart


def test_build_rejects_unknown_kinds(tiny_release, tmp_path):
    with pytest.raises(ValueError, match="inpainted"):
        CR.build_counterfactual_release(tiny_release, str(tmp_path / "x"), ("inpainted",), 1, SAMPLE_FPS, WINDOW)
    assert not (tmp_path / "x").exists()


SOURCE = {"kind": "synth", "sessions": 2, "seed": 5, "size": [320, 180], "fps": 10, "duration": 24,
          "test_fraction": 0.5, "workers": 1}
STAGES = {"frames": {"params": {"fps": 3, "perception_size": [320, 180], "model_size": [64, 64], "track_fps": 10}},
          "tracks": {"backend": "sim", "params": {"track_fps": 10}}}


@pytest.fixture(scope="module")
def pipeline_dir(tmp_path_factory):
    """One store and release for the pipeline tests below: the later reuses the factual clips'
    perception of the earlier."""
    return tmp_path_factory.mktemp("cf_pipeline")


@pytest.mark.slow
def test_counterfactual_clips_through_the_pipeline(pipeline_dir):
    def project(**extra):
        raw = {"store": str(pipeline_dir / "store"), "sources": {"demo": {**SOURCE, **extra}}, "stages": STAGES}
        return Project.from_dict(raw, base_dir=str(pipeline_dir))

    plain = project()
    with_cf = project(counterfactual_video=[SY.CF_VIDEO_REMOVED], counterfactual_frames=1)
    factual = {c.clip_id: c.identity for c in plain.clips()}
    clips = with_cf.clips()
    cf = [c for c in clips if c.split == SY.CF_SPLIT]
    # asking for counterfactuals adds clips and re-keys none of the factual ones
    assert {c.clip_id: c.identity for c in clips if c.split != SY.CF_SPLIT} == factual
    assert len(cf) >= 2 and all(c.meta.n_sampled >= 20 for c in cf)
    report = with_cf.run(until="tracks", scheduler="sync")
    assert report.ok, report.failures
    seen = {}
    for c in cf:
        with open(os.path.join(c.meta.ground_truth_dir, SY.CF_WINDOW_FILE)) as fh:
            record = json.load(fh)
        tracks = with_cf.reader("tracks", c.clip_id).table(TK.TRACKS_TABLE).to_pandas()
        key = (record[SY.COL_FRAME], record[SY.COL_CF_KIND], record[SY.COL_INSTANCE_ID])
        seen[key] = set(tracks[TK.COL_INSTANCE_ID])
    removed = [key for key in seen if key[1] == SY.CF_VIDEO_REMOVED]
    assert removed
    for frame, _, k in removed:
        reference = seen[(frame, SY.CF_FACTUAL, SY.CF_NO_OBJECT)]
        # the tracker sees k in the window as filmed, never in the window without it, and the others in both
        assert k in reference and k not in seen[(frame, SY.CF_VIDEO_REMOVED, k)]
        assert (reference - {k, -1}) & seen[(frame, SY.CF_VIDEO_REMOVED, k)]


def test_train_release_renders_removals_of_train_sessions_labelled_by_the_truth(tiny_release, tmp_path):
    out = str(tmp_path / "release-cf-train")
    summary = CR.build_counterfactual_release(tiny_release, out, (SY.CF_VIDEO_REMOVED,), 4, SAMPLE_FPS, WINDOW,
                                              split="train")
    index = pd.read_parquet(os.path.join(out, SY.CF_WINDOWS_TABLE))
    with open(os.path.join(tiny_release, HL.SPLIT_FILES["train"])) as fh:
        train = {x.strip() for x in fh if x.strip()}
    assert summary["frames"] == 4 and set(index[SY.COL_SESSION_ID]) <= train
    assert set(index[SY.COL_CF_KIND]) == {SY.CF_VIDEO_REMOVED}   # no factual references
    # the rendered window's label is the world's, the truth masking-based training reads too: Go
    # exactly where the session's counterfactual table calls the object causal at the nearest sample
    # (10 fps video sampled at 3 fps: within 2 frames)
    for row in index.itertuples(index=False):
        cf = pd.read_parquet(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR, row.session_id, SY.COUNTERFACTUAL_TABLE))
        near = cf[(cf[SY.COL_FRAME] - row.frame).abs() <= 2]
        near = near[near[SY.COL_FRAME] == near[SY.COL_FRAME].iloc[(near[SY.COL_FRAME] - row.frame).abs().argmin()]]
        at = near[near[SY.COL_INSTANCE_ID] == row.instance_id]
        assert len(at) == 1 and (row.response == HL.RESPONSE_GO) == bool(at[SY.COL_CAUSAL].iloc[0]), row
    assert set(index[SY.COL_RESPONSE]) == {HL.RESPONSE_GO, HL.RESPONSE_STOP}
    # a test release of the same frames count is another release (another request)
    assert CR.build_counterfactual_release(tiny_release, out, (SY.CF_VIDEO_REMOVED,), 4, SAMPLE_FPS, WINDOW,
                                           split="train") == summary
    with pytest.raises(ValueError, match="split"):
        CR.risk_frames(tiny_release, SAMPLE_FPS, 2, "val")
    with pytest.raises(ValueError, match="removed"):
        CR.build_counterfactual_release(tiny_release, str(tmp_path / "y"), SY.CF_VIDEO_KINDS, 1, SAMPLE_FPS, WINDOW,
                                        split="train")


TRAIN_STAGES = {**STAGES, "segmentation": {"backend": "sim"}, "depth": {"backend": "sim"},
                "unproject": {"params": {"position": "center"}}, "graphs": {},
                "train": {"device": "cpu", "params": {"config": "tiny", "augment": "placebo", "stage1_iters": 1,
                                                      "stage2_iters": 2, "batch_size": 2, "num_workers": 0,
                                                      "model_overrides": {"input_size": 64},
                                                      "counterfactual_windows": True}}}


@pytest.mark.slow
def test_training_fits_the_rendered_counterfactual_windows_of_train_sessions(pipeline_dir):
    from schemas import train as TR
    from stages.driver_model.checkpoint import load_checkpoint

    def project(**extra):
        raw = {"store": str(pipeline_dir / "store"), "sources": {"demo": {**SOURCE, **extra}}, "stages": TRAIN_STAGES}
        return Project.from_dict(raw, base_dir=str(pipeline_dir))

    plain, rendered = project(), project(counterfactual_train_frames=1)
    factual = {c.clip_id: c.identity for c in plain.clips()}
    clips = rendered.clips()
    cf = [c for c in clips if c.split == SY.CF_TRAIN_SPLIT]
    assert {c.clip_id: c.identity for c in clips if c.split != SY.CF_TRAIN_SPLIT} == factual
    assert cf and all(c.session.startswith("cf-") for c in cf)
    # without rendered clips the param is a clear error naming the source setting
    report = plain.run(until="train", scheduler="sync")
    assert not report.ok and "counterfactual_train_frames" in str(report.failures)
    report = rendered.run(until="train", scheduler="sync")
    assert report.ok, report.failures
    _, _, extra = load_checkpoint(rendered.reader("train").local_path(TR.CHECKPOINT_FILE))
    labels = rendered.readers("labels")
    factual_windows = sum(int((labels[c.clip_id].table("windows").to_pandas()["split"] == "train").sum())
                          for c in clips if c.split == "train")
    # every rendered clip adds its one window to the fitted windows
    assert extra[TR.EXTRA_TRAIN_WINDOWS] == factual_windows + len(cf)
