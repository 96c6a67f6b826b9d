"""The `frames` stage on real generated videos: content, chunking, round trip, bad input."""
from __future__ import annotations

import numpy as np
import pytest

import stages.frames as frames_stage
from schemas import frames as FR
from stages.sources.errors import ClipError
from stages.sources.hdd import HddParams, HddSource
from stages.sources.videos import VideosParams, VideosSource
from tests.sources.hddfix import SESSION_A, build_release
from tests.sources.localctx import make_env, run_stage
from tests.sources.videogen import read_number, write_video


@pytest.fixture(scope="module")
def hdd_clips(tmp_path_factory):
    root = build_release(tmp_path_factory.mktemp("hdd"))
    env = make_env(tmp_path_factory.mktemp("wd"), root)
    return HddSource(HddParams(root=root, clip_seconds=10), env).clips()


def videos_clips(folder, tmp_path, **kw):
    env = make_env(tmp_path / "wd", tmp_path)
    return VideosSource(VideosParams(path=str(folder), **kw), env).clips()


def test_frames_content_chunks_and_index(hdd_clips, tmp_path):
    clip = [c for c in hdd_clips if c.session == SESSION_A][1]  # starts mid-session: exercises the seek
    summary, reader, warnings = run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(), tmp_path / "out")
    assert warnings == [] and summary["lost_frames"] == 0
    rgb_p, rgb_m = reader.array(FR.RGB_PERCEPTION), reader.array(FR.RGB_MODEL)
    n = clip.meta.n_sampled
    assert rgb_p.shape == (n, 360, 640, 3) and rgb_p.chunks == (FR.WINDOW_CHUNK, 360, 640, 3)
    assert rgb_m.shape == (n, 224, 224, 3) and rgb_m.chunks == (FR.WINDOW_CHUNK, 224, 224, 3)
    want = list(clip.meta.sampled_source_frames)
    assert [read_number(x) for x in rgb_p[:]] == want  # round trip through Zarr
    assert [read_number(x) for x in rgb_m[:]] == want
    index = reader.table(FR.INDEX_TABLE).to_pydict()
    assert index[FR.COL_SOURCE_FRAME] == want
    assert index[FR.COL_SAMPLED_IDX] == list(range(n))
    assert index[FR.COL_SESSION_IDX][0] == clip.meta.first_sampled_index
    assert index[FR.COL_TIMESTAMP_MS] == [round(f * 1000 / 30) for f in want]
    attrs = reader.attrs()
    assert attrs[FR.ATTR_PERCEPTION_SIZE] == [640, 360] and attrs[FR.ATTR_SOURCE_SIZE] == [320, 180]
    assert attrs[FR.ATTR_LOST_FRAMES] == 0 and attrs[FR.ATTR_FPS] == 3.0


def test_tracking_series_holds_the_model_frames_and_evenly_spread_frames_between(hdd_clips, tmp_path):
    clip = [c for c in hdd_clips if c.session == SESSION_A][1]
    summary, reader, _ = run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(track_fps=10), tmp_path / "out")
    want = list(clip.meta.sampled_source_frames)
    n = len(want)
    assert [read_number(x) for x in reader.array(FR.RGB_PERCEPTION)[:]] == want  # model frames unchanged
    assert [read_number(x) for x in reader.array(FR.RGB_MODEL)[:]] == want  # model size converted there only
    track = reader.array(FR.RGB_TRACK)
    assert track.shape == (3 * (n - 1) + 1, 360, 640, 3)  # 10 fps / 3 fps -> 3 tracking frames per model frame
    got = [read_number(x) for x in track[:]]
    assert got[::3] == want
    for k in range(n - 1):  # 30 fps source, model frames 10 apart: a, a + 3, a + 7, b
        assert got[3 * k: 3 * k + 4] == [want[k], want[k] + 3, want[k] + 7, want[k + 1]]
    index = reader.table(FR.TRACK_INDEX_TABLE).to_pydict()
    assert index[FR.COL_SOURCE_FRAME] == got and all(index[FR.COL_DECODED])
    assert index[FR.COL_SAMPLED_IDX][::3] == list(range(n)) and set(index[FR.COL_SAMPLED_IDX][1::3]) == {-1}
    assert reader.attrs()[FR.ATTR_TRACK_STEP] == 3 and reader.attrs()[FR.ATTR_TRACK_FPS] == 9.0
    # without track_fps there is no series
    _, plain, _ = run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(), tmp_path / "plain")
    assert not plain.exists(FR.RGB_TRACK) and plain.attrs()[FR.ATTR_TRACK_STEP] == 1


def test_aspect_is_kept_when_it_differs(tmp_path):
    folder = tmp_path / "vids"
    folder.mkdir()
    write_video(folder / "square.mp4", 70, fps=30, width=320, height=240)
    (clip,) = videos_clips(folder, tmp_path)
    _, reader, _ = run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(), tmp_path / "out")
    assert reader.attrs()[FR.ATTR_PERCEPTION_SIZE] == [480, 360]
    assert reader.array(FR.RGB_PERCEPTION).shape[1:] == (360, 480, 3)
    got = [read_number(x, 320, 240) for x in reader.array(FR.RGB_PERCEPTION)[:]]
    assert got == list(clip.meta.sampled_source_frames)


