"""Which frames the DROID benchmark evaluates: the Test2 sets (paper §3, Table 1; docs/METRICS.md).

The paper's Test2 is 630 frames = 630 different risk objects, every one a Stop
frame of one of the four Cause scenarios.  A dense set (every frame of every
Stop interval) repeats the same risk object of the same event many times over,
so its frames are not independent and its size says nothing about how many
events were seen.  The sets, all over frames that can end a full window:

- ``eligible``: a Test2 cause (hdd_layout.TEST2_CAUSES) and a finite risk box;
- ``test2_dense``: every eligible frame (the set evaluated before this module);
- ``test2``: one frame per (Stop event, risk object), response Stop.  Mode
  ``onset`` (sources whose risk boxes are dense, SynthHDD): the first frame of
  the event at which that object carries the risk box -- braking onset, before
  the ego has slowed, so the decision has to come from the scene.  The frame is
  pinned by the annotations alone, never by perception or results, so every
  detector and method is scored on the same frames.  Mode ``annotated`` (HDD,
  whose risk boxes are sparse annotations, one per risk object): every eligible
  Stop frame;
- ``test2_mid``: the same (event, risk object) pairs at the middle of the frames
  where the object carries the box (the later of the two middle frames when
  their number is even); in ``annotated`` mode it equals ``test2``.

A risk object is its ``risk_track_id``; where the source does not know the
identity (-1), all of an event's boxes count as one object.  Frames outside
any Stop/Deviate event (``event_id`` -1) are never in ``test2``/``test2_mid``.

Everything is a pure function of one session's per-sampled-frame labels in
time order, so the `labels` stage and `pipeline synth --stats` share it and
count the same frames.
"""
from __future__ import annotations

import numpy as np

from schemas.hdd_layout import TEST2_CAUSES
from schemas.labels import NO_EVENT, RESPONSE_STOP

MODES = ("onset", "annotated")


def eligible_frames(cause: np.ndarray, box: np.ndarray, first_window_idx: int = 0) -> np.ndarray:
    """(F,) bool: a Test2 cause, a finite risk box, and a full window can end here."""
    cause = np.asarray(cause).astype(str)
    box = np.asarray(box, dtype=np.float64).reshape(len(cause), 4)
    ok = np.isin(cause, TEST2_CAUSES) & np.all(np.isfinite(box), axis=1)
    ok[:max(0, int(first_window_idx))] = False
    return ok


def select_test2(response: np.ndarray, cause: np.ndarray, box: np.ndarray, risk_track_id: np.ndarray,
                 event_id: np.ndarray, mode: str = "onset", first_window_idx: int = 0) -> dict[str, np.ndarray]:
    """The three Test2 sets of one session's sampled frames (time order) -> name -> (F,) bool.

    response (F,) int (1 = Stop), cause (F,) str, box (F, 4) risk box (NaN = none),
    risk_track_id (F,) int (-1 = unknown identity), event_id (F,) int (-1 = no event);
    ``first_window_idx``: the first frame index at which a full window ends (T - 1).
    """
    if mode not in MODES:
        raise ValueError(f"test2 mode must be one of {MODES}, got {mode!r}")
    response = np.asarray(response).reshape(-1)
    n = len(response)
    dense = eligible_frames(cause, box, first_window_idx)
    candidate = dense & (response == RESPONSE_STOP) & (np.asarray(event_id) != NO_EVENT)
    first = np.zeros(n, bool)
    mid = np.zeros(n, bool)
    if mode == "annotated":
        return {"test2": candidate.copy(), "test2_mid": candidate.copy(), "test2_dense": dense}
    idx = np.flatnonzero(candidate)
    if len(idx):
        keys = np.stack([np.asarray(event_id)[idx], np.asarray(risk_track_id)[idx]], axis=1)
        _, group = np.unique(keys, axis=0, return_inverse=True)
        group = group.reshape(-1)
        for g in range(int(group.max()) + 1):
            members = idx[group == g]  # ascending: idx is
            first[members[0]] = True
            mid[members[len(members) // 2]] = True
    return {"test2": first, "test2_mid": mid, "test2_dense": dense}
