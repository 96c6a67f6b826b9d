"""Scoring: batched == sequential, edge windows, baselines, and the score stage on real files."""
from __future__ import annotations

import os

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from pipeline.stage import TOLERANCE, Clip, StageContext
from schemas import frames as FR
from schemas import graphs as GR
from schemas import labels as LB
from schemas import scores as SC
from schemas import train as TR
from schemas.graphs import EGO_TRACK_ID, EMPTY_TRACK_ID
from schemas.labelspace import THING_CLASSES
from stages import score as score_stage
from stages.driver_model.batch import WindowBatch
from stages.driver_model.checkpoint import save_checkpoint
from stages.driver_model.config import ModelConfig
from stages.driver_model.model import build_model
from stages.scoring.baselines import random_scores, ranks, window_seed
from stages.scoring.droid import score_window_batched, score_window_sequential
from stages.driver_model.windows import load_window
from stages.training.fixtures import DirArtifact

T, SIZE, K = 8, 64, 5          # small windows so that a forward takes ~30 ms on one core
SOURCE = (640, 360)


@pytest.fixture(autouse=True)
def _one_thread():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    cfg = ModelConfig.tiny(frames=T, input_size=SIZE, top_k=K)
    return build_model(cfg).eval(), cfg


def clip_graphs(n_frames: int, tracks: dict[int, range], seed: int = 0):
    """Graph arrays of a clip: tracklet id -> frames where it is a node (slots shuffle per frame)."""
    rng = np.random.default_rng(seed)
    n = K + 1
    tid = np.full((n_frames, n), EMPTY_TRACK_ID, np.int64)
    tid[:, 0] = EGO_TRACK_ID
    valid = np.zeros((n_frames, n), np.uint8)
    valid[:, 0] = 1
    box = np.zeros((n_frames, n, 4), np.float32)
    box[:, 0] = (0, 0, SIZE, SIZE)
    cls = np.full((n_frames, n), -1, np.int8)
    pos = np.zeros((n_frames, n, 3), np.float32)  # ego at the origin; tracklet k at (k, 0, 2k): k * sqrt(5) away
    for f in range(n_frames):
        present = [k for k, frames in tracks.items() if f in frames]
        slots = 1 + rng.permutation(K)[: len(present)]
        for k, s in zip(present, slots):
            x, y = (7 * k + 2 * f) % (SIZE - 20), (3 * k) % (SIZE - 20)
            box[f, s] = (x + 0.3, y + 0.6, x + 12.5, y + 18.2)
            tid[f, s], valid[f, s], cls[f, s] = k, 1, k % 2
            pos[f, s] = (k, 0, 2 * k)
    return {
        GR.NODE_TRACK_ID: tid, GR.NODE_VALID: valid, GR.NODE_BOX: box, GR.NODE_CLASS: cls, GR.NODE_POS: pos,
        GR.THING_ADJ: (rng.random((n_frames, n, n)) < 0.6).astype(np.uint8),
        GR.STUFF_MASK: (rng.random((n_frames, 8, 28, 28)) < 0.3).astype(np.uint8),
        GR.STUFF_ADJ: (rng.random((n_frames, 8)) < 0.5).astype(np.uint8),
    }


def window_from(g: dict, end: int, seed: int = 0) -> WindowBatch:
    sl = slice(end - T + 1, end + 1)
    rng = np.random.default_rng(seed)
    return WindowBatch(
        frames=torch.from_numpy(rng.integers(0, 256, (1, T, SIZE, SIZE, 3), dtype=np.uint8)),
        mask=torch.ones(1, T, SIZE, SIZE),
        node_box=torch.from_numpy(g[GR.NODE_BOX][sl])[None],
        node_valid=torch.from_numpy(g[GR.NODE_VALID][sl] != 0)[None],
        node_track_id=torch.from_numpy(g[GR.NODE_TRACK_ID][sl])[None],
        thing_adj=torch.from_numpy(g[GR.THING_ADJ][sl].astype(np.float32))[None],
        stuff_mask=torch.from_numpy(g[GR.STUFF_MASK][sl].astype(np.float32))[None],
        stuff_adj=torch.from_numpy(g[GR.STUFF_ADJ][sl].astype(np.float32))[None],
        intention=torch.tensor([-1]), response=torch.tensor([-1]))


def assert_same_scores(a, b, atol=TOLERANCE):
    """Equal within the tolerance policy of batch-shape knobs (pipeline.stage.TOLERANCE)."""
    np.testing.assert_array_equal(a.track_ids, b.track_ids)
    assert a.go_baseline == pytest.approx(b.go_baseline, abs=atol)
    np.testing.assert_allclose(a.go_removed, b.go_removed, atol=atol)
    np.testing.assert_allclose(a.attention, b.attention, atol=atol)
    np.testing.assert_allclose(a.intention_prob, b.intention_prob, atol=atol)
    np.testing.assert_array_equal(a.box_model, b.box_model)
    np.testing.assert_array_equal(a.last_frame, b.last_frame)
    np.testing.assert_array_equal(a.candidate, b.candidate)
    np.testing.assert_allclose(a.go_placebo, b.go_placebo, atol=atol)  # NaN where none: equal too
    np.testing.assert_array_equal(a.placebo_clear, b.placebo_clear)


