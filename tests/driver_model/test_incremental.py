"""The incremental intervention path (stages/driver_model/incremental.py) equals a full
recomputation: per removal, the backbone features, and per window, every score the batched
path gives (P(go) within the project's 1e-5 tolerance).  Randomised over windows, boxes,
border modes, configs and the widening threshold, with the hard cases named in the issue
of exact incremental scoring: boxes at the frame border, tracklets present in only a few
frames, overlapping boxes, one tracklet covering most of the frame."""
import zlib

import numpy as np
import pytest
import torch

from schemas.graphs import EGO_TRACK_ID, EMPTY_TRACK_ID
from stages.driver_model.batch import WindowBatch
from stages.driver_model.config import ModelConfig
from stages.driver_model.incremental import CleanTrace
from stages.driver_model.intervention import intervention_batch
from stages.driver_model.model import build_model
from stages.scoring.droid import (
    score_window_batched,
    score_window_incremental,
    supports_incremental,
)

SIZE = 64
CONFIGS = {
    # tiny's layout (width 0.25, temporal stride 2) and paper's (temporal stride 1), both small
    "tiny": dict(input_size=SIZE, frames=8),
    "paper": dict(width=0.125, input_size=SIZE, frames=8, d_model=32, intention_dim=32, lstm_hidden=32,
                  trn_hidden=32),
}


def _model(name: str, border: str, seed: int):
    torch.manual_seed(seed)
    model = build_model(ModelConfig.named(name, border=border, **CONFIGS[name])).eval()
    # BatchNorm running stats away from init, so its shift and scale are exercised
    for mod in model.backbone.modules():
        if isinstance(mod, torch.nn.BatchNorm3d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 1.5)
    return model


