"""Video probing, timestamp-based sampling and streaming decode.

Design note.  A *source frame* is identified by its index in presentation
order (0-based); every other module talks in source frames.  Three things live
here and are shared by the sources and by the `frames` / `labels` stages:

* :func:`probe` demuxes a file once (no decoding) and returns a
  :class:`Probe`: size, nominal fps, the header's declared frame count and the
  packets' presentation timestamps.  Sources cache it by file identity.
* :func:`timeline_ms` turns a probe (plus an optional ``timestamps.csv``) into
  one timestamp in ms per source frame, relative to the first frame; missing
  entries are interpolated, and a file with no usable timestamps falls back
  to ``index / fps``.  Variable frame rate is simply a non-uniform timeline.
* :func:`sample_indices` is *the* sampling rule: targets every ``1000/fps`` ms
  from the first frame; each target takes the source frame with the nearest
  timestamp (ties -> the earlier frame).  A gap longer than a sample period
  (VFR drop-out) repeats the frame nearest to the target, so the sampled
  timeline stays uniform, which is what window labels in ms assume.  The
  labels stage never decodes: it uses the sampled frames the source computed
  with this rule and stored in the clip's meta.

:func:`decode_sampled` streams a file with PyAV and yields only the wanted
frames, converted and resized by swscale (``VideoFrame.reformat``) straight to
the requested sizes, so memory stays at one decoded frame plus whatever the
caller buffers.  It seeks to the clip's first frame (by PTS, to the keyframe
before it) so clip k of a 45-minute session does not decode clips 0..k-1.
Frame indices after a seek come from PTS when the stream's PTS are uniform,
else from a counter.  Damaged input is reported, not hidden: corrupt packets
are skipped and counted, a stream that ends early leaves the remaining wanted
frames undecoded, and the caller turns both into ``lost_frames``.

PyAV is used rather than OpenCV because it exposes PTS (needed for VFR and for
seeking by time) and lets swscale resize only the sampled frames; see
bench/bench_frames.py for the throughput comparison.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

from schemas import common as CM
from stages.sources.errors import VideoError

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv")


@dataclass(frozen=True)
class Probe:
    """What one demux pass learns about a video (JSON-able via to_json)."""

    path: str
    width: int
    height: int
    fps: float  # nominal (average) frame rate, frames / s
    declared_frames: int  # from the container header; 0 if unknown
    n_frames: int  # video packets actually present (presentation order)
    time_base: float  # seconds per PTS tick
    pts0: int | None  # PTS of frame 0; None if the stream has no PTS
    pts_step: int | None  # uniform PTS step, None if non-uniform (VFR) or no PTS
    pts: tuple[int, ...] | None  # per-frame PTS, only kept when non-uniform

    def frame_pts(self, index: int) -> int | None:
        """PTS of source frame `index` (None when the stream has no PTS)."""
        if self.pts0 is None:
            return None
        if self.pts_step is not None:
            return self.pts0 + index * self.pts_step
        return self.pts[index] if self.pts is not None and index < len(self.pts) else None

    def to_json(self) -> dict:
        d = dict(self.__dict__)
        d["pts"] = list(self.pts) if self.pts is not None else None
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Probe":
        d = dict(d)
        d["pts"] = tuple(d["pts"]) if d.get("pts") is not None else None
        return cls(**d)


def check_file(path: str) -> None:
    """Raise VideoError for the cheap failures: missing or empty file."""
    if not os.path.isfile(path):
        raise VideoError(f"{path}: video file not found")
    if os.path.getsize(path) == 0:
        raise VideoError(f"{path}: video file is empty (0 bytes)")


def _open(path: str):
    import av

    check_file(path)
    try:
        container = av.open(path)
    except (av.error.FFmpegError, UnicodeDecodeError) as exc:
        raise VideoError(f"{path}: not a readable video ({type(exc).__name__}: {exc}); "
                         f"the file may be truncated or not a video at all") from exc
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path}: contains no video stream")
    return container


def probe(path: str) -> Probe:
    """Demux (no decode) `path` once; raise VideoError on unreadable input."""
    import av

    container = _open(path)
    try:
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        fps = float(rate) if rate else 0.0
        time_base = float(stream.time_base) if stream.time_base else 0.0
        pts: list[int | None] = []
        try:
            for packet in container.demux(stream):
                if packet.size == 0:  # flush packet
                    continue
                pts.append(packet.pts)
        except av.error.FFmpegError:
            pass  # truncated mid-file: keep the packets read so far (reported as lost later)
        width, height = stream.codec_context.width, stream.codec_context.height
        declared = int(stream.frames or 0)
    finally:
        container.close()
    if not pts:
        raise VideoError(f"{path}: video stream has no frames")
    if width <= 0 or height <= 0:
        raise VideoError(f"{path}: video stream has no frame size")
    n = len(pts)
    pts0 = step = None
    kept = None
    if all(p is not None for p in pts) and time_base > 0:
        arr = np.sort(np.asarray(pts, dtype=np.int64))
        if len(np.unique(arr)) == n:
            pts0 = int(arr[0])
            diffs = np.diff(arr)
            if n == 1 or np.all(diffs == diffs[0]):
                step = int(diffs[0]) if n > 1 else 1
            else:
                kept = tuple(int(x) for x in arr)
    if fps <= 0:
        fps = 30.0
    return Probe(path=path, width=width, height=height, fps=fps, declared_frames=declared,
                 n_frames=n, time_base=time_base, pts0=pts0, pts_step=step, pts=kept)


def _interpolate(index: np.ndarray, values: np.ndarray, n: int, step_ms: float) -> np.ndarray:
    """Per-frame values for 0..n-1 from known (index, value) pairs, extrapolating by step_ms."""
    out = np.interp(np.arange(n, dtype=np.float64), index, values)
    lo, hi = index[0], index[-1]
    head = np.arange(n) < lo
    tail = np.arange(n) > hi
    out[head] = values[0] - (lo - np.arange(n)[head]) * step_ms
    out[tail] = values[-1] + (np.arange(n)[tail] - hi) * step_ms
    return out


def read_timestamps_csv(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(frame index, timestamp ms) from a ``frame,timestamp_ms`` CSV; NaN rows dropped."""
    import pandas as pd

    try:
        table = pd.read_csv(path)
    except Exception as exc:  # pandas raises several unrelated types for bad CSV
        raise VideoError(f"{path}: cannot read timestamps CSV ({exc})") from exc
    cols = {c.strip().lower(): c for c in table.columns}
    if CM.COL_TIMESTAMP_MS not in cols:
        raise VideoError(f"{path}: timestamps CSV needs a 'timestamp_ms' column, found {list(table.columns)}")
    ts = pd.to_numeric(table[cols[CM.COL_TIMESTAMP_MS]], errors="coerce").to_numpy(np.float64)
    if CM.COL_FRAME in cols:
        frame = pd.to_numeric(table[cols[CM.COL_FRAME]], errors="coerce").to_numpy(np.float64)
    else:
        frame = np.arange(len(ts), dtype=np.float64)
    ok = np.isfinite(ts) & np.isfinite(frame)
    return frame[ok].astype(np.int64), ts[ok]