@pytest.mark.parametrize("chunk", [1, 3, 64])
def test_batched_equals_sequential(model, chunk):
    m, _ = model
    # 4 tracklets; 12 only in the first frames, 13 only in the last ones
    g = clip_graphs(T, {11: range(T), 12: range(0, 3), 13: range(5, T), 14: range(2, 6)})
    w = window_from(g, T - 1)
    seq = score_window_sequential(m, w)
    bat = score_window_batched(m, w, chunk_size=chunk)
    assert list(bat.track_ids) == [11, 12, 13, 14]
    assert_same_scores(bat, seq)
    # candidates = nodes of the last frame: 11 and 13; only they get a placebo
    assert bat.candidate.tolist() == [True, False, True, False]
    assert np.isfinite(bat.go_placebo).tolist() == [True, False, True, False]
    # the interventions change the model's input, so they change its output
    assert np.ptp(np.r_[bat.go_baseline, bat.go_removed]) > 0


def test_batched_with_precomputed_baseline(model):
    m, _ = model
    g = clip_graphs(T, {1: range(T), 2: range(3, T)})
    w = window_from(g, T - 1)
    from stages.scoring.droid import score_baseline
    base = score_baseline(m, w)
    assert_same_scores(score_window_batched(m, w, 2, baseline=base), score_window_sequential(m, w))


def test_window_with_zero_and_one_tracklet(model):
    m, _ = model
    empty = score_window_batched(m, window_from(clip_graphs(T, {}), T - 1), 4)
    assert len(empty.track_ids) == 0 and len(empty.go_removed) == 0 and empty.risk_index is None
    assert 0.0 < empty.go_baseline < 1.0
    w = window_from(clip_graphs(T, {5: range(T)}), T - 1)
    one = score_window_batched(m, w, 4)
    assert list(one.track_ids) == [5] and one.risk_index == 0
    assert_same_scores(one, score_window_sequential(m, w))


def test_tracklet_in_some_frames_box_from_its_last_frame(model):
    m, _ = model
    g = clip_graphs(T, {3: range(1, 4), 4: range(T)})
    w = window_from(g, T - 1)
    s = score_window_batched(m, w, 8)
    i = list(s.track_ids).index(3)
    assert s.last_frame[i] == 3 and s.frames_present[i] == 3
    slot = int(np.flatnonzero(g[GR.NODE_TRACK_ID][3] == 3)[0])
    np.testing.assert_array_equal(s.box_model[i], g[GR.NODE_BOX][3, slot])
    # correlation score = mean ego attention over exactly the frames where it is a node
    from stages.scoring.droid import score_baseline
    _, _, att, readout = score_baseline(m, w)
    assert readout is None                                   # droid has no attention read-out
    rows = [att[t, int(np.flatnonzero(g[GR.NODE_TRACK_ID][t] == 3)[0])] for t in range(1, 4)]
    assert s.attention[i] == pytest.approx(float(np.mean(rows)), abs=1e-6)


def test_random_baseline_is_stable_and_uniform():
    a = random_scores("clipA", 120, 5)
    np.testing.assert_array_equal(a, random_scores("clipA", 120, 5))
    assert not np.array_equal(a, random_scores("clipA", 123, 5))
    assert window_seed("clipA", 120) == window_seed("clipA", 120)
    picks = np.bincount([int(np.argmax(random_scores("c", f, 4))) for f in range(4000)], minlength=4)
    assert picks.min() > 900  # ~1000 each when uniform


def test_ranks_descending_and_the_tie_seed_is_required():
    r = ranks(np.array([0.2, 0.9, 0.2, 0.5]), np.array([8, 3, 5, 1]), tie_seed=3)
    assert r[1] == 1 and r[3] == 2 and sorted(r[[0, 2]].tolist()) == [3, 4]
    with pytest.raises(TypeError):   # no silent fallback to ascending track id
        ranks(np.array([0.2, 0.2]), np.array([1, 2]))


