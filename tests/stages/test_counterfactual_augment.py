"""Counterfactual-supervised removals (`train.params.augment: counterfactual`, SynthHDD truth):
the truth the labels stage writes is matched to the window's objects, and a removal's label is
Go exactly when the ground truth says the ego would not have stopped without that object."""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from pipeline.stage import Clip, StageContext
from schemas import labels as LB
from schemas import train as TR
from stages import train as train_stage
from stages.driver_model.windows import WindowDataset, collate, counterfactual_truth, window_refs
from stages.training.augment import apply_category_interventions, choose_counterfactual_interventions, decoy_holes
from stages.training.fixtures import TRUTH_OBJECT_BASE, DirArtifact, fabricate_clip
from tests.stages.test_train import _run_script

CID = "201706061640_000000"
SIZE, TOP_K = 112, 4
CAUSAL, NOT_CAUSAL, NO_TRUTH = TRUTH_OBJECT_BASE + 1, (TRUTH_OBJECT_BASE + 2, TRUTH_OBJECT_BASE + 3), \
    TRUTH_OBJECT_BASE + TOP_K   # fabricate_clip(truth=True): slot 1 causal, 2-3 not, the last slot unknown


@pytest.fixture
def clip(tmp_path):
    frames, graphs, labels = fabricate_clip(str(tmp_path), CID, n_frames=30, size=SIZE, top_k=TOP_K, truth=True)
    truth = counterfactual_truth(labels, frames, graphs)
    refs = window_refs(labels)
    return WindowDataset({CID: (frames, graphs)}, refs, truth={CID: truth}), refs, truth


def _causal_of(batch, b):
    """object id -> its object_causal values over the window (a set)."""
    ids, causal = batch.object_id[b].numpy(), batch.object_causal[b].numpy()
    return {int(k): set(causal[ids == k].tolist()) for k in np.unique(ids[ids >= 0])}


def test_windows_mark_objects_causal_from_the_labels_truth(clip):
    dataset, refs, truth = clip
    stop = [i for i, r in enumerate(refs) if r.response == LB.RESPONSE_STOP]
    go = [i for i, r in enumerate(refs) if r.response == LB.RESPONSE_GO]
    assert sorted(truth) == [refs[i].end_idx for i in stop]
    # the source boxes (TRUTH_SOURCE_SCALE x) come back in model px: the node boxes of the last frame
    end = refs[stop[0]].end_idx
    node_box = np.asarray(dataset.clips[CID][1].array("node_box"))[end, 1:TOP_K]
    np.testing.assert_allclose(truth[end].boxes, node_box, atol=1e-4)
    batch = collate([dataset[i] for i in stop[:3] + go[:2]])
    for b in range(3):
        got = _causal_of(batch, b)
        assert got[CAUSAL] == {1} and all(got[k] == {0} for k in NOT_CAUSAL)
        assert got[NO_TRUTH] == {-1}   # absent at the last frame: no truth matched
    for b in (3, 4):                   # Go windows carry no truth
        assert set(batch.object_causal[b].unique().tolist()) == {-1}


def test_a_removal_is_labelled_go_exactly_when_the_object_was_causal(clip):
    dataset, refs, _ = clip
    batch = collate([dataset[i] for i in range(len(refs))])
    is_stop = batch.response == LB.RESPONSE_STOP
    picks = {CAUSAL: 0, **{k: 0 for k in NOT_CAUSAL}}
    for seed in range(40):
        removals, response, decoy_of = choose_counterfactual_interventions(batch, np.random.default_rng(seed), prob=1.0)
        assert not any(decoy_of)   # decoys only when asked for
        for b in range(batch.batch_size):
            if not is_stop[b]:
                assert removals[b] == [] and response[b] == batch.response[b]
                continue
            (k,) = removals[b]
            picks[k] += 1
            assert int(response[b]) == (LB.RESPONSE_GO if k == CAUSAL else LB.RESPONSE_STOP)
    n = sum(picks.values())
    # causal and not causal 50 / 50, then uniform within: 1/2, 1/4, 1/4 of the removals
    assert abs(picks[CAUSAL] / n - 0.5) < 0.1 and all(abs(picks[k] / n - 0.25) < 0.1 for k in NOT_CAUSAL), picks
    assert NO_TRUTH not in picks
    # the removal cuts the object's pixels (mask 0 in its boxes) and its node; the label follows
    removals, response, _ = choose_counterfactual_interventions(batch, np.random.default_rng(0), prob=1.0)
    out = apply_category_interventions(batch, removals, response)
    b = int(np.flatnonzero(is_stop.numpy())[0])
    (k,) = removals[b]
    assert not (out.node_object[b] == k).any() and (batch.node_object[b] == k).any()
    t, m = [int(v) for v in (batch.object_id[b] == k).nonzero()[0]]
    x1, y1, x2, y2 = [int(round(float(v))) for v in batch.object_box[b, t, m]]
    assert float(out.mask[b, t, y1 + 2:y2 - 2, x1 + 2:x2 - 2].max()) == 0.0
    assert torch.equal(out.response, response)
    # prob 0: nothing
    removals, response, _ = choose_counterfactual_interventions(batch, np.random.default_rng(0), prob=0.0)
    assert not any(removals) and torch.equal(response, batch.response)


