"""Window assembly from real (fabricated) Zarr/Parquet artifacts."""
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from schemas import graphs as GR
from stages.driver_model.windows import (WindowDataset, WindowError, collate, load_window,
                                         window_refs)
from stages.training.fixtures import fabricate_clip

T = 20


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    root = tmp_path_factory.mktemp("art")
    return fabricate_clip(str(root), "201706061647_000000", n_frames=45, size=64, top_k=4)


def test_window_holds_frames_and_nodes_ending_at_end_idx(clip):
    frames, graphs, labels = clip
    w = load_window(frames, graphs, end_idx=30, labels=(3, 1))
    assert w.batch_size == 1
    assert w.frames.shape == (1, T, 64, 64, 3) and w.frames.dtype == torch.uint8
    assert w.frames[0, :, 0, 0, 0].tolist() == list(range(11, 31))  # pixel value = sampled index
    # node slot 1 of window step t is track 1000 * (11 + t) + 1
    assert w.node_track_id[0, :, 1].tolist() == [1000 * f + 1 for f in range(11, 31)]
    assert (w.node_track_id[0, :, 0] == GR.EGO_TRACK_ID).all()
    # last slot empty on odd frames
    odd = torch.tensor([f % 2 == 1 for f in range(11, 31)])
    assert torch.equal(~w.node_valid[0, :, -1], odd)
    assert torch.equal(w.node_box[0, :, 2, 0], torch.tensor([20.0 + f for f in range(11, 31)]))
    assert w.mask.shape == (1, T, 64, 64) and (w.mask == 1).all()
    assert w.thing_adj.shape == (1, T, 5, 5) and w.thing_adj.dtype == torch.float32
    raw_adj = graphs.array(GR.THING_ADJ)[11:31]
    assert np.array_equal(w.thing_adj[0].numpy(), raw_adj.astype(np.float32))
    assert w.stuff_mask.shape == (1, T, 8, 28, 28)
    assert np.array_equal(w.stuff_mask[0].numpy(), graphs.array(GR.STUFF_MASK)[11:31].astype(np.float32))
    assert w.intention.tolist() == [3] and w.response.tolist() == [1]


def test_first_full_window_starts_at_frame_zero(clip):
    frames, graphs, _ = clip
    w = load_window(frames, graphs, end_idx=T - 1)
    assert w.frames[0, :, 0, 0, 0].tolist() == list(range(T))
    assert w.intention.tolist() == [-1] and w.response.tolist() == [-1]


def test_window_near_clip_start_repeats_frame_zero(clip):
    frames, graphs, _ = clip
    w = load_window(frames, graphs, end_idx=4)
    assert w.frames[0, :, 0, 0, 0].tolist() == [0] * 15 + [0, 1, 2, 3, 4]
    assert w.node_track_id[0, :, 1].tolist() == [1] * 15 + [1000 * f + 1 for f in range(5)]
    assert w.frames.shape[1] == T


def test_end_index_outside_clip_names_the_clip(clip):
    frames, graphs, _ = clip
    with pytest.raises(WindowError, match="201706061647_000000.*45"):
        load_window(frames, graphs, end_idx=45)


def test_dataset_through_worker_processes_matches_load_window(clip):
    frames, graphs, labels = clip
    refs = window_refs(labels)
    assert [r.end_idx for r in refs] == list(range(T - 1, 45))
    ds = WindowDataset({frames.clip_id: (frames, graphs)}, refs)
    pickle.loads(pickle.dumps(ds))  # must pickle into workers
    loader = DataLoader(ds, batch_size=4, shuffle=False, num_workers=2, collate_fn=collate)
    batch = next(iter(loader))
    assert batch.batch_size == 4 and batch.frames.shape == (4, T, 64, 64, 3)
    for b, ref in enumerate(refs[:4]):
        single = load_window(frames, graphs, ref.end_idx, labels=(ref.intention, ref.response))
        for name in ("frames", "node_box", "node_track_id", "stuff_adj", "intention", "response"):
            assert torch.equal(getattr(batch, name)[b], getattr(single, name)[0]), name


def test_dataset_rejects_unknown_clip(clip):
    frames, graphs, labels = clip
    with pytest.raises(WindowError, match="without frames/graphs"):
        WindowDataset({}, window_refs(labels))


def test_future_labels_are_the_next_frames_responses_masked_at_clip_ends(clip):
    """TRN decoder targets: step t of a window, forecast j = the label of frame t + j.  The
    fabricated clip labels the window ending at frame f with response f % 2 (f >= 19)."""
    frames, graphs, labels = clip
    refs = window_refs(labels)
    ds = WindowDataset({refs[0].clip_id: (frames, graphs)}, refs, T=T, future_steps=3)
    by_end = {r.end_idx: i for i, r in enumerate(refs)}
    w = ds[by_end[30]]
    # frames 12 .. 33; only frames >= 19 end a window, so earlier ones are unlabelled
    want = [[(11 + t + j) % 2 if 11 + t + j >= 19 else -1 for j in (1, 2, 3)] for t in range(T)]
    assert w.future_response.shape == (1, T, 3) and w.future_response[0].tolist() == want
    last = ds[by_end[44]].future_response[0]                               # the clip has frames 0 .. 44
    assert last[-1].tolist() == [-1, -1, -1] and last[-2].tolist() == [0, -1, -1]   # frame 44: 44 % 2
    first = ds[by_end[19]].future_response[0]                              # frames 1 .. 18 have no window
    assert first[0].tolist() == [-1, -1, -1] and first[17].tolist() == [-1, 1, 0]   # frames 18, 19, 20
    assert WindowDataset({refs[0].clip_id: (frames, graphs)}, refs, T=T)[0].future_response is None


def test_sliding_windows_cut_every_frame_field_and_keep_the_labels():
    from tests.driver_model.conftest import build_batch

    clip = build_batch(b=1, t=7, k=4, size=32, n_tracks=2, seed=3)
    windows = clip.sliding_windows(5)
    assert len(windows) == 3  # ends at frames 4, 5, 6
    for start, w in enumerate(windows):
        assert w.frames.shape[1] == 5
        assert torch.equal(w.frames, clip.frames[:, start:start + 5])
        assert torch.equal(w.node_track_id, clip.node_track_id[:, start:start + 5])
        assert torch.equal(w.stuff_mask, clip.stuff_mask[:, start:start + 5])
        assert torch.equal(w.intention, clip.intention) and torch.equal(w.response, clip.response)
    assert clip.sliding_windows(8) == []