def test_seeded_ties_pick_each_tied_id_equally_often_and_keep_the_score_order():
    tids = np.array([4, 9, 17])
    tied = np.zeros(3)
    firsts = [int(tids[np.argmin(ranks(tied, tids, tie_seed=window_seed("c", f)))]) for f in range(3000)]
    counts = np.bincount(np.searchsorted(tids, firsts), minlength=3)
    assert counts.min() > 900, counts                 # ~1000 each: not the lowest id every time
    seed = window_seed("c", 7)
    np.testing.assert_array_equal(ranks(tied, tids, tie_seed=seed), ranks(tied, tids, tie_seed=seed))
    # the draw belongs to the ids, not to where they sit in the list
    perm = np.array([2, 0, 1])
    assert {int(t): int(r) for t, r in zip(tids, ranks(tied, tids, tie_seed=seed))} == \
        {int(t): int(r) for t, r in zip(tids[perm], ranks(tied, tids[perm], tie_seed=seed))}
    # scores still decide where they differ, candidates still come first
    scores, cand = np.array([0.2, 0.9, 0.2, 0.5]), np.array([True, False, True, False])
    r = ranks(scores, np.array([8, 3, 5, 1]), cand, tie_seed=seed)
    assert sorted(r[cand].tolist()) == [1, 2] and r.tolist()[1] == 3 and r.tolist()[3] == 4


def test_ranks_put_candidates_first_and_nan_last():
    scores, tids = np.array([0.2, 0.9, 0.2, 0.5]), np.array([8, 3, 5, 1])
    # candidates 8 and 5 (tied at 0.2) take ranks 1 and 2; then the others by score
    r = ranks(scores, tids, np.array([True, False, True, False]), tie_seed=11)
    assert sorted(r[[0, 2]].tolist()) == [1, 2] and r[1] == 3 and r[3] == 4
    np.testing.assert_array_equal(ranks(np.array([np.nan, 0.1]), np.array([1, 2]), tie_seed=11), [2, 1])


# ---------------------------------------------------------------- the stage on real files ----

N_FRAMES = 16
TRACKS = {7: range(N_FRAMES), 8: range(0, 11), 9: range(12, N_FRAMES)}


def object_arrays(g: dict, object_of: dict[int, int]) -> dict:
    """The graphs' object arrays for nodes = every tracked box, tracklets mapped to objects."""
    tid, valid, box = g[GR.NODE_TRACK_ID], g[GR.NODE_VALID] != 0, g[GR.NODE_BOX]
    mapped = np.vectorize(lambda t: object_of.get(int(t), int(t)))(tid).astype(np.int64)
    m = int((valid[:, 1:]).sum(1).max())
    otid = np.full((len(tid), m), EMPTY_TRACK_ID, np.int64)
    obox = np.zeros((len(tid), m, 4), np.float32)
    for f in range(len(tid)):
        slots = np.flatnonzero(valid[f, 1:]) + 1
        otid[f, :len(slots)], obox[f, :len(slots)] = tid[f, slots], box[f, slots]
    oid = np.where(otid >= 0, np.vectorize(lambda t: object_of.get(int(t), int(t)))(otid), otid).astype(np.int64)
    return {GR.NODE_OBJECT_ID: np.where(tid >= 0, mapped, tid), GR.OBJECT_ID: oid, GR.OBJECT_TRACK_ID: otid,
            GR.OBJECT_BOX: obox}


def write_clip(root, model_and_cfg, with_labels=True, object_of=None):
    m, cfg = model_and_cfg
    cid = "201706061647_000000"
    frames = DirArtifact(os.path.join(root, "frames"), "frames", cid)
    graphs = DirArtifact(os.path.join(root, "graphs"), "graphs", cid)
    labels = DirArtifact(os.path.join(root, "labels"), "labels", cid)
    train = DirArtifact(os.path.join(root, "train"), "train", "_all", fingerprint="fp-train-123")
    rng = np.random.default_rng(1)
    frames.write_array(FR.RGB_MODEL, rng.integers(0, 256, (N_FRAMES, SIZE, SIZE, 3), dtype=np.uint8))
    frames.write_array(FR.RGB_PERCEPTION, rng.integers(0, 256, (N_FRAMES, 90, 160, 3), dtype=np.uint8))
    frames.set_attrs(**{FR.ATTR_SOURCE_SIZE: list(SOURCE), FR.ATTR_MODEL_SIZE: [SIZE, SIZE],
                        FR.ATTR_PERCEPTION_SIZE: [160, 90]})
    frames.write_table(FR.INDEX_TABLE, pa.table({
        FR.COL_SAMPLED_IDX: np.arange(N_FRAMES, dtype=np.int32),
        FR.COL_SESSION_IDX: np.arange(N_FRAMES, dtype=np.int32),
        FR.COL_SOURCE_FRAME: 10 * np.arange(N_FRAMES, dtype=np.int64),
        FR.COL_TIMESTAMP_MS: 333 * np.arange(N_FRAMES, dtype=np.int64)}))
    g = clip_graphs(N_FRAMES, TRACKS)
    if object_of is not None:
        g.update(object_arrays(g, object_of))
    for name, arr in g.items():
        graphs.write_array(name, arr)
    graphs.set_attrs(**{GR.ATTR_MODEL_SIZE: [SIZE, SIZE], GR.ATTR_TOP_K: K})
    if with_labels:
        ends = np.arange(T - 1, N_FRAMES)
        test2 = np.isin(ends, [10, 15])
        slot15 = int(np.flatnonzero(g[GR.NODE_TRACK_ID][15] == 7)[0])
        gt15 = g[GR.NODE_BOX][15, slot15] * np.array([10, 5.625, 10, 5.625])
        risk = np.full((len(ends), 4), np.nan, np.float32)
        risk[ends == 15] = gt15
        risk[ends == 10] = (0, 0, 50, 50)
        labels.write_table(LB.WINDOWS_TABLE, pa.table({
            LB.COL_SESSION: ["201706061647"] * len(ends), LB.COL_CLIP_ID: [cid] * len(ends),
            LB.COL_WINDOW_END_IDX: ends.astype(np.int32), LB.COL_WINDOW_END_FRAME: (10 * ends).astype(np.int64),
            LB.COL_TIMESTAMP_MS: (333 * ends).astype(np.int64), LB.COL_INTENTION: (ends % 12).astype(np.int8),
            LB.COL_RESPONSE: test2.astype(np.int8), LB.COL_CAUSE: np.where(test2, "congestion", "none"),
            LB.COL_SPLIT: ["test1"] * len(ends), LB.COL_TEST2: test2,
            **{c: risk[:, j] for j, c in enumerate(LB.RISK_BOX)},
            LB.COL_RISK_TRACK_ID: np.full(len(ends), -1, np.int64)}))
    save_checkpoint(train.local_path(TR.CHECKPOINT_FILE), m, cfg, {"steps": 0})
    clip = Clip(cid, "201706061647", "fake", "test", "id")
    inputs = {"train": train, "frames": frames, "graphs": graphs, "labels": labels}
    return clip, inputs, g