def _window(cfg: ModelConfig, rng: np.random.Generator) -> WindowBatch:
    """Random frames and 5 tracklets, each of a hard kind: moving, at the frame border, present
    in only a few frames, overlapping another, covering most of the frame."""
    t, n = cfg.frames, cfg.top_k + 1
    box = np.zeros((1, t, n, 4), np.float32)
    box[:, :, 0] = [0, 0, SIZE, SIZE]
    tid = np.full((1, t, n), EMPTY_TRACK_ID, np.int64)
    tid[:, :, 0] = EGO_TRACK_ID
    valid = np.zeros((1, t, n), bool)
    valid[:, :, 0] = True

    def put(slot, frames, xyxy):
        for f, b in zip(frames, xyxy):
            box[0, f, slot] = b
            tid[0, f, slot] = 100 + slot
            valid[0, f, slot] = True

    w0 = rng.uniform(6, 14)
    start = rng.uniform(0, SIZE - 30, 2)
    step = rng.uniform(-2, 2, 2)
    put(1, range(t), [np.r_[start + f * step, start + f * step + w0] for f in range(t)])           # moving
    edge = rng.uniform(4, 12)
    put(2, range(t), [[0, SIZE - edge, edge, SIZE]] * t)                                             # corner
    few = sorted(rng.choice(t, size=2, replace=False))
    xy = rng.uniform(10, SIZE - 20, 2)
    put(3, few, [np.r_[xy, xy + 8]] * 2)                                                             # 2 frames
    put(4, range(t), [np.r_[start + f * step + 3, start + f * step + w0 + 5] for f in range(t)])    # overlaps 1
    big = rng.uniform(0, 6, 2)
    put(5, range(t // 2, t), [np.r_[big, big + SIZE * 0.85]] * (t - t // 2))                        # most of it
    return WindowBatch(
        frames=torch.from_numpy(rng.integers(0, 256, (1, t, SIZE, SIZE, 3), dtype=np.uint8)),
        mask=torch.ones(1, t, SIZE, SIZE), node_box=torch.from_numpy(box), node_valid=torch.from_numpy(valid),
        node_track_id=torch.from_numpy(tid), thing_adj=torch.ones(1, t, n, n),
        stuff_mask=torch.from_numpy((rng.random((1, t, cfg.num_stuff, 28, 28)) < 0.3).astype(np.float32)),
        stuff_adj=torch.ones(1, t, cfg.num_stuff), intention=torch.tensor([-1]), response=torch.tensor([-1]))


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("border", ["ones", "replicate", "zeros"])
def test_every_removal_gives_the_full_backbone_features(name, border):
    rng = np.random.default_rng(zlib.crc32(f"{name}-{border}".encode()))
    model = _model(name, border, seed=1)
    for _ in range(2):
        batch, _ = intervention_batch(_window(model.config, rng))
        with torch.inference_mode():
            x, m, _ = model.backbone_inputs(batch)
            trace = CleanTrace(model.backbone, x[:1])
            full0 = model.backbone(x[:1], m[:1])
            for key in full0:
                torch.testing.assert_close(trace.features[key], full0[key], rtol=1e-5, atol=1e-5)
            for i in range(1, batch.batch_size):
                full = model.backbone(x[i:i + 1], m[i:i + 1])
                for full_above in (0.0, 0.5, 1.0):   # always widen, the default, never widen
                    inc = trace.removal(x[i:i + 1], m[i:i + 1], full_above)
                    for key in full:
                        torch.testing.assert_close(inc[key], full[key], rtol=1e-5, atol=1e-5,
                                                   msg=lambda s, i=i, key=key, fa=full_above: f"row {i}, {key}, full_above {fa}: {s}")
            unchanged = trace.removals(x[:1], m[:1])      # a row that changes nothing is the clean pass
            for key in full0:
                torch.testing.assert_close(unchanged[key], full0[key], rtol=1e-5, atol=1e-5)
            # every removal at once (their boxes grown to one size per layer), the clean row among them
            full = model.backbone(x, m)
            for full_above in (0.5, 1.0):
                together = trace.removals(x, m, full_above)
                for key in full:
                    torch.testing.assert_close(together[key], full[key], rtol=1e-5, atol=1e-5,
                                               msg=lambda s, key=key, fa=full_above: f"all rows, {key}, {fa}: {s}")


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("border", ["ones", "replicate", "zeros"])
def test_incremental_scores_equal_the_batched_path(name, border):
    rng = np.random.default_rng(7 + len(name) + len(border))
    model = _model(name, border, seed=2)
    for trial in range(2):
        window = _window(model.config, rng)
        ref = score_window_batched(model, window, chunk_size=4, seed=trial)
        inc = score_window_incremental(model, window, chunk_size=3, seed=trial)
        np.testing.assert_array_equal(inc.track_ids, ref.track_ids)
        assert len(inc.track_ids) == 5 and np.isfinite(ref.go_placebo).any()
        assert abs(inc.go_baseline - ref.go_baseline) <= 1e-5
        np.testing.assert_allclose(inc.go_removed, ref.go_removed, rtol=0, atol=1e-5)
        np.testing.assert_allclose(inc.go_placebo, ref.go_placebo, rtol=0, atol=1e-5)
        np.testing.assert_allclose(inc.attention, ref.attention, rtol=0, atol=1e-5)
        np.testing.assert_allclose(inc.intention_prob, ref.intention_prob, rtol=0, atol=1e-5)
        # a removal moves P(go) by more than the tolerance, so the comparison has power
        assert np.abs(ref.go_removed - ref.go_baseline).max() > 1e-4


def test_a_given_baseline_row_is_not_recomputed_and_the_rest_still_match():
    model = _model("tiny", "ones", seed=3)
    window = _window(model.config, np.random.default_rng(5))
    ref = score_window_batched(model, window, seed=1)
    with torch.inference_mode():
        out = model(window)
    base = (torch.softmax(out.response_logits, -1)[0].numpy(), torch.softmax(out.intention_logits, -1)[0].numpy(),
            out.ego_attention[0].numpy(), None)
    inc = score_window_incremental(model, window, baseline=base, seed=1)
    np.testing.assert_allclose(inc.go_removed, ref.go_removed, rtol=0, atol=1e-5)


def test_models_the_incremental_path_cannot_run_are_refused():
    # a per-frame backbone runs incremental only under a graph variant (tests/driver_model/test_frame_features.py)
    cfg = ModelConfig.named("mobile", input_size=SIZE, frames=3, variant="pixel_attention")
    mobile = build_model(cfg).eval()
    assert not supports_incremental(mobile)
    with pytest.raises(ValueError, match="I3D backbone, or a per-frame backbone under a graph variant"):
        score_window_incremental(mobile, _window(cfg, np.random.default_rng(0)))
    tiny = _model("tiny", "ones", seed=0).train()
    assert not supports_incremental(tiny)
    with pytest.raises(ValueError, match="training mode"):
        score_window_incremental(tiny, _window(tiny.config, np.random.default_rng(0)))


def test_removal_inputs_resize_only_the_changed_frames_and_equal_the_full_preparation():
    from stages.scoring.droid import _removal_inputs

    model = _model("tiny", "ones", seed=4)
    cfg = model.config
    # frames at twice the model size, so preparing them resizes (area) and thresholds the mask
    big = ModelConfig.named("tiny", **{**CONFIGS["tiny"], "input_size": SIZE // 2})
    small_model = build_model(big).eval()
    for net in (model, small_model):
        batch, _ = intervention_batch(_window(cfg, np.random.default_rng(8)))
        with torch.inference_mode():
            x_all, m_all, _ = net.backbone_inputs(batch)
            x, m = _removal_inputs(net, batch.select(slice(1, None)), batch.select(slice(0, 1)), x_all[:1], m_all[:1])
        torch.testing.assert_close(x, x_all[1:], rtol=0, atol=0)
        torch.testing.assert_close(m, m_all[1:], rtol=0, atol=0)
        assert (m < 1).any()      # the removals' holes are there
