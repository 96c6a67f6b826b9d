"""The `frames` stage: decode once, sample by timestamps, resize, write Zarr.

Design note.  The clip's sampled source frames come from its meta (the source
computed them with the shared rule in stages/sources/video.py, so `labels`
sees exactly the same frames without decoding).  The video is streamed with
PyAV from a seek to the clip's first frame; only sampled frames are converted,
straight to the two output sizes by swscale, into a buffer of one Zarr chunk
(WINDOW_CHUNK frames) that is flushed as soon as it is full, so memory is
bounded by two chunk buffers whatever the session length.

Sizes: perception size is a bounding box; the source aspect is kept (fit
inside, even sizes: 1280x720 -> 640x360, 640x480 -> 480x360) and the real size
is recorded in ATTR_PERCEPTION_SIZE.  Model size is exact (224x224, squashed,
as the paper's I3D input).

Damage is isolated to the clip and reported: frames that could not be decoded
stay zero, are flagged ``decoded = False`` in the index and counted in
ATTR_LOST_FRAMES, with a warning naming the file; a clip where nothing decodes
raises.  A clip shorter than one window is written with a warning (it owns no
window).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from pipeline.stage import SOURCE, Stage, StageContext
from schemas import frames as FR
from schemas.labels import WINDOW_LENGTH
from stages.sources import clips as C
from stages.sources import video as V
from stages.sources.errors import VideoError


@dataclass(frozen=True)
class FramesParams:
    fps: float = 3.0  # sampling rate; must equal the source's sample_fps
    perception_size: tuple[int, int] = (640, 360)  # (W, H) bounding box, aspect kept
    model_size: tuple[int, int] = (224, 224)  # (W, H) exact
    # also write the tracking series at about this rate (a whole multiple of fps; None = none)
    track_fps: float | None = None


INDEX_SCHEMA = pa.schema([
    (FR.COL_SAMPLED_IDX, pa.int32()), (FR.COL_SESSION_IDX, pa.int32()),
    (FR.COL_SOURCE_FRAME, pa.int64()), (FR.COL_TIMESTAMP_MS, pa.int64()), (FR.COL_DECODED, pa.bool_()),
], metadata={"schema_version": FR.SCHEMA_VERSION})


class _ChunkWriter:
    """Fills a zarr array (F, H, W, 3) one WINDOW_CHUNK-frame chunk at a time.

    Two chunk buffers: while one is compressed and written by the `pool`
    thread (Blosc releases the GIL), decoding fills the other, so encode and
    decode overlap on two cores; memory stays at two chunks per array.
    """

    def __init__(self, array, n: int, h: int, w: int, pool, chunk: int = FR.WINDOW_CHUNK):
        self.array, self.n, self.pool, self.size = array, n, pool, chunk
        self.bufs = [np.zeros((chunk, h, w, 3), np.uint8) for _ in range(2)]  # 2 chunks
        self.pending = [None, None]  # future writing bufs[i]
        self.chunk = 0

    @property
    def buf(self) -> np.ndarray:
        return self.bufs[self.chunk % 2]

    def put(self, k: int, image: np.ndarray) -> None:
        while k >= (self.chunk + 1) * self.size:
            self.flush()
        self.buf[k - self.chunk * self.size] = image

    def _write(self, lo: int, hi: int, buf: np.ndarray) -> None:
        self.array[lo:hi] = buf[:hi - lo]
        buf[:] = 0  # undecoded frames of the next use stay zero

    def flush(self) -> None:
        lo = self.chunk * self.size
        hi = min(lo + self.size, self.n)
        i = self.chunk % 2
        if hi > lo:
            self.pending[i] = self.pool.submit(self._write, lo, hi, self.bufs[i])
        self.chunk += 1
        nxt = self.pending[self.chunk % 2]
        if nxt is not None:  # the buffer we are about to fill must be written out first
            nxt.result()
            self.pending[self.chunk % 2] = None

    def close(self) -> None:
        while self.chunk * self.size < self.n:
            self.flush()
        for f in self.pending:
            if f is not None:
                f.result()


TRACK_INDEX_SCHEMA = pa.schema([
    (FR.COL_TRACK_IDX, pa.int32()), (FR.COL_SOURCE_FRAME, pa.int64()), (FR.COL_TIMESTAMP_MS, pa.int64()),
    (FR.COL_SAMPLED_IDX, pa.int32()), (FR.COL_DECODED, pa.bool_()),
], metadata={"schema_version": FR.SCHEMA_VERSION})


def tracking_series(wanted: np.ndarray, times: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F',) source frames, (F',) ms and (F',) sampled index (NOT_SAMPLED between) of the tracking
    series: the model frames with step - 1 frames spread evenly between each consecutive pair."""
    wanted, times = np.asarray(wanted, np.int64), np.asarray(times, np.int64)
    if step <= 1 or len(wanted) < 2:
        return wanted, times, np.arange(len(wanted), dtype=np.int32)
    j = np.arange(step) / step  # (m,) fractions of the way from a to b
    a, b = wanted[:-1, None], wanted[1:, None]
    ta, tb = times[:-1, None], times[1:, None]
    frames = np.r_[np.rint(a + j * (b - a)).astype(np.int64).ravel(), wanted[-1:]]
    ms = np.r_[np.rint(ta + j * (tb - ta)).astype(np.int64).ravel(), times[-1:]]
    sampled = np.full(len(frames), FR.NOT_SAMPLED, np.int32)
    sampled[::step] = np.arange(len(wanted), dtype=np.int32)
    return frames, ms, sampled