def run_stage(tmp_path, model_and_cfg, with_labels=True, object_of=None, **params):
    clip, inputs, g = write_clip(str(tmp_path / "in"), model_and_cfg, with_labels, object_of)
    out = DirArtifact(str(tmp_path / "out"), "score", clip.clip_id, schema_version=score_stage.STAGE.schema_version)
    ctx = StageContext(stage="score", fingerprint="fp-score", params=score_stage.ScoreParams(**params), backend=None,
                       device="cpu", inputs=inputs, out=out, scratch=str(tmp_path / "scratch"), clip=clip,
                       show_progress=False)
    summary = score_stage.run(ctx)
    return summary, out, inputs, g


def test_score_stage_writes_risk_scores(tmp_path, model):
    summary, out, inputs, g = run_stage(tmp_path, model, chunk_size=3)
    assert summary["windows"] == N_FRAMES - T + 1 and summary["scored"] == 2
    risk = out.table(SC.RISK_SCORES_TABLE)
    assert risk.schema.metadata[SC.META_SCHEMA_VERSION] == SC.SCHEMA_VERSION.encode()
    assert risk.schema.metadata[SC.META_MODEL_FINGERPRINT] == b"fp-train-123"
    df = risk.to_pandas()
    # window 10 (frames 3..10): tracklets 7, 8; window 15 (frames 8..15): 7, 8, 9
    per_window = df.groupby([SC.COL_WINDOW_END_FRAME, SC.COL_METHOD])[SC.COL_TRACK_ID].apply(sorted)
    for method in SC.METHODS:
        assert per_window[(100, method)] == [7, 8] and per_window[(150, method)] == [7, 8, 9]
    cau = df[df[SC.COL_METHOD] == SC.METHOD_CAUSATION]
    np.testing.assert_allclose(cau[SC.COL_RISK_SCORE], cau[SC.COL_GO_REMOVED])
    np.testing.assert_allclose(df[SC.COL_DELTA], df[SC.COL_GO_REMOVED] - df[SC.COL_GO_BASELINE], atol=1e-6)
    # candidates = nodes at the label frame: window 150 ends at frame 15, where 8 is gone
    w150 = cau[cau[SC.COL_WINDOW_END_FRAME] == 150].set_index(SC.COL_TRACK_ID)
    assert w150[SC.COL_CANDIDATE].to_dict() == {7: True, 8: False, 9: True}
    assert np.isnan(w150.loc[8, SC.COL_GO_PLACEBO]) and np.isfinite(w150.loc[[7, 9], SC.COL_GO_PLACEBO]).all()
    np.testing.assert_allclose(w150[SC.COL_DISTANCE], np.array([7, 8, 9]) * np.sqrt(5), rtol=1e-6)
    for _, grp in df.groupby([SC.COL_WINDOW_END_FRAME, SC.COL_METHOD]):
        assert sorted(grp[SC.COL_RANK]) == list(range(1, len(grp) + 1))
        cand = grp[grp[SC.COL_CANDIDATE]]
        assert (grp[~grp[SC.COL_CANDIDATE]][SC.COL_RANK] > len(cand)).all()  # candidates rank first
        top = cand[cand[SC.COL_RANK] == 1][SC.COL_RISK_SCORE].fillna(-np.inf)
        assert len(top) == 1 and top.iloc[0] == cand[SC.COL_RISK_SCORE].fillna(-np.inf).max()   # ties: any of them
    by = df[df[SC.COL_WINDOW_END_FRAME] == 150].set_index([SC.COL_METHOD, SC.COL_TRACK_ID])[SC.COL_RISK_SCORE]
    assert by[(SC.METHOD_NEAREST, 7)] == pytest.approx(-7 * np.sqrt(5), rel=1e-6)
    box7 = w150.loc[7, list(SC.BOX)].to_numpy(float)
    assert by[(SC.METHOD_LARGEST_BOX, 7)] == pytest.approx((box7[2] - box7[0]) * (box7[3] - box7[1]), rel=1e-5)
    placebo_score = w150.loc[7, SC.COL_GO_REMOVED] - w150.loc[7, SC.COL_GO_PLACEBO]
    assert by[(SC.METHOD_CAUSATION_PLACEBO, 7)] == pytest.approx(placebo_score, abs=1e-6)
    # boxes in source px: last frame where the tracklet is a node (8 ends at frame 10)
    row = cau[(cau[SC.COL_WINDOW_END_FRAME] == 150) & (cau[SC.COL_TRACK_ID] == 8)].iloc[0]
    assert row[SC.COL_LAST_FRAME_IDX] == 10 and row[SC.COL_FRAMES_PRESENT] == 3
    slot = int(np.flatnonzero(g[GR.NODE_TRACK_ID][10] == 8)[0])
    np.testing.assert_allclose(row[list(SC.BOX)].to_numpy(float),
                               g[GR.NODE_BOX][10, slot] * np.array([10, 5.625, 10, 5.625]), rtol=1e-6)
    assert row[SC.COL_CLASS] == "car"  # class index 8 % 2 = 0
    # the GT of window 150 is tracklet 7's box there
    gt = cau[(cau[SC.COL_WINDOW_END_FRAME] == 150) & (cau[SC.COL_TRACK_ID] == 7)].iloc[0]
    assert gt[SC.COL_GT_IOU] == pytest.approx(1.0, abs=1e-5)
    # scores equal the sequential reference on the same window read from the files
    from stages.driver_model.windows import load_window
    ref = score_window_sequential(model[0], load_window(inputs["frames"], inputs["graphs"], 15, T))
    got = cau[cau[SC.COL_WINDOW_END_FRAME] == 150].sort_values(SC.COL_TRACK_ID)
    np.testing.assert_allclose(got[SC.COL_GO_REMOVED], ref.go_removed, atol=1e-5)
    preds = out.table(SC.PREDICTIONS_TABLE).to_pandas()
    assert len(preds) == N_FRAMES - T + 1
    np.testing.assert_allclose(preds[SC.COL_P_GO] + preds[SC.COL_P_STOP], 1.0, atol=1e-6)
    assert preds[preds[SC.COL_WINDOW_END_IDX] == 15][SC.COL_P_GO].iloc[0] == pytest.approx(ref.go_baseline, abs=1e-5)
    assert out.json(SC.SCORE_INFO)["variant"] == "droid"


