"""Sampling rule, probing and streaming decode on real (generated) videos."""
from __future__ import annotations

import numpy as np
import pytest

from stages.sources import video as V
from stages.sources.errors import VideoError
from tests.sources.videogen import read_number, write_video


def expected_nearest(frame_ms: np.ndarray, fps: float) -> list[int]:
    """Independent reference: brute-force nearest frame to every 1/fps tick (ties -> earlier)."""
    out = []
    t = 0.0
    while t <= frame_ms[-1] - frame_ms[0] + 1e-9:
        d = np.abs(frame_ms - frame_ms[0] - t)
        out.append(int(np.flatnonzero(d <= d.min() + 1e-3)[0]))
        t = len(out) * 1000.0 / fps
    return out


def decode_numbers(path, pr, idx, size=(160, 90)):
    got = {}
    for k, (img,) in V.decode_sampled(path, idx, [size], pr.frame_pts(int(idx[0])), pr.pts_step):
        got[k] = read_number(img)
    return got


@pytest.mark.parametrize("fps", [30, 25, 29.97])
def test_sampling_picks_right_frames_cfr(tmp_path, fps):
    path = tmp_path / "v.mp4"
    write_video(path, 150, fps=fps)
    pr = V.probe(str(path))
    assert pr.n_frames == 150 and pr.pts_step is not None
    ts = V.timeline_ms(pr)
    np.testing.assert_allclose(ts, np.arange(150) * 1000.0 / fps, atol=0.05)
    idx = V.sample_indices(ts, 3.0)
    assert list(idx) == expected_nearest(np.arange(150) * 1000.0 / fps, 3.0)
    got = decode_numbers(str(path), pr, idx)
    assert [got[k] for k in range(len(idx))] == list(idx)  # the pixels say which frame came back


def test_sampling_variable_frame_rate(tmp_path):
    rng = np.random.RandomState(1)
    pts = np.cumsum(np.r_[0, rng.randint(15, 70, 119)])  # ms, 15..70 ms apart, plus one long gap
    pts[60:] += 900  # a 0.9 s drop-out: samples in it repeat the nearest frame
    path = tmp_path / "vfr.mp4"
    write_video(path, 120, fps=30, pts_ms=pts)
    pr = V.probe(str(path))
    assert pr.pts_step is None  # non-uniform
    ts = V.timeline_ms(pr)
    np.testing.assert_allclose(ts, pts - pts[0], atol=0.5)
    idx = V.sample_indices(ts, 3.0)
    assert list(idx) == expected_nearest(pts.astype(float), 3.0)
    assert np.any(np.diff(idx) == 0)  # the gap repeats a frame
    got = decode_numbers(str(path), pr, idx)
    assert [got[k] for k in range(len(idx))] == list(idx)
    tail = idx[12:]  # seek into the VFR file: indices come from the PTS table
    got = decode_numbers(str(path), pr, tail)
    assert [got[k] for k in range(len(tail))] == list(tail)


def test_decode_from_middle_seeks_and_matches(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 300, fps=30, gop=25)
    pr = V.probe(str(path))
    idx = V.sample_indices(V.timeline_ms(pr), 3.0)[17:23]  # starts mid-GOP
    got = decode_numbers(str(path), pr, idx)
    assert [got[k] for k in range(len(idx))] == list(idx)


@pytest.mark.parametrize("name,codec,preset", [("bframes.mp4", "libx264", "medium"),
                                                ("matroska.mkv", "libx264", "medium"),
                                                ("mpeg4.avi", "mpeg4", None), ("quicktime.mov", "libx264", "fast")])
def test_containers_and_b_frames(tmp_path, name, codec, preset):
    path = tmp_path / name
    write_video(path, 200, fps=30, codec=codec, preset=preset or "ultrafast")
    pr = V.probe(str(path))
    idx = V.sample_indices(V.timeline_ms(pr), 3.0)
    assert list(idx) == list(range(0, 200, 10))
    for start in (0, 7):  # from the start and after a seek
        got = decode_numbers(str(path), pr, idx[start:])
        assert [got[k] for k in range(len(idx) - start)] == list(idx[start:])