def _area(boxes):
    """Mean area (model px) of the finite (T, 4) boxes."""
    ok = np.isfinite(boxes).all(-1)
    return float(((boxes[ok, 2] - boxes[ok, 0]) * (boxes[ok, 3] - boxes[ok, 1])).mean())


def test_decoys_give_go_and_stop_rows_holes_of_the_same_objects(clip):
    dataset, refs, _ = clip
    batch = collate([dataset[i] for i in range(len(refs))])
    is_stop = batch.response.numpy() == LB.RESPONSE_STOP
    ids = batch.object_id.numpy()
    tracked = np.concatenate([batch.node_box.numpy(), batch.object_box.numpy()], axis=2)
    tracked_ok = np.concatenate([(batch.node_valid & (batch.node_object >= 0)).numpy(), ids >= 0], axis=2)
    branches = {LB.RESPONSE_GO: 0, LB.RESPONSE_STOP: 0}
    for seed in range(30):
        rng = np.random.default_rng(seed)
        removals, response, decoy_of = choose_counterfactual_interventions(batch, rng, prob=1.0, decoys=True)
        holes, made = decoy_holes(batch, decoy_of, rng)
        assert made == sum(len(d) for d in decoy_of) == int(is_stop.sum())   # every decoy found a place here
        for b in range(batch.batch_size):
            if not is_stop[b]:
                assert removals[b] == decoy_of[b] == [] and response[b] == batch.response[b]
                continue
            (removed,), (decoy,) = removals[b], decoy_of[b]
            # one branch removes the causal object and decoys a non-causal one, the other the reverse
            assert {removed, decoy} & {CAUSAL} and len({removed, decoy} & set(NOT_CAUSAL)) == 1
            assert int(response[b]) == (LB.RESPONSE_GO if removed == CAUSAL else LB.RESPONSE_STOP)
            branches[int(response[b])] += 1
            # the decoy has its object's size and lies over no tracked box in any frame
            own = batch.object_box[b].numpy()[ids[b] == decoy]
            assert abs(_area(holes[b, :, 0].numpy()) - _area(own)) < 1.0
            for t in range(holes.shape[1]):
                box = holes[b, t, 0].numpy()
                if not np.isfinite(box).all():
                    continue
                other = tracked[b, t][tracked_ok[b, t]]
                overlap_w = np.minimum(box[2], other[:, 2]) - np.maximum(box[0], other[:, 0])
                overlap_h = np.minimum(box[3], other[:, 3]) - np.maximum(box[1], other[:, 1])
                assert not ((overlap_w > 0) & (overlap_h > 0)).any(), (seed, b, t)
    n = sum(branches.values())
    assert abs(branches[LB.RESPONSE_GO] / n - 0.5) < 0.1, branches


def test_counterfactual_decoys_are_cut_in_training_and_need_their_mode(tmp_path):
    _, out = _run_script(tmp_path, "cfd", tmp_path / "scratch_cfd",
                         {"augment": "counterfactual", "counterfactual_prob": 1.0, "counterfactual_decoys": True,
                          "stage1_iters": 0, "stage2_iters": 3, "_truth": True})
    log = pq.read_table(out / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    stage2 = log[log[TR.COL_STAGE] == 2]
    # every fabricated Stop window has a causal and a non-causal object: a batch with one cuts a decoy
    assert stage2[TR.COL_DECOY_HOLES].sum() > 0, stage2[TR.COL_DECOY_HOLES].tolist()
    assert (stage2.loc[stage2[TR.COL_DECOY_HOLES] > 0, TR.COL_PLACEBO_HOLES] > 0).all()
    with pytest.raises(ValueError, match="counterfactual_decoys: true needs augment: counterfactual"):
        train_stage._check_params(train_stage.TrainParams(augment="placebo", counterfactual_decoys=True))


def test_counterfactual_augmentation_trains_and_touches_every_stop_window(tmp_path):
    summary, out = _run_script(tmp_path, "cf", tmp_path / "scratch_cf",
                               {"augment": "counterfactual", "counterfactual_prob": 1.0, "stage1_iters": 0,
                                "stage2_iters": 4, "_truth": True})
    log = pq.read_table(out / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    stage2 = log[log[TR.COL_STAGE] == 2]
    # Go rows: Algorithm 1 (more than one object each); Stop rows: one truth-labelled removal each
    assert len(stage2) == 4 and (stage2[TR.COL_AUGMENTED] == stage2[TR.COL_BATCH_SIZE]).all(), stage2
    assert summary["steps"]["stage2"] == 4


def test_counterfactual_augmentation_without_truth_is_a_clear_error(tmp_path):
    frames, graphs, labels = fabricate_clip(str(tmp_path / "art"), CID, n_frames=24, size=SIZE, top_k=TOP_K)
    ctx = StageContext(stage="train", fingerprint="fp", backend=None, device="cpu",
                       params=train_stage.TrainParams(augment="counterfactual", model_overrides={"top_k": TOP_K},
                                                      stage1_iters=0, stage2_iters=1, batch_size=2, num_workers=0),
                       inputs={"frames": {CID: frames}, "graphs": {CID: graphs}, "labels": {CID: labels}},
                       out=DirArtifact(str(tmp_path / "out" / "train" / "x")), scratch=str(tmp_path / "scratch"),
                       clips=(Clip(CID, CID[:12], "fake", "train", "id"),), show_progress=False)
    with pytest.raises(ValueError, match="counterfactual needs SynthHDD counterfactual truth.*Stop windows"):
        train_stage.run(ctx)