def test_every_intervention_path_writes_the_same_risk_scores_and_says_which_ran(tmp_path, model):
    tables, used = {}, {}
    for path in ("auto", "incremental", "batched", "loop"):
        summary, out, _, _ = run_stage(tmp_path / path, model, chunk_size=3, intervention_path=path)
        used[path] = (summary["intervention_path"], out.json(SC.SCORE_INFO)["intervention_path"])
        tables[path] = out.table(SC.RISK_SCORES_TABLE).to_pandas().sort_values(
            [SC.COL_WINDOW_END_FRAME, SC.COL_METHOD, SC.COL_TRACK_ID]).reset_index(drop=True)
    # a tiny I3D model on CPU: auto takes the batched path (see test_auto_intervention_path_...)
    assert used == {"auto": ("batched",) * 2, "incremental": ("incremental",) * 2,
                    "batched": ("batched",) * 2, "loop": ("loop",) * 2}
    ref = tables["batched"]
    for path in ("incremental", "loop"):
        for col in (SC.COL_GO_BASELINE, SC.COL_GO_REMOVED, SC.COL_GO_PLACEBO):
            np.testing.assert_allclose(tables[path][col], ref[col], rtol=0, atol=1e-5, err_msg=f"{path} {col}")
    with pytest.raises(ValueError, match="intervention_path"):
        score_stage.ScoreParams(intervention_path="fastest")