def run(ctx: StageContext) -> dict:
    clip, p = ctx.clip, ctx.params
    C.check_meta(clip)
    C.check_sampling(clip, p.fps, stage="frames")
    meta = clip.meta
    video = meta.video
    wanted, times = meta.sampled_arrays()  # (F,) source frames, (F,) ms
    n = len(wanted)
    sw, sh = (int(x) for x in meta.source_size)
    pw, ph = V.fit_inside((sw, sh), p.perception_size)
    mw, mh = (int(x) for x in p.model_size)
    rgb_p = ctx.out.create_array(FR.RGB_PERCEPTION, (n, ph, pw, 3), "uint8", (FR.WINDOW_CHUNK, ph, pw, 3))
    rgb_m = ctx.out.create_array(FR.RGB_MODEL, (n, mh, mw, 3), "uint8", (FR.WINDOW_CHUNK, mh, mw, 3))
    step = FR.track_step(p.fps, p.track_fps)
    series, series_ms, series_sampled = tracking_series(wanted, times, step)
    n_series = len(series)
    decoded = np.zeros(n, bool)
    series_decoded = np.zeros(n_series, bool)
    stats = V.DecodeStats()
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="frames-zarr") as pool:
        out_p, out_m = _ChunkWriter(rgb_p, n, ph, pw, pool), _ChunkWriter(rgb_m, n, mh, mw, pool)
        out_t = None
        if step > 1:
            chunk = FR.WINDOW_CHUNK * step
            rgb_t = ctx.out.create_array(FR.RGB_TRACK, (n_series, ph, pw, 3), "uint8", (chunk, ph, pw, 3))
            out_t = _ChunkWriter(rgb_t, n_series, ph, pw, pool, chunk)
        # one decode pass over the tracking series (the model frames are every step-th of it)
        for k, (img_p, img_m) in V.decode_sampled(video, series, [(pw, ph), (mw, mh)],
                                                  start_pts=meta.start_pts,
                                                  pts_step=meta.pts_step, stats=stats,
                                                  every_size=series_sampled != FR.NOT_SAMPLED):
            series_decoded[k] = True
            if out_t is not None:
                out_t.put(k, img_p)  # (ph, pw, 3) uint8
            if k % step == 0:
                out_p.put(k // step, img_p)  # (ph, pw, 3) uint8
                out_m.put(k // step, img_m)  # (mh, mw, 3) uint8
                decoded[k // step] = True
        out_p.close()
        out_m.close()
        if out_t is not None:
            out_t.close()
    lost = int(n - decoded.sum())
    if n and not decoded.any():
        raise VideoError(f"{video}: clip {clip.clip_id}: none of its {n} sampled frames could be decoded"
                         + (f" ({stats.error})" if stats.error else ""))
    truncated = 0
    if meta.last_clip and meta.declared_frames > meta.n_frames:
        truncated = int(meta.declared_frames - meta.n_frames)
        ctx.log.warning("%s: truncated file: the container declares %d frames but only %d are present; "
                        "%d source frames lost at the end", video, meta.declared_frames, meta.n_frames,
                        truncated)
    if lost:
        first_bad = int(np.argmin(decoded)) if not decoded.all() else n
        ctx.log.warning("%s: clip %s: %d of %d sampled frames could not be decoded (first at sampled "
                        "index %d, source frame %d; %d corrupt packets%s); they are zero and flagged "
                        "decoded=False", video, clip.clip_id, lost, n, first_bad, int(wanted[first_bad]),
                        stats.corrupt_packets, f"; {stats.error}" if stats.error else "")
    if n < WINDOW_LENGTH:
        ctx.log.warning("%s: clip %s has only %d sampled frames, shorter than one %d-frame window; "
                        "it has no windows", video, clip.clip_id, n, WINDOW_LENGTH)
    first = int(meta.first_sampled_index)
    index = pa.table({
        FR.COL_SAMPLED_IDX: pa.array(np.arange(n, dtype=np.int32)),
        FR.COL_SESSION_IDX: pa.array(np.arange(first, first + n, dtype=np.int32)),
        FR.COL_SOURCE_FRAME: pa.array(wanted.astype(np.int64)),
        FR.COL_TIMESTAMP_MS: pa.array(times.astype(np.int64)),
        FR.COL_DECODED: pa.array(decoded),
    }, schema=INDEX_SCHEMA)
    ctx.out.write_table(FR.INDEX_TABLE, index, schema=INDEX_SCHEMA)
    if step > 1:
        ctx.out.write_table(FR.TRACK_INDEX_TABLE, pa.table({
            FR.COL_TRACK_IDX: pa.array(np.arange(n_series, dtype=np.int32)),
            FR.COL_SOURCE_FRAME: pa.array(series), FR.COL_TIMESTAMP_MS: pa.array(series_ms),
            FR.COL_SAMPLED_IDX: pa.array(series_sampled), FR.COL_DECODED: pa.array(series_decoded),
        }, schema=TRACK_INDEX_SCHEMA), schema=TRACK_INDEX_SCHEMA)
    ctx.out.set_attrs(**{
        FR.ATTR_TRACK_STEP: step, FR.ATTR_TRACK_FPS: float(p.fps) * step,
        FR.ATTR_SOURCE_SIZE: [sw, sh], FR.ATTR_PERCEPTION_SIZE: [pw, ph], FR.ATTR_MODEL_SIZE: [mw, mh],
        FR.ATTR_FPS: float(p.fps), FR.ATTR_LOST_FRAMES: lost, FR.ATTR_SOURCE_FPS: float(meta.source_fps),
        FR.ATTR_TRUNCATED_FRAMES: truncated, FR.ATTR_CORRUPT_PACKETS: int(stats.corrupt_packets),
        FR.ATTR_VIDEO: video,
    })
    return {"frames": n, "lost_frames": lost, "truncated_frames": truncated}


STAGE = Stage(name="frames", run=run, version="1", inputs=(SOURCE,), params=FramesParams,
              schema_version=FR.SCHEMA_VERSION,
              description="sampled RGB at perception and model size + frame index")
