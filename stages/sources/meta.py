"""What a clip carries for the stages (``Clip.meta``), one typed record per source kind.

The source builds the record when it lists the clips; the stages only read it.  Every field is
a plain value (str, int, float, bool, None or tuples of them), so a record pickles to Dask
workers and compares by value.

- :class:`ClipMeta`: what every source knows of a clip: its session, its video and how it was
  sampled and cut (docs/DATA_MODEL.md).
- :class:`ReleaseClipMeta` (kinds ``hdd`` and ``synth``): a session of an HDD-style release
  (schemas/hdd_layout.py) with its event annotations, CAN table, calibration and, for SynthHDD,
  its ground truth.
- :class:`VideosClipMeta` (kind ``videos``): a video of a plain folder, optionally labelled by
  a table (schemas/video_labels.py).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from schemas import hdd_layout as HL

EventMap = tuple[tuple[int, str], ...]  # raw event id -> name, in id order


@dataclass(frozen=True)
class ClipMeta:
    """A clip of any source.  Frames are source-video frames; ``sampled_*`` are the clip's
    sampled frames and ``lookahead_*`` the up to T sampled frames after its end (labels look
    ahead of a window's last frame)."""

    kind: str                                   # the source kind
    session: str
    session_dir: str | None = None
    video: str | None = None
    timestamps: str | None = None               # hdd_layout.TIMESTAMPS_FILE of the session, if any
    calibration: str | None = None              # hdd_layout.CALIBRATION_FILE of the session, if any
    error: str | None = None                    # why the session could not be listed (an error clip)
    # the probed video
    source_fps: float | None = None
    source_size: tuple[int, int] | None = None  # (W, H)
    n_frames: int = 0                           # decodable frames
    declared_frames: int = 0                    # frames the container declares
    pts_step: int | None = None
    # how the clip was cut from the session's sampled timeline
    start_frame: int = 0
    end_frame: int = 0                          # one past the last sampled source frame
    first_sampled_index: int = 0                # within the session
    n_sampled: int = 0
    sampled_source_frames: tuple[int, ...] = ()
    sampled_timestamps_ms: tuple[int, ...] = ()
    lookahead_source_frames: tuple[int, ...] = ()
    lookahead_timestamps_ms: tuple[int, ...] = ()
    sample_fps: float = 3.0
    window: int = 20
    clip_index: int = 0
    last_clip: bool = True
    start_pts: int | None = None
    ground_truth_dir: str | None = None         # SynthHDD ground_truth/<session>/ (schemas/synth.py)

    def sampled_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(F,) int64 source frames and (F,) int64 timestamps ms of the clip's sampled frames."""
        return (np.asarray(self.sampled_source_frames, dtype=np.int64),
                np.asarray(self.sampled_timestamps_ms, dtype=np.int64))

    def replace(self, **changes: Any) -> "ClipMeta":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class ReleaseClipMeta(ClipMeta):
    """A session of an HDD-style release (kinds ``hdd`` and ``synth``)."""

    can: str | None = None                      # hdd_layout.CAN_FILE of the session, if any
    events: str | None = None                   # the release's events table
    eaf: str | None = None                      # the session's ELAN file
    risk_boxes: str | None = None               # the release's risk-boxes table
    counterfactual: str | None = None           # SynthHDD counterfactual table of the session
    trust_pickle: bool = False                  # the user allowed pickled annotation tables
    goal_events: EventMap = ()
    cause_events: EventMap = ()
    stimulus_events: EventMap = ()
    event_fps: float = 30.0                     # the frame rate of the events' frame numbers

    def event_maps(self) -> dict[str, dict[int, str]]:
        """{layer (hdd_layout.LAYER_*): {raw event id: name}}."""
        return {HL.LAYER_GOAL: dict(self.goal_events), HL.LAYER_CAUSE: dict(self.cause_events),
                HL.LAYER_STIMULUS: dict(self.stimulus_events)}


@dataclass(frozen=True)
class VideosClipMeta(ClipMeta):
    """A video of a plain folder (kind ``videos``)."""

    labels: str | None = None                   # the labels table, if it labels this video
    label_keys: tuple[str, ...] = ()            # the names the table may use for this video


def event_map(mapping: Mapping[int, str]) -> EventMap:
    """A {raw id: name} mapping as a record field."""
    return tuple(sorted((int(k), str(v)) for k, v in mapping.items()))