def test_auto_intervention_path_follows_the_backbone_and_device():
    from stages.scoring.droid import intervention_scorer

    def chosen(cfg, device="cpu", chunk=8):
        return intervention_scorer(build_model(cfg).eval(), "auto", device, chunk)[:2]

    assert chosen(ModelConfig.paper(width=0.5, input_size=64, frames=8)) == ("incremental", 1)
    assert chosen(ModelConfig.tiny(input_size=64, frames=8)) == ("batched", 8)
    assert chosen(ModelConfig.mobile(input_size=64, frames=3)) == ("incremental", 8)
    assert chosen(ModelConfig.mobile(input_size=64, frames=3, variant="object_attention")) == ("batched", 1)
    assert chosen(ModelConfig.paper(width=0.5, input_size=64, frames=8), device="cuda") == ("batched", 8)
    # an explicit path is kept, with the stage's chunk (the loop is one row per forward)
    tiny = build_model(ModelConfig.tiny(input_size=64, frames=8)).eval()
    assert intervention_scorer(tiny, "incremental", "cpu", 4)[:2] == ("incremental", 4)
    assert intervention_scorer(tiny, "loop", "cpu", 4)[:2] == ("loop", 1)
    with pytest.raises(ValueError, match="needs an I3D backbone, or a per-frame one under a graph variant"):
        intervention_scorer(build_model(ModelConfig.mobile(input_size=64, frames=3, variant="object_attention")).eval(),
                            "incremental", "cpu", 4)


def test_a_per_frame_model_scores_every_window_the_same_on_every_path(tmp_path):
    """`mobile`'s incremental path computes each distinct frame of the clip once (predictions
    and interventions share it, stages/driver_model/frame_features.py); on every window of a
    real clip it writes the batched path's predictions and risk scores."""
    torch.manual_seed(4)
    cfg = ModelConfig.mobile(frames=T, input_size=SIZE, top_k=K)
    net = build_model(cfg).eval()
    for mod in net.backbone.modules():   # BatchNorm statistics away from init, so a hole moves the features
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 1.5)
    mobile = (net, cfg)
    tables, preds = {}, {}
    for path in ("auto", "batched", "loop"):
        summary, out, _, _ = run_stage(tmp_path / path, mobile, chunk_size=3, intervention_path=path, windows="all")
        assert summary["scored"] == N_FRAMES - T + 1
        assert summary["intervention_path"] == ("incremental" if path == "auto" else path)
        order = [SC.COL_WINDOW_END_FRAME, SC.COL_METHOD, SC.COL_TRACK_ID]
        tables[path] = out.table(SC.RISK_SCORES_TABLE).to_pandas().sort_values(order).reset_index(drop=True)
        preds[path] = out.table(SC.PREDICTIONS_TABLE).to_pandas().sort_values(SC.COL_WINDOW_END_IDX)
    for path in ("auto", "loop"):
        for col in (SC.COL_GO_BASELINE, SC.COL_GO_REMOVED, SC.COL_GO_PLACEBO):
            np.testing.assert_allclose(tables[path][col], tables["batched"][col], rtol=0, atol=1e-5,
                                       err_msg=f"{path} {col}")
        # a risk score is at most a difference of two probabilities (causation - placebo)
        np.testing.assert_allclose(tables[path][SC.COL_RISK_SCORE], tables["batched"][SC.COL_RISK_SCORE],
                                   rtol=0, atol=2e-5, err_msg=f"{path} risk score")
        np.testing.assert_allclose(preds[path][SC.COL_P_GO], preds["batched"][SC.COL_P_GO], rtol=0, atol=1e-5)
    removed = tables["batched"][SC.COL_GO_REMOVED] - tables["batched"][SC.COL_GO_BASELINE]
    assert removed.abs().max() > 1e-3      # the removals move P(go), so the equality has power


def test_risk_scores_read_back_in_duckdb_and_polars(tmp_path, model):
    _, out, _, _ = run_stage(tmp_path, model, chunk_size=8)
    path = os.path.join(out.path, f"{SC.RISK_SCORES_TABLE}.parquet")
    con = duckdb.connect()
    described = con.execute(f"DESCRIBE SELECT * FROM read_parquet('{path}')").fetchall()
    assert [r[0] for r in described] == list(SC.RISK_SCORES_COLUMNS)
    types = {r[0]: r[1] for r in described}
    assert types[SC.COL_TRACK_ID] == "BIGINT" and types[SC.COL_GO_REMOVED] == "FLOAT"
    assert types["x1"] == "FLOAT" and types[SC.COL_RANK] == "INTEGER" and types[SC.COL_METHOD] == "VARCHAR"
    n_top = con.execute(f"SELECT count(*) FROM read_parquet('{path}') WHERE rank = 1 AND method = 'causation'"
                        ).fetchone()[0]
    assert n_top == 2
    import polars as pl
    assert pl.read_parquet(path).columns == list(SC.RISK_SCORES_COLUMNS)
    assert pq.read_schema(path).metadata[SC.META_MODEL_FINGERPRINT] == b"fp-train-123"


