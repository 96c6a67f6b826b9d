"""The Test2 sets on a hand-written session timeline."""
import numpy as np
import pytest

from stages.metrics.test2_sets import select_test2

NAN = (np.nan,) * 4
BOX = (1, 2, 3, 4)


def _session():
    """12 sampled frames.  Event 100 covers frames 1..7: object 5 carries the box at 1, 2, 3,
    object 6 at 4, 5, then object 5 again at 6; frame 7 has no box.  Event 900 covers
    9..10 with unknown identity (-1); frame 11 is a Go frame whose cause/box still say
    congestion (it is in the dense set only).  Frame 8 is a 'sign' stop: never Test2."""
    response = [0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0]
    cause = ["none"] + ["congestion"] * 7 + ["sign"] + ["crossing vehicle"] * 2 + ["congestion"]
    box = [NAN] + [BOX] * 6 + [NAN] + [BOX] * 4
    tid = [-1, 5, 5, 5, 6, 6, 5, -1, 7, -1, -1, -1]
    event = [-1] + [100] * 7 + [800] + [900] * 2 + [-1]
    return np.array(response), np.array(cause), np.array(box, float), np.array(tid), np.array(event)


def test_onset_one_frame_per_event_and_object():
    sets = select_test2(*_session(), mode="onset")
    assert np.flatnonzero(sets["test2"]).tolist() == [1, 4, 9]           # (100, 5), (100, 6), (900, ?)
    # middle of each pair's frames: 5 at 1, 2, 3, 6 -> 3; 6 at 4, 5 -> 5; 900 at 9, 10 -> 10
    assert np.flatnonzero(sets["test2_mid"]).tolist() == [3, 5, 10]
    assert np.flatnonzero(sets["test2_dense"]).tolist() == [1, 2, 3, 4, 5, 6, 9, 10, 11]


def test_frames_without_a_full_window_are_not_candidates():
    sets = select_test2(*_session(), mode="onset", first_window_idx=2)
    assert np.flatnonzero(sets["test2"]).tolist() == [2, 4, 9]  # (100, 5) moves to its first frame >= 2
    assert not sets["test2_dense"][:2].any()


def test_annotated_mode_keeps_every_stop_frame_with_a_box():
    sets = select_test2(*_session(), mode="annotated")
    assert np.flatnonzero(sets["test2"]).tolist() == [1, 2, 3, 4, 5, 6, 9, 10]
    assert (sets["test2_mid"] == sets["test2"]).all()
    with pytest.raises(ValueError, match="test2 mode"):
        select_test2(*_session(), mode="dense")
