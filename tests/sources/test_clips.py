"""Clip cutting: overlap T-1, every window in exactly one clip, ids."""
from __future__ import annotations

import numpy as np
import pytest

from stages.sources import clips as C
from stages.sources.errors import ClipError
from stages.sources.meta import ClipMeta


@pytest.mark.parametrize("n", [1, 19, 20, 21, 360, 361, 379, 380, 1000, 8100])
def test_every_window_in_exactly_one_clip(n):
    T, L = 20, 360
    spans = C.cut(n, L, T)
    assert spans[0].start == 0 and spans[-1].end == n
    for a, b in zip(spans, spans[1:]):
        assert b.start == a.end - (T - 1)  # overlap of T-1 sampled frames
        assert b.end - b.start >= T  # no useless last sliver
    holders = np.zeros(n, int)
    for s in spans:
        holders[s.start + T - 1:s.end] += 1  # windows ending inside the clip, held whole
    assert np.all(holders[T - 1:] == 1)
    assert all(s.end - s.start <= L for s in spans)


def test_default_length_is_120_s_at_3_fps():
    assert C.clip_length(C.DEFAULT_CLIP_SECONDS, C.DEFAULT_SAMPLE_FPS) == 360


def test_clip_shorter_than_window_rejected():
    with pytest.raises(ClipError, match="shorter than one window"):
        C.cut(100, 10, 20)


@pytest.mark.parametrize("bad", ["", "a/b", "..", "x..y", "a b", "é"])
def test_invalid_ids(bad):
    with pytest.raises(ClipError):
        C.validate_id(bad)


def test_sanitize_gives_valid_ids():
    for raw in ["my drive (1)", "../../etc", "a..b", "ÜBER-fahrt"]:
        assert C.validate_id(C.sanitize_id(raw))


def test_session_clips_ids_bounds_and_identity():
    sampled = np.arange(0, 1200, 10)  # 120 samples of a 30 fps video
    ms = sampled * 1000.0 / 30
    kw = dict(source="s", session="201706061647", split="train", sampled=sampled, sampled_ms=ms,
              clip_seconds=10, sample_fps=3.0, window=20, base_meta=ClipMeta(kind="test", session="201706061647"),
              identity_parts={"v": "x"})
    clips = C.session_clips(**kw)
    assert [c.clip_id for c in clips] == ["201706061647_000000", "201706061647_000110",
                                         "201706061647_000220", "201706061647_000330",
                                         "201706061647_000440", "201706061647_000550",
                                         "201706061647_000660", "201706061647_000770",
                                         "201706061647_000880", "201706061647_000990"]
    m = clips[1].meta
    assert m.start_frame == 110 and m.end_frame == 401 and m.first_sampled_index == 11
    assert m.lookahead_source_frames[0] == 410 and len(m.lookahead_source_frames) == 20
    assert m.sampled_source_frames == tuple(range(110, 401, 10)) and m.kind == "test"
    assert clips[-1].meta.last_clip and not clips[0].meta.last_clip
    assert len({c.identity for c in clips}) == len(clips)
    again = C.session_clips(**kw)
    assert [c.identity for c in again] == [c.identity for c in clips]
    changed = C.session_clips(**{**kw, "identity_parts": {"v": "y"}})
    assert changed[0].identity != clips[0].identity


def test_label_parts_change_only_the_labels_facet():
    import numpy as np
    from stages.sources import clips as C
    kw = dict(source="s", session="201706061647", split="train", sampled=np.arange(0, 600, 10),
              sampled_ms=np.arange(0, 600, 10) * 100 / 3, clip_seconds=10, sample_fps=3.0, window=20,
              base_meta=ClipMeta(kind="test", session="201706061647"), identity_parts={"v": "x"},
              label_parts={"events": "e1"})
    a = C.session_clips(**kw)
    b = C.session_clips(**{**kw, "label_parts": {"events": "e2"}})
    c = C.session_clips(**{**kw, "split": "test"})
    assert [x.identity for x in a] == [x.identity for x in b] == [x.identity for x in c]
    assert all(x.facets["labels"] != y.facets["labels"] for x, y in zip(a, b))
    assert all(x.facets["labels"] != y.facets["labels"] for x, y in zip(a, c))