def test_unlabelled_clip_scores_every_window(tmp_path, model):
    summary, out, _, _ = run_stage(tmp_path, model, with_labels=False, chunk_size=16)
    assert summary["scored"] == N_FRAMES - T + 1
    df = out.table(SC.RISK_SCORES_TABLE).to_pandas()
    assert set(df[SC.COL_WINDOW_END_IDX]) == set(range(T - 1, N_FRAMES))
    assert set(df[SC.COL_SPLIT]) == {""} and out.json(SC.SCORE_INFO)["windows_mode"] == "all"


def test_predicted_stop_mode_scores_only_stop_windows(tmp_path, model):
    summary, out, _, _ = run_stage(tmp_path, model, windows="predicted_stop", chunk_size=8)
    preds = out.table(SC.PREDICTIONS_TABLE).to_pandas()
    risk = out.table(SC.RISK_SCORES_TABLE).to_pandas()
    stop_windows = set(preds[preds[SC.COL_P_GO] < 0.5][SC.COL_WINDOW_END_IDX])
    assert set(risk[SC.COL_WINDOW_END_IDX]) == stop_windows
    assert summary["scored"] == len(stop_windows)
    assert risk[SC.COL_PREDICTED_STOP].all()


def test_frame_stride_adds_evenly_spaced_windows(tmp_path, model):
    summary, out, _, _ = run_stage(tmp_path, model, frame_stride=4, chunk_size=8)
    risk = out.table(SC.RISK_SCORES_TABLE).to_pandas()
    # test2 windows end at 10 and 15; every 4th window end: 8, 12
    assert sorted(set(risk[SC.COL_WINDOW_END_IDX])) == [8, 10, 12, 15] and summary["scored"] == 4
    assert out.json(SC.SCORE_INFO)["frame_stride"] == 4


def test_bad_params_are_rejected():
    with pytest.raises(ValueError, match="windows must be one of"):
        score_stage.ScoreParams(windows="everything")
    with pytest.raises(ValueError, match="chunk_size"):
        score_stage.ScoreParams(chunk_size=0)


def assert_last_frame_read_out(risk, method: str, m, inputs, g, end: int = 15):
    """Window `end`'s rows of `method`: a candidate's score is the model's read-out of its node at the
    last frame (one forward of the window here), any other tracklet's 0."""
    mine = risk[(risk[SC.COL_METHOD] == method) & (risk[SC.COL_WINDOW_END_IDX] == end)]
    with torch.inference_mode():
        readout = m(load_window(inputs["frames"], inputs["graphs"], end, T)).readout[0, -1].numpy()
    for tid, score, cand in zip(mine[SC.COL_TRACK_ID], mine[SC.COL_RISK_SCORE], mine[SC.COL_CANDIDATE]):
        slot = np.flatnonzero(g[GR.NODE_TRACK_ID][end] == tid)
        want = float(readout[slot[0]]) if cand else 0.0
        assert score == pytest.approx(want, abs=1e-6)
    return mine


@pytest.mark.parametrize("variant", ["pixel_attention", "object_attention"])
def test_attention_variants_write_their_read_out_as_a_method(tmp_path, variant):
    """The variant's attention at the last frame is its risk score; the core methods are still there."""
    torch.manual_seed(3)
    cfg = ModelConfig.tiny(frames=T, input_size=SIZE, top_k=K, variant=variant)
    m = build_model(cfg).eval()
    _, out, inputs, g = run_stage(tmp_path, (m, cfg), chunk_size=8)
    risk = out.table(SC.RISK_SCORES_TABLE).to_pandas()
    assert set(risk[SC.COL_METHOD]) == set(SC.METHODS) | {variant}
    mine = assert_last_frame_read_out(risk, variant, m, inputs, g)
    cand = mine[mine[SC.COL_CANDIDATE]]
    assert (cand[SC.COL_RISK_SCORE] > 0).all()
    if variant == "object_attention":   # weights over the last frame's Thing nodes sum to 1
        assert cand[SC.COL_RISK_SCORE].sum() == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("path", ["auto", "batched"])
def test_the_single_shot_head_writes_its_read_out_as_a_method(tmp_path, path):
    """A model with the single-shot risk head: its last-frame read-out of each candidate is the
    `single_shot` score, on the per-frame path (auto) as on the batched one."""
    torch.manual_seed(6)
    cfg = ModelConfig.mobile(frames=T, input_size=SIZE, top_k=K, single_shot=True)
    m = build_model(cfg).eval()
    summary, out, inputs, g = run_stage(tmp_path, (m, cfg), chunk_size=4, intervention_path=path)
    assert summary["intervention_path"] == ("incremental" if path == "auto" else path)
    risk = out.table(SC.RISK_SCORES_TABLE).to_pandas()
    assert set(risk[SC.COL_METHOD]) == set(SC.METHODS) | {SC.METHOD_SINGLE_SHOT}
    mine = assert_last_frame_read_out(risk, SC.METHOD_SINGLE_SHOT, m, inputs, g)
    assert (mine[mine[SC.COL_CANDIDATE]][SC.COL_RISK_SCORE] != 0).all()


