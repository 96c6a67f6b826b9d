"""Cutting a session's sampled timeline into clips (docs/DATA_MODEL.md).

Design note.  Clips are cut in *sampled* frames: a clip holds L =
round(clip_seconds * sample_fps) sampled frames (120 s -> 360 at 3 fps) and
the next clip starts T - 1 = 19 sampled frames before the previous one ends.
With that overlap every T-frame window (ending at sampled index e) lies whole
inside exactly one clip, the first that holds it, so "owned windows" of a clip
are simply all windows inside it: local end indices T-1 .. F-1.  A clip is only
started while it would hold a new window, so the last clip is never a useless
sliver; a session shorter than one window still gets one clip (the `frames`
stage warns about it, `labels` writes no windows).

The clip id is ``<session>_<first source frame, 6 digits>`` and is validated
(``[A-Za-z0-9_.-]+``, no ``..``) because it becomes a store path component.
The identity hashes canonical JSON, never Python reprs.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from pipeline.stage import Clip
from stages.sources.errors import ClipError
from stages.sources.meta import ClipMeta

DEFAULT_CLIP_SECONDS = 120.0
DEFAULT_WINDOW = 20  # T (schemas.labels.WINDOW_LENGTH)
DEFAULT_SAMPLE_FPS = 3.0

_ID_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def validate_id(text: str, what: str = "clip id") -> str:
    """Return `text` if it is a safe id, else raise ClipError."""
    if not text or not _ID_RE.match(text) or ".." in text:
        raise ClipError(f"invalid {what} {text!r}: must match [A-Za-z0-9_.-]+ and not contain '..'")
    return text


def sanitize_id(text: str) -> str:
    """Map any file stem onto the id alphabet (spaces and odd characters -> '_')."""
    out = re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("._-")
    out = re.sub(r"\.{2,}", ".", out)
    return out or "video"


@dataclass(frozen=True)
class ClipSpan:
    """Sampled-index range [start, end) of one clip within its session."""

    start: int
    end: int


def cut(n_sampled: int, clip_len: int, window: int = DEFAULT_WINDOW) -> list[ClipSpan]:
    """Clip spans over a session of n_sampled sampled frames (see module note)."""
    if window < 1:
        raise ClipError(f"window must be >= 1, got {window}")
    if clip_len < window:
        raise ClipError(f"clip length ({clip_len} sampled frames) is shorter than one window ({window})")
    if n_sampled <= 0:
        return []
    stride = clip_len - (window - 1)
    spans = [ClipSpan(0, min(clip_len, n_sampled))]
    while spans[-1].end < n_sampled:
        start = spans[-1].start + stride
        spans.append(ClipSpan(start, min(start + clip_len, n_sampled)))
    return spans


LABELS_FACET = "labels"  # stages read it as pipeline.stage.source_facet(LABELS_FACET)


def clip_length(clip_seconds: float, sample_fps: float) -> int:
    return int(round(clip_seconds * sample_fps))


def identity(parts: Mapping[str, Any]) -> str:
    """sha256 of canonical JSON of the identity parts."""
    blob = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def session_clips(*, source: str, session: str, split: str, sampled: np.ndarray, sampled_ms: np.ndarray,
                  clip_seconds: float, sample_fps: float, window: int,
                  base_meta: ClipMeta, identity_parts: Mapping[str, Any],
                  label_parts: Mapping[str, Any] | None = None, frame_pts=None) -> list[Clip]:
    """Clips of one session.

    sampled: (S,) int64 source frames chosen by video.sample_indices;
    sampled_ms: (S,) float64 their timestamps (ms from the first frame).
    base_meta: the session's record; each clip's meta is it with the clip's cut filled in.
    frame_pts(index) -> PTS of a source frame (for seeking) or None.
    identity_parts: what the media depends on (video, timing, sampling); label_parts: what
    only the labels depend on (annotation files, event maps).  They give the clip's media
    identity and its "labels" facet, so a label edit never re-keys the perception caches.
    """
    validate_id(session, "session id")
    spans = cut(len(sampled), clip_length(clip_seconds, sample_fps), window)
    if not spans:  # no frame at all: one clip that reports the problem
        spans = [ClipSpan(0, 0)]
    clips = []
    seen = set()
    for i, span in enumerate(spans):
        frames = [int(x) for x in sampled[span.start:span.end]]
        times = [int(round(float(x))) for x in sampled_ms[span.start:span.end]]
        ahead = slice(span.end, min(span.end + window, len(sampled)))
        start_frame = frames[0] if frames else 0
        clip_id = validate_id(f"{session}_{start_frame:06d}")
        if clip_id in seen:
            raise ClipError(f"session {session}: two clips start at source frame {start_frame}")
        seen.add(clip_id)
        meta = base_meta.replace(
            session=session,
            start_frame=start_frame,
            end_frame=(frames[-1] + 1) if frames else 0,
            first_sampled_index=span.start,
            n_sampled=len(frames),
            sampled_source_frames=tuple(frames),
            sampled_timestamps_ms=tuple(times),
            lookahead_source_frames=tuple(int(x) for x in sampled[ahead]),
            lookahead_timestamps_ms=tuple(int(round(float(x))) for x in sampled_ms[ahead]),
            sample_fps=float(sample_fps),
            window=int(window),
            clip_index=i,
            last_clip=(i == len(spans) - 1),
            start_pts=frame_pts(start_frame) if (frame_pts and frames) else None,
        )
        ident = identity({**identity_parts, "span": [span.start, span.end],
                          "frames": [start_frame, meta.end_frame]})
        clips.append(Clip(clip_id=clip_id, session=session, source=source, split=split,
                          identity=ident, meta=meta, facets=label_facets(ident, split, label_parts)))
    return clips


def label_facets(media_identity: str, split: str, label_parts: Mapping[str, Any] | None) -> dict[str, str]:
    """The "labels" facet: the media (timing) plus the annotations and the split."""
    return {LABELS_FACET: identity({"media": media_identity, "split": split, **(label_parts or {})})}


def error_clip(*, source: str, session: str, split: str, message: str,
               base_meta: ClipMeta, identity_parts: Mapping[str, Any],
               label_parts: Mapping[str, Any] | None = None) -> Clip:
    """A clip standing for a session whose video could not be listed.

    Listing must not fail for one bad file (other clips go on), so the error is
    carried in its meta's ``error`` and raised by the stages, which the orchestration
    records per clip.
    """
    clip_id = validate_id(f"{session}_{0:06d}")
    meta = base_meta.replace(session=session, error=message)
    ident = identity({**identity_parts, "error": message})
    return Clip(clip_id=clip_id, session=session, source=source, split=split,
                identity=ident, meta=meta, facets=label_facets(ident, split, label_parts))


def check_meta(clip: Clip) -> None:
    """Raise the listing-time error of a clip, if any (called first by every stage)."""
    err = clip.meta.error
    if err:
        raise ClipError(f"clip {clip.clip_id}: {err}")


def check_sampling(clip: Clip, fps: float, window: int | None = None, stage: str = "") -> None:
    """The stage's sampling params must match what the source cut the clip with."""
    src = float(clip.meta.sample_fps)
    if abs(float(fps) - src) > 1e-9:
        raise ClipError(f"clip {clip.clip_id}: stage {stage} samples at {fps} fps but source "
                        f"{clip.source!r} cut its clips at sample_fps={src}; set the source's "
                        f"`sample_fps` to {fps} (clips and ids depend on it)")
    if window is not None and int(clip.meta.window) != int(window):
        raise ClipError(f"clip {clip.clip_id}: stage {stage} window={window} but source "
                        f"{clip.source!r} overlaps clips for window={clip.meta.window}; "
                        f"set the source's `window` to {window}")


def as_tuple(value: Sequence | None) -> tuple | None:
    return tuple(value) if value is not None else None