def test_short_video_warns(tmp_path):
    folder = tmp_path / "vids"
    folder.mkdir()
    write_video(folder / "short.mp4", 45, fps=30)  # 1.5 s -> 5 samples < one window
    (clip,) = videos_clips(folder, tmp_path)
    summary, _, warnings = run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(), tmp_path / "out")
    assert summary["frames"] == 5
    assert any("short.mp4" in w and "shorter than one 20-frame window" in w for w in warnings)


def test_truncated_file_keeps_frames_and_reports_loss(tmp_path):
    folder = tmp_path / "vids"
    folder.mkdir()
    write_video(tmp_path / "full.mp4", 300, fps=30, faststart=True)
    data = (tmp_path / "full.mp4").read_bytes()
    (folder / "cut.mp4").write_bytes(data[: len(data) // 2])
    (clip,) = videos_clips(folder, tmp_path)
    summary, reader, warnings = run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(), tmp_path / "out")
    attrs = reader.attrs()
    assert attrs[FR.ATTR_TRUNCATED_FRAMES] == 300 - clip.meta.n_frames > 0
    assert any("cut.mp4" in w and "truncated" in w for w in warnings)
    index = reader.table(FR.INDEX_TABLE).to_pydict()
    ok = [k for k, d in enumerate(index[FR.COL_DECODED]) if d]
    assert len(ok) >= summary["frames"] - 1
    rgb = reader.array(FR.RGB_PERCEPTION)
    assert all(read_number(rgb[k]) == index[FR.COL_SOURCE_FRAME][k] for k in ok)


def test_corrupt_frames_are_flagged_and_counted(tmp_path):
    folder = tmp_path / "vids"
    folder.mkdir()
    write_video(tmp_path / "ok.mp4", 300, fps=30, faststart=True)
    data = bytearray((tmp_path / "ok.mp4").read_bytes())
    lo = len(data) // 3
    data[lo:lo + 4000] = np.random.RandomState(0).randint(0, 256, 4000).astype(np.uint8).tobytes()
    (folder / "bad.mp4").write_bytes(bytes(data))
    (clip,) = videos_clips(folder, tmp_path)
    summary, reader, warnings = run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(), tmp_path / "out")
    assert summary["lost_frames"] > 0 and reader.attrs()[FR.ATTR_CORRUPT_PACKETS] > 0
    assert any("bad.mp4" in w and "could not be decoded" in w for w in warnings)
    index = reader.table(FR.INDEX_TABLE).to_pydict()
    lost = [k for k, d in enumerate(index[FR.COL_DECODED]) if not d]
    assert len(lost) == summary["lost_frames"]
    assert not reader.array(FR.RGB_MODEL)[lost[0]].any()  # lost frames are zero


@pytest.mark.parametrize("content,match", [(b"", "empty \\(0 bytes\\)"), (b"hello " * 100, "not a readable video")])
def test_unreadable_files_fail_their_clip_with_the_file_name(tmp_path, content, match):
    folder = tmp_path / "vids"
    folder.mkdir()
    (folder / "broken.mp4").write_bytes(content)
    write_video(folder / "fine.mp4", 90, fps=30)
    clips = {c.session: c for c in videos_clips(folder, tmp_path)}
    with pytest.raises(ClipError, match=f"broken.mp4.*{match}"):
        run_stage(frames_stage.STAGE, clips["broken"], frames_stage.FramesParams(), tmp_path / "b")
    summary, _, _ = run_stage(frames_stage.STAGE, clips["fine"], frames_stage.FramesParams(), tmp_path / "f")
    assert summary["frames"] == 9


def test_fps_must_match_the_source(hdd_clips, tmp_path):
    with pytest.raises(ClipError, match="sample_fps"):
        run_stage(frames_stage.STAGE, hdd_clips[0], frames_stage.FramesParams(fps=5.0), tmp_path / "out")


def test_memory_does_not_grow_with_clip_length(tmp_path):
    """Peak traced memory of a 4x longer clip stays about the same (chunked streaming)."""
    import tracemalloc

    peaks = []
    for n in (300, 1200):  # 10 s and 40 s at 30 fps: 30 and 120 sampled frames
        folder = tmp_path / f"v{n}"
        folder.mkdir()
        write_video(folder / "a.mp4", n, fps=30)
        (clip,) = videos_clips(folder, tmp_path)
        run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(), tmp_path / f"warm{n}")  # imports, codec init
        tracemalloc.start()
        run_stage(frames_stage.STAGE, clip, frames_stage.FramesParams(), tmp_path / f"out{n}")
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    whole_long_clip = 120 * 360 * 640 * 3  # what holding the long clip in RAM would add
    assert peaks[1] < peaks[0] + whole_long_clip / 4