def test_driver_attention_reads_the_users_maps(tmp_path, model):
    """Maps written here: 2.0 on a block that holds tracklet 7's label-frame box, 0 elsewhere, so its
    mean is 2.0 and it is driver attention's pick; a clip without a map is a clear error."""
    _, _, _, g = run_stage(tmp_path / "probe", model)   # the graphs the stage will see
    slot = int(np.flatnonzero(g[GR.NODE_TRACK_ID][15] == 7)[0])
    box = g[GR.NODE_BOX][15, slot] * np.array([10, 5.625, 10, 5.625]) * 0.1   # source px -> map px (64 x 36)
    maps = np.zeros((N_FRAMES, 36, 64), np.float32)
    x1, y1, x2, y2 = int(np.floor(box[0])), int(np.floor(box[1])), int(np.ceil(box[2])), int(np.ceil(box[3]))
    maps[15, y1:y2, x1:x2] = 2.0
    sal = tmp_path / "saliency"
    sal.mkdir()
    np.save(sal / "201706061647_000000.npy", maps)
    _, out, _, _ = run_stage(tmp_path / "run", model, saliency_dir=str(sal), chunk_size=8)
    risk = out.table(SC.RISK_SCORES_TABLE).to_pandas()
    mine = risk[(risk[SC.COL_METHOD] == SC.METHOD_DRIVER_ATTENTION) & (risk[SC.COL_WINDOW_END_IDX] == 15)]
    top = mine[mine[SC.COL_RANK] == 1].iloc[0]
    assert top[SC.COL_TRACK_ID] == 7 and top[SC.COL_RISK_SCORE] == pytest.approx(2.0)
    assert (mine[mine[SC.COL_TRACK_ID] != 7][SC.COL_RISK_SCORE] < 2.0).all()
    from stages.scoring.saliency import SaliencyError
    (sal / "201706061647_000000.npy").unlink()
    with pytest.raises(SaliencyError, match="201706061647_000000"):
        run_stage(tmp_path / "missing", model, saliency_dir=str(sal))
    np.save(sal / "201706061647_000000.npy", maps[:5])
    with pytest.raises(SaliencyError, match="one map per sampled frame"):
        run_stage(tmp_path / "short", model, saliency_dir=str(sal))


def test_fragments_count_the_tracklets_of_each_object_inside_the_window():
    # frames 0..5, M = 2 slots; object 7 = tracklets 1 (frames 0-1) and 4 (frames 4-5), object 9 = tracklet 2
    oid = np.array([[7, -1], [7, 9], [9, -1], [-1, -1], [7, 9], [7, -1]])
    tid = np.array([[1, -1], [1, 2], [2, -1], [-1, -1], [4, 2], [4, -1]])
    arrs = {GR.OBJECT_ID: oid, GR.OBJECT_TRACK_ID: tid}
    assert score_stage.fragments_in_window(arrs, 5, 6, np.array([7, 9])).tolist() == [2, 1]
    assert score_stage.fragments_in_window(arrs, 5, 3, np.array([7, 9])).tolist() == [1, 1]  # frames 3-5: tracklet 4 only
    assert score_stage.fragments_in_window({}, 5, 6, np.array([7, 9])).tolist() == [1, 1]  # no object arrays


def test_a_stitched_object_is_scored_once_with_its_nodes_class_distance_and_fragments(tmp_path, model):
    # tracklets 8 (frames 0-10) and 9 (frames 12-15) are one object, 100
    _, out, _, g = run_stage(tmp_path, model, chunk_size=3, object_of={8: 100, 9: 100})
    df = out.table(SC.RISK_SCORES_TABLE).to_pandas()
    w150 = df[(df[SC.COL_WINDOW_END_FRAME] == 150) & (df[SC.COL_METHOD] == SC.METHOD_NEAREST)]
    w150 = w150.set_index(SC.COL_TRACK_ID)
    assert sorted(w150.index) == [7, 100]
    assert w150.loc[100, SC.COL_FRAGMENTS] == 2 and w150.loc[7, SC.COL_FRAGMENTS] == 1
    # its box, class and distance come from its last node there: tracklet 9 at frame 15
    assert w150.loc[100, SC.COL_LAST_FRAME_IDX] == 15 and w150.loc[100, SC.COL_CLASS] == THING_CLASSES[9 % 2]
    assert w150.loc[100, SC.COL_DISTANCE] == pytest.approx(9 * np.sqrt(5), rel=1e-6)
    assert w150.loc[100, SC.COL_RISK_SCORE] == pytest.approx(-9 * np.sqrt(5), rel=1e-6)
    assert w150.loc[100, SC.COL_FRAMES_PRESENT] == 3 + 4  # frames 8-10 as tracklet 8, 12-15 as tracklet 9