def timeline_from_csv(timestamps_csv: str, n_frames: int, fps: float) -> np.ndarray | None:
    """The timestamps.csv branch of `timeline_ms` (None when the CSV holds no usable row)."""
    frame, ts = read_timestamps_csv(timestamps_csv)
    keep = (frame >= 0) & (frame < n_frames)
    frame, ts = frame[keep], ts[keep]
    if len(frame) < 1:
        return None
    order = np.argsort(frame, kind="stable")
    frame, ts = frame[order], ts[order]
    if np.any(np.diff(ts) < 0):
        raise VideoError(f"{timestamps_csv}: timestamps are not non-decreasing in frame order")
    out = _interpolate(frame.astype(np.float64), ts, int(n_frames), 1000.0 / float(fps))
    return out - out[0]


def timeline_ms(pr: Probe, timestamps_csv: str | None = None) -> np.ndarray:
    """(n_frames,) float64 ms per source frame, relative to frame 0, non-decreasing.

    Priority: timestamps.csv, then container PTS, then index / fps.  Holes in
    either are filled by linear interpolation; a non-monotonic CSV is an error
    (naming the file) because no sampling rule can make sense of it.
    """
    n = pr.n_frames
    step_ms = 1000.0 / pr.fps
    if timestamps_csv:
        out = timeline_from_csv(timestamps_csv, n, pr.fps)
        if out is not None:
            return out
    if pr.pts0 is not None:
        if pr.pts_step is not None:
            return np.arange(n, dtype=np.float64) * (pr.pts_step * pr.time_base * 1000.0)
        arr = np.asarray(pr.pts, dtype=np.float64)
        return (arr - arr[0]) * pr.time_base * 1000.0
    return np.arange(n, dtype=np.float64) * step_ms


def sample_indices(ts_ms: np.ndarray, fps: float) -> np.ndarray:
    """(S,) int64 source-frame indices sampled at `fps` from a (N,) ms timeline.

    The sampling rule of the whole project (see module docstring).  Targets
    run from ts[0] to ts[-1] inclusive.
    """
    ts = np.asarray(ts_ms, dtype=np.float64)
    if ts.size == 0:
        return np.zeros(0, dtype=np.int64)
    period = 1000.0 / fps
    count = int(math.floor((ts[-1] - ts[0]) / period + 1e-9)) + 1
    targets = ts[0] + np.arange(count, dtype=np.float64) * period
    right = np.clip(np.searchsorted(ts, targets, side="left"), 0, ts.size - 1)
    left = np.clip(right - 1, 0, ts.size - 1)
    # ties go to the earlier frame: choose right only when strictly nearer (1 us tolerance)
    take_right = (ts[right] - targets) < (targets - ts[left]) - 1e-3
    return np.where(take_right, right, left).astype(np.int64)


