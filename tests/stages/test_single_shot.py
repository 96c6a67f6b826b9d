"""The single-shot risk head (stages/driver_model/single_shot.py) and its distillation
(stages/training/distill.py): the head changes nothing else in the model, its training signal
is the scoring code's go_removed, a distilled head ranks like its teacher for more than one
seed, a saved model without the head can start one, and the rank agreement metric."""
import numpy as np
import pandas as pd
import pytest
import torch

from schemas import scores as SC
from schemas import train as TR
from stages.driver_model.config import ModelConfig, ModelConfigError
from stages.driver_model.frame_features import FrameFeatureCache
from stages.driver_model.intervention import intervention_batch, remove_tracklet
from stages.driver_model.model import build_model
from stages.metrics.rank_agreement import rank_agreement
from stages.scoring.droid import intervention_scorer
from stages.training.distill import DistillSettings, distil_single_shot, distillation_windows, window_teacher

from tests.driver_model.test_incremental import SIZE, _window

FRAMES = 6


def _mobile(seed: int, single_shot: bool = True):
    torch.manual_seed(seed)
    model = build_model(ModelConfig.mobile(input_size=SIZE, frames=FRAMES, single_shot=single_shot)).eval()
    gen = torch.Generator().manual_seed(seed)   # its own stream: the model's init is what is compared
    for mod in model.backbone.modules():   # BatchNorm statistics away from init, so a hole moves the features
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.2, 0.2, generator=gen)
            mod.running_var.uniform_(0.5, 1.5, generator=gen)
    return model


def test_the_head_needs_a_graph_variant():
    with pytest.raises(ModelConfigError, match="single_shot"):
        ModelConfig.tiny(variant="i3d_lstm", single_shot=True)
    assert ModelConfig.tiny(single_shot=True).readout_method == SC.METHOD_SINGLE_SHOT


def test_the_head_leaves_every_other_output_as_without_it():
    """Same seed, with and without the head: the same weights and outputs; the head's read-out
    is 0 on the ego and on slots without an object, and the per-frame path gives the full forward's."""
    plain, with_head = _mobile(0, single_shot=False), _mobile(0)
    plain_state = plain.state_dict()
    head_state = with_head.state_dict()
    assert set(head_state) - set(plain_state) and all(k.startswith("risk_head.") for k in
                                                      set(head_state) - set(plain_state))
    for k, v in plain_state.items():
        assert torch.equal(v, head_state[k]), k
    window = _window(with_head.config, np.random.default_rng(2))
    batch, _ = intervention_batch(window)
    with torch.inference_mode():
        a, b = plain(batch), with_head(batch)
        cached = FrameFeatureCache(with_head).outputs(batch)
    assert a.readout is None
    torch.testing.assert_close(b.response_logits, a.response_logits, rtol=0, atol=0)
    assert b.readout.shape == (batch.batch_size, 1, with_head.config.num_nodes)
    objects = batch.node_valid[:, -1] & (batch.node_object[:, -1] >= 0)
    objects[:, 0] = False
    assert (b.readout[:, 0][~objects] == 0).all()
    assert (b.readout[:, 0][objects] != 0).all()
    torch.testing.assert_close(cached.readout, b.readout, rtol=1e-5, atol=1e-6)


