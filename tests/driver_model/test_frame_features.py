"""The per-frame path of a per-frame backbone (stages/driver_model/frame_features.py) equals
the full forward: every output of `FrameFeatureCache.outputs` matches `model(batch)` on
intervention batches (random windows with the hard tracklets of test_incremental.py, every
border mode, the graph variants), the scoring paths agree, and a frame is computed once
however many rows and overlapping windows hold it."""
import numpy as np
import pytest
import torch

from stages.driver_model.batch import WindowBatch
from stages.driver_model.config import ModelConfig
from stages.driver_model.frame_features import FrameFeatureCache, supports_frame_features
from stages.driver_model.intervention import intervention_batch
from stages.driver_model.model import build_model
from stages.scoring.droid import score_window_batched, score_window_incremental, supports_incremental

from .test_incremental import SIZE, _window

FRAMES = 6
# every WindowBatch field the backbone and graphs read per frame (model.py), listed here, not
# taken from the code under test
PER_FRAME_FIELDS = ("frames", "mask", "node_box", "node_valid", "thing_adj", "stuff_mask", "stuff_adj")


def _mobile(border: str = "ones", variant: str = "droid", seed: int = 0):
    torch.manual_seed(seed)
    model = build_model(ModelConfig.mobile(input_size=SIZE, frames=FRAMES, border=border, variant=variant)).eval()
    for mod in model.backbone.modules():   # BatchNorm statistics away from init: its shift is exercised
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 1.5)
    return model


@pytest.mark.parametrize("border", ["ones", "replicate", "zeros"])
@pytest.mark.parametrize("variant", ["droid", "gcn", "gcn_multihead"])
def test_per_frame_outputs_equal_the_full_forward(border, variant):
    model = _mobile(border, variant, seed=len(border) + len(variant))
    rng = np.random.default_rng(len(border) * 7 + len(variant))
    cache = FrameFeatureCache(model, frames_per_forward=7)
    batch, _ = intervention_batch(_window(model.config, rng))
    with torch.inference_mode():
        full = model(batch)
    got = cache.outputs(batch)
    for name in ("response_logits", "intention_logits", "ego_attention", "future_logits"):
        want = getattr(full, name)
        if want is None:
            assert getattr(got, name) is None
            continue
        torch.testing.assert_close(getattr(got, name), want, rtol=1e-5, atol=1e-5, msg=lambda s, n=name: f"{n}: {s}")
    torch.testing.assert_close(got.go_score, full.go_score, rtol=0, atol=1e-5)
    # the comparison has power: removals move P(go) by more than the tolerance
    assert (full.go_score[1:] - full.go_score[0]).abs().max() > 1e-4
    # rows share the frames a removal leaves alone: fewer computed than rows x frames
    assert cache.frames_computed < batch.batch_size * FRAMES
    assert cache.frames_computed + cache.frames_reused == batch.batch_size * FRAMES


def test_incremental_scores_of_a_per_frame_backbone_equal_the_batched_path():
    model = _mobile("ones", seed=3)
    rng = np.random.default_rng(11)
    for trial in range(2):
        window = _window(model.config, rng)
        ref = score_window_batched(model, window, chunk_size=4, seed=trial)
        inc = score_window_incremental(model, window, chunk_size=3, seed=trial)
        np.testing.assert_array_equal(inc.track_ids, ref.track_ids)
        assert np.isfinite(ref.go_placebo).any()
        assert abs(inc.go_baseline - ref.go_baseline) <= 1e-5
        for name in ("go_removed", "go_placebo", "attention", "attention_last", "intention_prob"):
            np.testing.assert_allclose(getattr(inc, name), getattr(ref, name), rtol=0, atol=1e-5, err_msg=name)


def _clip_windows(model, n_frames: int, seed: int):
    """Every window of one clip: a window of n_frames built by _window, cut into FRAMES-long windows."""
    cfg = ModelConfig.mobile(input_size=SIZE, frames=n_frames)
    clip = _window(cfg, np.random.default_rng(seed))
    return clip.sliding_windows(model.config.frames)


def test_overlapping_windows_compute_each_frame_once_and_score_as_alone():
    model = _mobile("ones", seed=5)
    windows = _clip_windows(model, FRAMES + 3, seed=2)
    cache = FrameFeatureCache(model)
    computed = []
    for i, window in enumerate(windows):
        before = cache.frames_computed
        shared = score_window_incremental(model, window, chunk_size=4, placebo=False, frame_cache=cache)
        alone = score_window_batched(model, window, chunk_size=4, placebo=False)
        assert abs(shared.go_baseline - alone.go_baseline) <= 1e-5
        np.testing.assert_allclose(shared.go_removed, alone.go_removed, rtol=0, atol=1e-5)
        computed.append((cache.frames_computed - before, 1 + len(alone.track_ids)))
    # after the first window, a window brings one new frame: at most one new frame per row
    # (the clean row and each removal), where alone it would compute rows x FRAMES frames
    for new, rows in computed[1:]:
        assert 1 <= new <= rows


