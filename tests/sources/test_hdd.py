"""Listing an HDD-layout release: sessions, splits, clips, cache, catalog errors."""
from __future__ import annotations

import os
import shutil

import pytest

from stages.sources import hdd as H
from stages.sources import video as V
from stages.sources.errors import CatalogError
from stages.sources.meta import ReleaseClipMeta
from tests.sources.hddfix import FOLDER_A, SESSION_A, SESSION_B, build_release
from tests.sources.localctx import make_env


def listing(root, tmp_path, cache=None, **kw):
    env = make_env(tmp_path / "wd", tmp_path, cache=cache)
    return H.HddSource(H.HddParams(root=str(root), clip_seconds=10, **kw), env).clips()


def test_lists_sessions_clips_and_splits(hdd_release, tmp_path):
    clips = listing(hdd_release, tmp_path)
    by_session = {}
    for c in clips:
        by_session.setdefault(c.session, []).append(c)
    assert sorted(by_session) == [SESSION_A, SESSION_B]
    assert {c.split for c in by_session[SESSION_A]} == {"train"}
    assert {c.split for c in by_session[SESSION_B]} == {"test"}
    a = by_session[SESSION_A]
    assert [c.clip_id for c in a] == [f"{SESSION_A}_{f:06d}" for f in (0, 110, 220, 330)]
    m = a[0].meta
    assert isinstance(m, ReleaseClipMeta) and m.kind == "hdd" and m.session == SESSION_A
    assert m.video.endswith(os.path.join(FOLDER_A, "camera", "center", "video.mp4"))
    assert m.source_fps == 30.0 and m.source_size == (320, 180)
    assert m.sampled_source_frames == tuple(range(0, 300, 10))
    assert m.events.endswith("events.csv") and m.eaf is None
    assert by_session[SESSION_B][0].meta.eaf.endswith(f"{SESSION_B}.eaf")
    assert m.timestamps is None and m.ground_truth_dir is None


def test_probe_is_cached_by_file_identity(hdd_release, tmp_path, monkeypatch):
    cache = {}
    first = listing(hdd_release, tmp_path, cache=cache)
    assert any(k.startswith("video_probe:") for k in cache)

    def no_probe(path):
        raise AssertionError("probed again despite the cache")

    monkeypatch.setattr(V, "probe", no_probe)
    second = listing(hdd_release, tmp_path, cache=cache)
    assert [(c.clip_id, c.identity) for c in second] == [(c.clip_id, c.identity) for c in first]


def test_sessions_restriction_and_explicit_lists(hdd_release, tmp_path):
    clips = listing(hdd_release, tmp_path, sessions=(SESSION_B,))
    assert {c.session for c in clips} == {SESSION_B}
    clips = listing(hdd_release, tmp_path, train_sessions=(SESSION_B,), test_sessions=())
    assert {(c.session, c.split) for c in clips} == {(SESSION_B, "train")}


def test_catalog_errors_name_the_key(hdd_release, tmp_path):
    with pytest.raises(CatalogError, match=r"key 'root'.*does not exist"):
        listing(tmp_path / "nowhere", tmp_path)
    with pytest.raises(CatalogError, match=r"key 'events'.*does not exist"):
        listing(hdd_release, tmp_path, events="missing.csv")
    with pytest.raises(CatalogError, match=r"key 'sessions'"):
        listing(hdd_release, tmp_path, sessions=("209901010000",))
    with pytest.raises(CatalogError, match=r"key 'cause_events'.*unknown labels"):
        listing(hdd_release, tmp_path, cause_events={16: "traffic jam"})
    bare = tmp_path / "bare"
    shutil.copytree(hdd_release, bare)
    shutil.rmtree(bare / "splits")
    with pytest.raises(CatalogError, match=r"key 'splits'.*train"):
        listing(bare, tmp_path)
    pkl = tmp_path / "index.pkl"
    pkl.write_bytes(b"not really")
    with pytest.raises(CatalogError, match=r"key 'events'.*pickle"):
        listing(hdd_release, tmp_path, events=str(pkl))


def test_a_bad_video_fails_only_its_own_clip(tmp_path):
    root = build_release(tmp_path / "rel", n_frames=90)
    video = os.path.join(root, FOLDER_A, "camera", "center", "video.mp4")
    open(video, "wb").close()  # zero bytes
    clips = listing(root, tmp_path)
    bad = [c for c in clips if c.session == SESSION_A]
    good = [c for c in clips if c.session == SESSION_B]
    assert len(bad) == 1 and "empty (0 bytes)" in bad[0].meta.error and video in bad[0].meta.error
    assert good and all(c.meta.error is None for c in good)
