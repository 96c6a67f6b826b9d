"""The in-memory cores behind write_session, simulate and _draw_boxes, called directly."""
from __future__ import annotations

import math

import numpy as np

from schemas import hdd_layout as HL
from schemas import synth as SY
from stages.synth import SynthParams, session_infos
from stages.synth import camera as C
from stages.synth import planner as P
from stages.synth import render as R
from stages.synth.paths import Path
from stages.synth.session import session_tables


def test_session_tables_are_the_schema_tables_at_the_frame_times():
    # 20 s of session 0 of seed 3: a stop with a visible risk object, and two goals
    params = SynthParams(sessions=1, seed=3, size=(64, 36), fps=5.0, duration=20.0, counterfactual=False, workers=1)
    t = session_tables(session_infos(params)[0], params)
    assert list(t.ego.columns) == list(SY.EGO_COLUMNS)
    assert list(t.agents.columns) == list(SY.AGENT_COLUMNS)
    assert list(t.can.columns) == list(SY.CAN_COLUMNS)
    assert list(t.timestamps.columns) == list(HL.TIMESTAMPS_COLUMNS)
    assert t.n_frames == 100  # 20 s at 5 fps
    assert t.ego[SY.COL_FRAME].tolist() == list(range(100))
    assert t.ego[SY.COL_TIMESTAMP_MS].tolist() == [200 * i for i in range(100)]
    frames = t.agents[SY.COL_FRAME]
    assert frames.between(0, 99).all() and frames.is_monotonic_increasing
    # event rows (session, layer, id, start_ms, end_ms) lie inside the video; causes inside a stimulus
    layers = [row[1] for row in t.events]
    assert HL.LAYER_STIMULUS in layers and HL.LAYER_GOAL in layers
    assert all(0 <= row[3] <= row[4] <= 20000 for row in t.events)
    stimuli = [row[3:] for row in t.events if row[1] == HL.LAYER_STIMULUS]
    for row in t.events:
        if row[1] == HL.LAYER_CAUSE:
            assert any(a <= row[3] and row[4] <= b for a, b in stimuli)
    # risk rows (session, frame, x1, y1, x2, y2, cause, track): proper boxes on frames of a stimulus
    assert t.risk_boxes
    for _, f, x1, y1, x2, y2, _, _ in t.risk_boxes:
        assert x1 < x2 and y1 < y2 and any(a <= 200 * f <= b for a, b in stimuli)


def test_step_decision_stops_the_ego_behind_a_stopped_lead():
    n = 300
    route = P.Route(Path.from_points(np.array([[0.0, 0.0], [300.0, 0.0]])))
    lead_x, lead_half_length = 50.0, 2.3
    lead = P.AgentArrays(xy=np.tile([lead_x, 0.0], (1, n, 1)), yaw=np.zeros((1, n)), speed=np.zeros((1, n)),
                         present=np.ones((1, n), bool), half=np.array([[lead_half_length, 0.9]]),
                         iid=np.array([7]), is_person=np.array([False]), parked=np.array([False]))
    su, _ = P._sim_setup(route, lead, frozenset())
    s, v, yielding, kind, agent = 0.0, 8.0, set(), 0, -1
    for k in range(n):
        acc, kind, agent, yielding = P._step_decision(route, None, su, k, s, v, {}, yielding)
        s, v = P._integrate(s, v, acc, route.path.length - 0.01)
        assert v >= 0.0
    gap = (lead_x - lead_half_length) - (s + P.EGO_LENGTH / 2)  # ego front to lead rear
    assert v < 0.05 and 0.5 < gap < 4.0
    assert (P.KIND_CODES[kind], agent) == ("lead", 7)


def test_box_ahead_is_projected_and_z_buffered_at_its_distance():
    w, h = 160, 90
    K = C.intrinsics(w, h, 80.0)
    pose = C.Pose(np.array([0.0, 0.0, 1.0]), C.rotation_world_to_cam(0.0, 0.0, 0.0))  # level, looking along +x
    # a 2 m cube whose near face is 9 m ahead of the camera, and one behind the camera
    boxes = R.BoxSet(center=np.array([[10.0, 0.0, 1.0], [-10.0, 0.0, 1.0]]), half=np.ones((2, 3)),
                     yaw=np.zeros(2), colour=np.full((2, 3), 100, np.uint8), label=np.array([3, 4], np.uint8),
                     inst=np.array([5, 6], np.int32), lamp=np.full(2, -1, np.int32))
    p = R._project_boxes(K, (w, h), pose, boxes)
    assert p.keep.tolist() == [0]
    assert p.facing[0].sum() == 1  # head-on: only the near face looks at the camera
    invz = np.zeros((h, w), np.float32)
    sem, inst = np.zeros((h, w), np.uint8), np.zeros((h, w), np.int32)
    R._zbuffer_faces(K, (w, h), pose, boxes, p, None, invz, sem, inst)
    cy, cx = int(K[1, 2]), int(K[0, 2])
    assert inst[cy, cx] == 5 and sem[cy, cx] == 3
    assert math.isclose(1.0 / invz[cy, cx], 9.0, rel_tol=1e-4)
    assert not (inst == 6).any()