def test_the_cache_stays_within_its_bytes_and_gives_the_same_outputs():
    model = _mobile("ones", seed=6)
    batch, _ = intervention_batch(_window(model.config, np.random.default_rng(4)))
    small = FrameFeatureCache(model, max_bytes=3 * 1024)
    with torch.inference_mode():
        full = model(batch).go_score
    for _ in range(2):
        torch.testing.assert_close(small.outputs(batch).go_score, full, rtol=0, atol=1e-5)
    assert 0 < len(small) * 300 <= 3 * 1024 + 300


def test_models_the_per_frame_path_cannot_run_are_refused():
    i3d = build_model(ModelConfig.tiny(input_size=SIZE, frames=8)).eval()
    attention = _mobile(variant="object_attention")
    training = _mobile().train()
    for model, why in ((i3d, "I3DBackbone"), (attention, "object_attention"), (training, "training mode")):
        assert not supports_frame_features(model)
        with pytest.raises(ValueError, match=why):
            FrameFeatureCache(model)
    assert supports_incremental(_mobile()) and not supports_incremental(attention)


def _changed(batch: WindowBatch, field: str, frame: int) -> WindowBatch:
    """A copy of a one-row batch with only `field` changed, at one frame."""
    value = getattr(batch, field).clone()
    cell = value[0, frame]
    if field == "frames":
        cell[:] = 255 - cell                         # pixels change, the mask does not
    elif field == "mask":
        cell[:40, :40] = 0                           # a hole whose pixels are left as they were
    elif field == "node_box":
        cell[1] += 6.0
    elif field == "node_valid":
        cell[1] = False                              # the node dropped, its pixels kept
    elif field == "thing_adj":
        cell[0, 1] = cell[1, 0] = 0.0
    elif field == "stuff_mask":
        cell[0] = 1.0 - cell[0]
    elif field == "stuff_adj":
        cell[:] = 0.0
    else:
        raise AssertionError(field)
    return WindowBatch(**{**vars(batch), field: value})


def test_a_change_to_any_one_per_frame_input_is_seen():
    """Each per-frame input on its own, so a frame is never mistaken for another that differs
    only there (the digest covers every input the backbone and graphs read)."""
    model = _mobile("ones", seed=8)
    model.config = ModelConfig.mobile(input_size=SIZE, frames=FRAMES, use_spatial=True)
    window = _window(model.config, np.random.default_rng(9))
    assert bool(window.node_valid[0, 2, 1])
    batch = WindowBatch.cat([window] + [_changed(window, field, 2) for field in PER_FRAME_FIELDS])
    with torch.inference_mode():
        x, m, box_scale = model.backbone_inputs(batch)
        ego, attention, _ = model._ego_features(batch, model.backbone(x, m), box_scale)   # (B,T,D), (B,T,N)
        full = model(batch)
    values = FrameFeatureCache(model).frame_values(batch)
    got_ego = torch.stack([torch.stack([v.ego for v in row]) for row in values])
    got_attention = torch.stack([torch.stack([v.attention for v in row]) for row in values])
    torch.testing.assert_close(got_ego, ego, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got_attention, attention, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(FrameFeatureCache(model).outputs(batch).response_logits, full.response_logits,
                               rtol=1e-5, atol=1e-5)
    # each change moves the frame's ego feature, so the equality above has power
    moved = (ego[1:, 2] - ego[0, 2]).abs().amax(dim=1)
    assert (moved > 1e-4).all(), dict(zip(PER_FRAME_FIELDS, moved.tolist()))


@pytest.mark.parametrize("pixel_value", [0.0, 0.999])
def test_a_mask_with_one_pixel_off_is_a_new_frame(pixel_value):
    """A hole-free mask is hashed as a marker: a mask that is not whole by a single pixel, at a
    fractional value too, must still be told apart, in its own frame only."""
    model = _mobile("ones", seed=3)
    window = _window(model.config, np.random.default_rng(4))
    window = WindowBatch(**{**vars(window), "mask": torch.ones_like(window.mask)})
    mask = window.mask.clone()
    mask[0, 3, SIZE // 2 + 1, 7] = pixel_value
    changed = WindowBatch(**{**vars(window), "mask": mask})
    cache = FrameFeatureCache(model)
    cache.frame_values(window)
    before = cache.frames_computed
    with torch.inference_mode():
        got, want = cache.outputs(changed), model(changed)
    assert cache.frames_computed - before == 1
    torch.testing.assert_close(got.response_logits, want.response_logits, rtol=1e-5, atol=1e-5)
