"""`frames` artifact: sampled RGB at perception and model size, plus the frame index.

Zarr arrays (one artifact = one clip; axis 0 = sampled frame index within the clip):
  RGB_PERCEPTION  (F, Hp, Wp, 3) uint8   perception size (default 640x360, aspect kept)
  RGB_MODEL       (F, 224, 224, 3) uint8 model size
  RGB_TRACK       (F', Hp, Wp, 3) uint8  only with the frames param ``track_fps``: the
                  tracking series at perception size, F' = (F - 1) * m + 1 frames, where
                  m = ATTR_TRACK_STEP = track_step(fps, track_fps); the model's frame k
                  is tracking frame k * m, and between model frames a and b the
                  series holds source frames a + round(j (b - a) / m), j = 1..m-1
Group attrs: ATTR_* keys below.
Parquet table INDEX_TABLE with INDEX_COLUMNS; TRACK_INDEX_TABLE (with RGB_TRACK):
  track_idx int32 0..F'-1, source_frame int64, timestamp_ms int64 (interpolated
  between the model frames' timestamps), sampled_idx int32 (the model frame, or
  NOT_SAMPLED), decoded bool.
"""
from __future__ import annotations

from schemas import common as CM

SCHEMA_VERSION = "1"

RGB_PERCEPTION = "rgb_perception"
RGB_MODEL = "rgb_model"
WINDOW_CHUNK = 20  # frames per chunk along axis 0: one T=20 window touches at most 2 chunks

INDEX_TABLE = "index"
COL_SAMPLED_IDX = "sampled_idx"      # int32, 0..F-1 within the clip
COL_SESSION_IDX = "session_idx"      # int32, sampled index within the session
COL_SOURCE_FRAME = "source_frame"    # int64, frame number in the source video
COL_TIMESTAMP_MS = CM.COL_TIMESTAMP_MS    # int64
INDEX_COLUMNS = (COL_SAMPLED_IDX, COL_SESSION_IDX, COL_SOURCE_FRAME, COL_TIMESTAMP_MS)

ATTR_SOURCE_SIZE = "source_size"          # [W, H] of the source video
ATTR_PERCEPTION_SIZE = "perception_size"  # [W, H]
ATTR_MODEL_SIZE = "model_size"            # [W, H]
ATTR_FPS = "fps"                          # sampling rate
ATTR_LOST_FRAMES = "lost_frames"          # frames that could not be decoded

# added by the frames stage (additive)
COL_DECODED = "decoded"                   # bool, False where the frame could not be decoded (zeros)
ATTR_SOURCE_FPS = "source_fps"            # nominal fps of the source video
ATTR_TRUNCATED_FRAMES = "truncated_frames"  # source frames declared by the container but absent (last clip)
ATTR_CORRUPT_PACKETS = "corrupt_packets"  # packets the decoder rejected in this clip
ATTR_VIDEO = "video"                      # source video path

# the tracking series (frames param track_fps)
RGB_TRACK = "rgb_track"
TRACK_INDEX_TABLE = "track_index"
COL_TRACK_IDX = "track_idx"               # int32, 0..F'-1
NOT_SAMPLED = -1                          # sampled_idx of a tracking frame between two model frames
ATTR_TRACK_STEP = "track_step"            # m: tracking frames per model frame (1 = no series)
ATTR_TRACK_FPS = "track_fps"              # the series' rate, fps * m


def track_step(fps: float, track_fps: float | None) -> int:
    """Tracking frames per model frame for a requested tracking rate: round(track_fps / fps), >= 1."""
    if track_fps is None:
        return 1
    if not track_fps > 0:
        raise ValueError(f"track_fps must be > 0, got {track_fps}")
    return max(1, int(round(float(track_fps) / float(fps))))