def fit_inside(src_wh: Sequence[int], box_wh: Sequence[int]) -> tuple[int, int]:
    """Largest even (W, H) with the source aspect that fits inside box_wh."""
    sw, sh = src_wh
    bw, bh = box_wh
    scale = min(bw / sw, bh / sh)
    # even sizes: chroma-subsampled formats and most encoders need them
    w = min(bw, max(2, int(sw * scale + 1e-6) // 2 * 2))
    h = min(bh, max(2, int(sh * scale + 1e-6) // 2 * 2))
    return w, h


@dataclass
class DecodeStats:
    """Filled while :func:`decode_sampled` runs."""

    decoded: int = 0  # source frames decoded
    corrupt_packets: int = 0  # packets the decoder rejected
    ended_early: bool = False  # the stream stopped before the last wanted frame
    error: str | None = None  # last decoder/demuxer error message


def decode_sampled(path: str, wanted: Sequence[int], sizes: Sequence[tuple[int, int]],
                   start_pts: int | None = None, pts_step: int | None = None,
                   stats: DecodeStats | None = None,
                   every_size: Sequence[bool] | None = None) -> Iterator[tuple[int, list[np.ndarray]]]:
    """Yield (k, [rgb (H, W, 3) uint8 per size]) for each wanted[k] that decodes.

    `every_size` (per wanted frame, optional): where False only the first size is converted
    and the others are None (a tracking series needs the model size at model frames only).

    `wanted` is a non-decreasing list of source frames (repeats allowed);
    `sizes` are (W, H).  `start_pts` is the PTS of source frame wanted[0]
    (used to seek); `pts_step` the uniform PTS step if known (frame index from
    PTS, robust to skipped packets).  Wanted frames that never decode are
    simply not yielded; the caller counts them.
    """
    import av

    stats = stats if stats is not None else DecodeStats()
    if len(wanted) == 0:
        return
    first, last = int(wanted[0]), int(wanted[-1])
    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"  # frame threads: decode is the bottleneck
        base_pts = None  # PTS of source frame `base_index`
        base_index = 0
        if start_pts is not None and first > 0:
            try:
                container.seek(start_pts, stream=stream, backward=True, any_frame=False)
                base_pts, base_index = start_pts, first
            except av.error.FFmpegError:
                container.seek(0, stream=stream)  # unseekable: decode from the start
        counter = None  # index of the next frame when PTS cannot be used
        k = 0
        n_wanted = len(wanted)

        def frames():
            try:
                for packet in container.demux(stream):
                    try:
                        yield from packet.decode()
                    except av.error.InvalidDataError as exc:
                        stats.corrupt_packets += 1
                        stats.error = str(exc)
            except av.error.FFmpegError as exc:  # demuxer gave up: truncated file
                stats.ended_early = True
                stats.error = str(exc)

        for frame in frames():
            if frame.pts is not None and pts_step and base_pts is not None:
                if frame.pts < base_pts:
                    continue  # keyframe run-up before the clip
                index = base_index + int(round((frame.pts - base_pts) / pts_step))
            elif frame.pts is not None and pts_step and base_pts is None:
                base_pts, base_index = frame.pts, 0  # first frame of the stream is frame 0
                index = 0
            else:
                if base_pts is not None and frame.pts is not None and frame.pts < base_pts:
                    continue
                if counter is None:
                    counter = base_index if base_pts is not None else 0
                index = counter
                counter += 1
            stats.decoded += 1
            if index < int(wanted[k]):
                continue
            while k < n_wanted and int(wanted[k]) < index:
                k += 1  # that wanted frame never decoded (corrupt): skip it
            if k >= n_wanted:
                break
            if int(wanted[k]) == index:
                # AREA: the best swscale filter for downscaling, and the fastest here
                end = k
                while end < n_wanted and int(wanted[end]) == index:
                    end += 1  # wanted[k:end] repeat this frame
                full = every_size is None or any(bool(every_size[j]) for j in range(k, end))
                images = [frame.to_ndarray(width=w, height=h, format="rgb24", interpolation="AREA")
                          if full or i == 0 else None for i, (w, h) in enumerate(sizes)]
                while k < n_wanted and int(wanted[k]) == index:
                    yield k, images
                    k += 1
            if k >= n_wanted or index >= last:
                break
        if k < n_wanted:
            stats.ended_early = True
    finally:
        container.close()