def test_timestamps_csv_wins_and_holes_are_interpolated(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 60, fps=30)
    csv = tmp_path / "timestamps.csv"
    # 50 ms per frame (a 20 fps clock), with rows 10..19 missing and one NaN
    rows = ["frame,timestamp_ms"] + [f"{i},{1_000_000 + 50 * i}" for i in range(60) if not 10 <= i < 20]
    rows[5] = "4,"
    csv.write_text("\n".join(rows) + "\n")
    ts = V.timeline_ms(V.probe(str(path)), str(csv))
    np.testing.assert_allclose(ts, np.arange(60) * 50.0)
    assert list(V.sample_indices(ts, 3.0)) == expected_nearest(np.arange(60) * 50.0, 3.0)


def test_non_monotonic_timestamps_are_an_error(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 10, fps=30)
    csv = tmp_path / "timestamps.csv"
    csv.write_text("frame,timestamp_ms\n" + "\n".join(f"{i},{(i * 37) % 200}" for i in range(10)))
    with pytest.raises(VideoError, match="timestamps.csv.*non-decreasing"):
        V.timeline_ms(V.probe(str(path)), str(csv))


def test_fit_inside_keeps_aspect():
    assert V.fit_inside((1280, 720), (640, 360)) == (640, 360)
    assert V.fit_inside((640, 480), (640, 360)) == (480, 360)
    assert V.fit_inside((1920, 800), (640, 360)) == (640, 266)
    assert V.fit_inside((320, 180), (640, 360)) == (640, 360)


def test_zero_byte_file(tmp_path):
    path = tmp_path / "empty.mp4"
    path.write_bytes(b"")
    with pytest.raises(VideoError, match=r"empty\.mp4.*empty \(0 bytes\)"):
        V.probe(str(path))


def test_not_a_video(tmp_path):
    path = tmp_path / "notes.mp4"
    path.write_text("this is a shopping list, not a video\n" * 50)
    with pytest.raises(VideoError, match=r"notes\.mp4: not a readable video"):
        V.probe(str(path))


def test_truncated_without_index_is_unreadable(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 90, fps=30)  # moov atom at the end: cutting the file loses the index
    data = path.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(VideoError, match=r"cut\.mp4.*truncated"):
        V.probe(str(cut))


def test_truncated_with_index_keeps_decoded_frames(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 300, fps=30, faststart=True)
    data = path.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    pr = V.probe(str(cut))
    assert pr.declared_frames == 300 and 0 < pr.n_frames < 300  # the loss is visible
    idx = V.sample_indices(V.timeline_ms(pr), 3.0)
    got = decode_numbers(str(cut), pr, idx)
    assert len(got) >= len(idx) - 1 and all(got[k] == idx[k] for k in got)


def test_corrupt_packets_are_skipped_and_counted(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 300, fps=30, faststart=True)
    data = bytearray(path.read_bytes())
    rng = np.random.RandomState(0)
    lo = len(data) // 3
    data[lo:lo + 4000] = rng.randint(0, 256, 4000).astype(np.uint8).tobytes()
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(bytes(data))
    pr = V.probe(str(bad))
    idx = V.sample_indices(V.timeline_ms(pr), 3.0)
    stats = V.DecodeStats()
    got = {k: read_number(img) for k, (img,) in V.decode_sampled(str(bad), idx, [(320, 180)], 0, pr.pts_step, stats)}
    assert stats.corrupt_packets > 0
    assert len(idx) // 2 < len(got) < len(idx)  # most frames survive, some are lost
    assert all(got[k] == idx[k] for k in got if k < len(idx) // 4)  # frames before the damage intact


def test_every_size_false_converts_only_the_first_size(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 30, fps=30)
    pr = V.probe(str(path))
    wanted = [0, 3, 3, 7, 10]  # frame 3 is wanted twice, once with every size
    every = [True, False, True, False, True]
    got = list(V.decode_sampled(str(path), wanted, [(320, 180), (64, 64)], pr.frame_pts(0), pr.pts_step,
                                every_size=every))
    assert [k for k, _ in got] == list(range(5))
    assert [read_number(a) for _, (a, _) in got] == wanted
    assert [b is not None for _, (_, b) in got] == [True, True, True, False, True]  # a repeat shares images
    assert got[0][1][1].shape == (64, 64, 3)