def test_the_training_signal_is_the_scoring_codes_go_removed():
    """For every object at the last frame: the teacher is P(go) with that object removed
    (one forward of the window without it) minus P(go) of the window, on every scoring path."""
    model = _mobile(1)
    window = _window(model.config, np.random.default_rng(5))
    with torch.inference_mode():
        go0 = float(model(window).go_score[0])
    objects = window.node_object[0, -1].numpy()
    valid = window.node_valid[0, -1].numpy()
    want = {}
    for n in range(1, len(objects)):
        if valid[n] and objects[n] >= 0:
            with torch.inference_mode():
                removed = remove_tracklet(window, torch.tensor([int(objects[n])]))
                want[n] = float(model(removed).go_score[0]) - go0
    assert len(want) >= 2 and max(abs(v) for v in want.values()) > 1e-4   # the comparison has power
    for path in ("auto", "batched", "loop"):
        delta, cand = window_teacher(model, intervention_scorer(model, path, "cpu", 3), window, "cpu")
        assert sorted(np.flatnonzero(cand)) == sorted(want)
        for n, v in want.items():
            assert delta[n] == pytest.approx(v, abs=1e-5), (path, n)
        assert (delta[~cand] == 0).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_a_distilled_head_ranks_like_its_teacher(seed):
    """Fitted on the model's own causal inference, the head picks the teacher's object on most
    windows with two or more candidates, far above the untrained head (two model and fit seeds)."""
    model = _mobile(10 + seed)
    rng = np.random.default_rng(100 + seed)
    windows = [_window(model.config, rng) for _ in range(16)]
    before = distil_single_shot(model, windows, DistillSettings(iters=0, seed=seed), device="cpu")
    after = distil_single_shot(model, windows, DistillSettings(iters=200, lr=3e-3, batch_size=8, seed=seed),
                               device="cpu")
    assert after.windows == before.windows == 16
    assert after.top1_agreement >= 0.8
    assert after.top1_agreement > before.top1_agreement + 0.2
    assert not model.training
    log = pd.DataFrame(after.log_rows)
    assert len(log) == 200 and (log[TR.COL_STAGE] == 3).all()
    assert log[TR.COL_LOSS].iloc[-40:].mean() < log[TR.COL_LOSS].iloc[:40].mean()


def test_distillation_windows_are_stop_windows_evenly_spaced():
    class Ref:
        def __init__(self, response):
            self.response = response

    refs = [Ref(r) for r in [0, 1, 1, 0, 1, 1, 1, 0, 1, -1, 1]]   # Stop at 1, 2, 4, 5, 6, 8, 10
    assert distillation_windows(refs, 10) == [1, 2, 4, 5, 6, 8, 10]
    assert distillation_windows(refs, 3) == [1, 5, 10]


def test_a_saved_model_without_the_head_can_start_one(tmp_path):
    from stages.driver_model.checkpoint import save_checkpoint
    from stages.train import _load_initial_weights

    saved = _mobile(3, single_shot=False)
    path = save_checkpoint(tmp_path / "model.safetensors", saved, saved.config)
    fresh = _mobile(4)
    _load_initial_weights(fresh, fresh.config, str(path))
    for k, v in saved.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k
    other = build_model(ModelConfig.mobile(input_size=SIZE, frames=FRAMES, single_shot=True, d_model=64))
    with pytest.raises(ValueError, match="d_model"):
        _load_initial_weights(other, other.config, str(path))


def _risk_rows(window, scores_a, scores_b, ranks_a, ranks_b):
    rows = []
    for method, scores, ranks in ((SC.METHOD_SINGLE_SHOT, scores_a, ranks_a), (SC.METHOD_CAUSATION, scores_b, ranks_b)):
        for k, (s, r) in enumerate(zip(scores, ranks)):
            rows.append({SC.COL_CLIP_ID: "c", SC.COL_WINDOW_END_FRAME: window, SC.COL_METHOD: method,
                         SC.COL_TRACK_ID: k, SC.COL_RISK_SCORE: s, SC.COL_RANK: r, SC.COL_CANDIDATE: True})
    return rows


def test_rank_agreement_counts_shared_picks_and_kendall_tau():
    rows = (_risk_rows(0, [3, 2, 1], [0.9, 0.5, 0.1], [1, 2, 3], [1, 2, 3])      # same order: tau 1, same pick
            + _risk_rows(1, [1, 2, 3], [0.9, 0.5, 0.1], [3, 2, 1], [1, 2, 3])    # reversed: tau -1, other pick
            + _risk_rows(2, [5], [0.2], [1], [1]))                               # one candidate: not counted
    got = rank_agreement(pd.DataFrame(rows), SC.METHOD_SINGLE_SHOT)
    assert got.windows == 2 and got.tau_windows == 2
    assert got.top1 == pytest.approx(0.5)
    assert got.kendall_tau == pytest.approx(0.0)
    assert got.top1_lo <= got.top1 <= got.top1_hi
