"""Write one SynthHDD session: video, CAN, calibration, ground truth, and its label rows.

Design note
-----------
Order of work for a session: session_tables builds it in memory -- the plan
(route, agents, final ego trace), everything resampled from the 0.1 s
simulation to the video frame times, the Scene the truth reader also uses,
events, risk boxes and the counterfactual table -- and write_session_tables
writes the tables and renders the video through that Scene.  Label rows
(events, risk boxes) are returned to the release writer, which concatenates
sessions into the release-wide annotation tables.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from schemas import hdd_layout as HL
from schemas import synth as SY
from stages.synth import counterfactual as CF
from stages.synth import events as EVT
from stages.synth import scenarios as SCN
from stages.synth.agents import DT
from stages.synth.camera import intrinsics
from stages.synth.planner import KIND_CODES, AgentArrays, deviation_offsets
from stages.synth.render import Photometric
from stages.synth.scene import Camera, Scene

GOAL_IDS = {"right turn": 0, "intersection passing": 1, "left lane change": 3, "right lane change": 5,
            "left turn": 7, "crosswalk passing": 8}
CAUSE_IDS = {v: k for k, v in HL.DEFAULT_CAUSE_EVENTS.items()}
STIMULUS_IDS = {"stop": 85, "deviate": 88}
RISK_MIN_VISIBLE = 0.1
RISK_MIN_AREA = 25.0  # source px^2


def write_parquet(df: pd.DataFrame, path: str) -> None:
    """Deterministic Parquet: no pandas/index metadata, fixed writer settings."""
    table = pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata(None)
    pq.write_table(table, path, compression="zstd", use_dictionary=False, write_statistics=False)


@dataclass
class SessionInfo:
    index: int
    session_id: str    # YYYYMMDDhhmm
    folder: str        # <YYYYMMDD>/<YYYY-MM-DD-hh-mm-ss>_new_0.75
    seed: int


def _interp_angle(a0, a1, w):
    d = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
    return a0 + d * w


def frame_tables(plan: SCN.SessionPlan, fps: float, n_frames: int, rng: np.random.Generator, pitch: float,
                 vibration: float) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Ego table (EGO_COLUMNS) and agents table (AGENT_COLUMNS) at the video frame times."""
    tr = plan.trace
    t = np.arange(n_frames) / fps
    kf = np.clip(t / DT, 0, len(tr.s) - 1)
    k0 = np.floor(kf).astype(int)
    k1 = np.minimum(k0 + 1, len(tr.s) - 1)
    w = kf - k0
    lin = lambda a: a[k0] * (1 - w) + a[k1] * w  # noqa: E731
    yaw = _interp_angle(tr.yaw[k0], tr.yaw[k1], w)
    yaw_all = np.unwrap(tr.yaw)
    yaw_rate = np.gradient(yaw_all, DT)
    steer = np.arctan(2.7 * yaw_rate / np.maximum(tr.v, 0.5))
    # camera jitter: smooth random pitch / roll / bounce, scaled with speed
    def smooth(sigma, corr):
        x = rng.normal(0, 1, n_frames + 40)
        kern = np.exp(-0.5 * (np.arange(-20, 21) / max(corr * fps, 0.5)) ** 2)
        y = np.convolve(x, kern / np.sqrt((kern ** 2).sum()), "same")[20:20 + n_frames]
        return sigma * y
    spd = lin(tr.v)
    amp = vibration * (0.3 + 0.7 * np.clip(spd / 10.0, 0, 1))
    accel = lin(tr.a)
    ego = pd.DataFrame({
        SY.COL_FRAME: np.arange(n_frames, dtype=np.int64),
        SY.COL_TIMESTAMP_MS: np.round(t * 1000).astype(np.int64),
        SY.COL_X: lin(tr.x), SY.COL_Y: lin(tr.y), SY.COL_YAW: yaw,
        SY.COL_SPEED_MPS: spd, SY.COL_ACCEL_MPS2: accel,
        SY.COL_BRAKE: np.clip(-accel / 6.0, 0, 1),
        SY.COL_STEERING_RAD: lin(steer), SY.COL_YAW_RATE_RPS: lin(yaw_rate),
        # braking pitches the nose down a little
        SY.COL_CAM_PITCH_RAD: pitch + amp * smooth(0.0025, 0.15) + 0.002 * vibration * np.clip(-accel, 0, 4) / 4,
        SY.COL_CAM_ROLL_RAD: amp * smooth(0.002, 0.2),
        SY.COL_CAM_DZ_M: amp * smooth(0.008, 0.1),
        SY.COL_EXPOSURE: 1.0 + smooth(0.03, 2.0),  # slow auto-exposure drift
    })
    rows = []
    for a in plan.agents:
        st = a.states()
        pres = st["present"][k0] & st["present"][k1]
        if not pres.any():
            continue
        f = np.nonzero(pres)[0]
        xy = st["xy"][k0[f]] * (1 - w[f, None]) + st["xy"][k1[f]] * w[f, None]
        ya = _interp_angle(st["yaw"][k0[f]], st["yaw"][k1[f]], w[f])  # not a column: a states() key
        sp = st["speed"][k0[f]] * (1 - w[f]) + st["speed"][k1[f]] * w[f]
        rows.append(pd.DataFrame({
            SY.COL_FRAME: f.astype(np.int64), SY.COL_INSTANCE_ID: np.int64(a.iid), SY.COL_CLASS: a.cls,
            SY.COL_X: xy[:, 0], SY.COL_Y: xy[:, 1], SY.COL_Z: np.full(len(f), a.height / 2), SY.COL_YAW: ya,
            SY.COL_LENGTH: np.full(len(f), a.length), SY.COL_WIDTH: np.full(len(f), a.width),
            SY.COL_HEIGHT: np.full(len(f), a.height), SY.COL_SPEED_MPS: sp}))
    agents = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=list(SY.AGENT_COLUMNS))
    agents = agents.sort_values([SY.COL_FRAME, SY.COL_INSTANCE_ID], kind="stable").reset_index(drop=True)
    return ego, agents[list(SY.AGENT_COLUMNS)]


def appearance_table(plan: SCN.SessionPlan) -> pd.DataFrame:
    return pd.DataFrame({
        SY.COL_INSTANCE_ID: np.array([a.iid for a in plan.agents], np.int64),
        SY.COL_CLASS: [a.cls for a in plan.agents],
        SY.COL_KIND: [a.kind for a in plan.agents],
        SY.COL_ROLE: [a.role for a in plan.agents],
        SY.COL_PARTS: [json.dumps([[p[0], list(p[1]), *[round(float(x), 4) for x in p[2:]]] for p in a.parts])
                  for a in plan.agents],
    })


def encode_video(images, path: str, fps: float, size: tuple[int, int], crf: int = 23) -> int:
    """Encode BGR uint8 frames of ``size`` (W, H) as H.264 (PyAV libx264).  Returns the frame count."""
    import av

    container = av.open(path, mode="w")
    try:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height = size
        stream.pix_fmt = "yuv420p"
        stream.thread_count = 1
        stream.options = {"crf": str(crf), "preset": "ultrafast"}
        n = 0
        for img in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="bgr24")):
                container.mux(packet)
            n += 1
        for packet in stream.encode():
            container.mux(packet)
    finally:
        container.close()
    return n


def write_video(scene: Scene, path: str, fps: float, noise_sigma: float, seed: int, crf: int = 23) -> int:
    """Render every frame and encode H.264.  Returns the frame count."""
    cam = scene.camera
    photo = Photometric((cam.width, cam.height), seed, sigma=noise_sigma)
    exposure = scene.ego[SY.COL_EXPOSURE].to_numpy()
    frames = (photo.apply(scene.render(f)["image"], float(exposure[f])) for f in range(scene.n_frames()))
    return encode_video(frames, path, fps, (cam.width, cam.height), crf)


@dataclass
class SessionTables:
    """One session built in memory by session_tables; write_session_tables puts it on disk."""

    camera: dict                  # camera.json, also the session's HDD calibration file
    ego: pd.DataFrame             # SY.EGO_COLUMNS
    can: pd.DataFrame             # SY.CAN_COLUMNS
    timestamps: pd.DataFrame      # HL.TIMESTAMPS_COLUMNS
    agents: pd.DataFrame          # SY.AGENT_COLUMNS
    appearance: pd.DataFrame      # SY.APPEARANCE_COLUMNS
    route: pd.DataFrame           # SY.ROUTE_COLUMNS
    constraints: pd.DataFrame     # SY.CONSTRAINT_COLUMNS
    lights: pd.DataFrame          # SY.LIGHTS_COLUMNS
    counterfactual: pd.DataFrame
    scene: Scene                  # what the video is rendered from
    events: list                  # label rows, HL.EVENT_COLUMNS
    risk_boxes: list              # label rows, HL.RISK_BOX_COLUMNS
    n_frames: int
    n_stimuli: int


def camera_json(plan: SCN.SessionPlan, cam: Camera, info: SessionInfo, params) -> dict:
    """The camera / calibration record: intrinsics, mounting, lighting, world spec."""
    return {SY.CAMERA_K: cam.K.tolist(), SY.CAMERA_WIDTH: cam.width, SY.CAMERA_HEIGHT: cam.height,
            "camera_height_m": params.camera_height_m, "pitch_rad": cam.pitch_rad, "fps": cam.fps,
            "hfov_deg": params.hfov_deg, "cam_forward_m": cam.cam_forward_m, "lighting": plan.lighting,
            "tile_seed": params.seed, "world": plan.world.to_json(), "session_id": info.session_id,
            "extrinsics": {"frame": "ego", "translation_m": [cam.cam_forward_m, 0.0, params.camera_height_m],
                           "pitch_rad": cam.pitch_rad, "roll_rad": 0.0, "yaw_rad": 0.0}}


def route_table(plan: SCN.SessionPlan) -> pd.DataFrame:
    """The planned path every ~1 m (ROUTE_COLUMNS), with the deviation offset of the full scene."""
    path = plan.route.path
    sub = np.arange(0, len(path.s), max(int(round(1.0 / (path.s[1] - path.s[0]))), 1))
    off, _ = deviation_offsets(path, AgentArrays.build(plan.agents, plan.n_steps), set())
    return pd.DataFrame({SY.COL_ARC_LENGTH: path.s[sub], SY.COL_X: path.pts[sub, 0], SY.COL_Y: path.pts[sub, 1],
                         SY.COL_OFFSET: off[sub]})


def frame_steps(plan: SCN.SessionPlan, ego: pd.DataFrame) -> np.ndarray:
    """(n_frames,) the simulation step nearest each video frame's time."""
    tr = plan.trace
    return np.clip(np.round(ego[SY.COL_TIMESTAMP_MS].to_numpy() / 1000.0 / DT).astype(int), 0, len(tr.s) - 1)


def constraints_table(plan: SCN.SessionPlan, ego: pd.DataFrame, step_of_frame: np.ndarray) -> pd.DataFrame:
    """Per frame, the kind and agent of the constraint that bound the ego (CONSTRAINT_COLUMNS)."""
    tr = plan.trace
    return pd.DataFrame({SY.COL_FRAME: ego[SY.COL_FRAME], SY.COL_KIND: [KIND_CODES[k] for k in tr.kind[step_of_frame]],
                         SY.COL_AGENT_ID: tr.agent[step_of_frame].astype(np.int64)})


def lights_table(plan: SCN.SessionPlan, ego: pd.DataFrame) -> pd.DataFrame:
    """Per frame, the light state of every signalized approach on the route (LIGHTS_COLUMNS)."""
    lights = []
    for leg in plan.legs:
        if plan.world.control(leg.i, leg.j) != "signal":
            continue
        for f, tms in zip(ego[SY.COL_FRAME], ego[SY.COL_TIMESTAMP_MS]):
            lights.append((int(f), leg.i, leg.j, leg.heading, plan.world.light_state(leg.i, leg.j, leg.heading,
                                                                                      tms / 1000.0)))
    types = {SY.COL_FRAME: np.int64, SY.COL_INTERSECTION_I: np.int64, SY.COL_INTERSECTION_J: np.int64}
    return pd.DataFrame(lights, columns=list(SY.LIGHTS_COLUMNS)).astype(types)


def _ms(k) -> int:
    """Milliseconds at simulation step k."""
    return int(round(k * DT * 1000))


def _goal_rows(session_id: str, goals, dur_ms: int) -> list:
    """Goal-layer event rows of the goals that start within the video."""
    return [(session_id, HL.LAYER_GOAL, GOAL_IDS[name], int(round(t0 * 1000)), min(int(round(t1 * 1000)), dur_ms))
            for name, t0, t1 in goals if t0 * 1000 < dur_ms]


def _cause_rows(session_id: str, e, dur_ms: int) -> list:
    """Cause-layer event rows of a stimulus event: one per run of steps with the same cause."""
    rows = []
    seg_start = 0
    for q in range(1, len(e.cause) + 1):
        if q == len(e.cause) or e.cause[q] != e.cause[seg_start]:
            rows.append((session_id, HL.LAYER_CAUSE, CAUSE_IDS[e.cause[seg_start]],
                         _ms(e.k0 + seg_start), min(_ms(e.k0 + q), dur_ms)))
            seg_start = q
    return rows


def _risk_rows(session_id: str, e, step_of_frame: np.ndarray, boxes_at) -> list:
    """Risk-box rows on every frame of a stimulus event whose TEST2-cause risk object is visible enough."""
    rows = []
    for f in np.nonzero((step_of_frame >= e.k0) & (step_of_frame <= e.k1))[0]:
        q = int(step_of_frame[f] - e.k0)
        cause, rid = e.cause[q], int(e.risk[q])
        if cause not in HL.TEST2_CAUSES or rid < 0:
            continue
        bx = boxes_at(int(f))
        hit = bx[bx[SY.COL_INSTANCE_ID] == rid]
        if not len(hit):
            continue
        h = hit.iloc[0]
        if h.visible_fraction < RISK_MIN_VISIBLE or (h.x2 - h.x1) * (h.y2 - h.y1) < RISK_MIN_AREA:
            continue
        rows.append((session_id, int(f), float(h.x1), float(h.y1), float(h.x2), float(h.y2), cause, rid))
    return rows


def label_rows(session_id: str, stim, goals, step_of_frame: np.ndarray, boxes_at, dur_ms: int) -> tuple[list, list]:
    """Event rows (goals, then each stimulus followed by its causes) and risk-box rows within the video."""
    events = _goal_rows(session_id, goals, dur_ms)
    risk = []
    for e in stim:
        if _ms(e.k0) >= dur_ms:
            continue
        events.append((session_id, HL.LAYER_STIMULUS, STIMULUS_IDS[e.response], _ms(e.k0), min(_ms(e.k1 + 1), dur_ms)))
        events += _cause_rows(session_id, e, dur_ms)
        risk += _risk_rows(session_id, e, step_of_frame, boxes_at)
    return events, risk


def _cached_boxes(scene: Scene, vis_size: tuple[int, int]):
    """scene.boxes(frame) memoised: the risk boxes and the counterfactual ask for the same frames."""
    cache: dict = {}

    def boxes_at(f):
        if f not in cache:
            cache[f] = scene.boxes(f, vis_size=vis_size)
        return cache[f]
    return boxes_at


def session_n_frames(params) -> int:
    """Video frames of a session: duration x fps, floored."""
    return int(math.floor(params.duration * float(params.fps) + 1e-9))


def session_plan(info: SessionInfo, params) -> SCN.SessionPlan:
    """The session's plan (route, agents, ego trace), a function of its seed and the params."""
    return SCN.build_session(seed=info.seed, session_index=info.index, duration=params.duration + 1.0,
                             world_seed=info.seed % 100000, recipe=params.recipe)


def session_frame_tables(plan: SCN.SessionPlan, info: SessionInfo, params) -> tuple[pd.DataFrame, pd.DataFrame]:
    """frame_tables with the session's own jitter generator: the same plan gives the same tables,
    and a re-simulated trace (stages/synth/counterfactual_video.py) shakes the same way."""
    rng = np.random.default_rng(info.seed + 7)
    return frame_tables(plan, float(params.fps), session_n_frames(params), rng, math.radians(params.pitch_deg),
                        params.vibration)


def session_camera(params) -> Camera:
    width, height = params.size
    return Camera(K=intrinsics(width, height, params.hfov_deg), width=width, height=height,
                  camera_height_m=params.camera_height_m, pitch_rad=math.radians(params.pitch_deg),
                  fps=float(params.fps), hfov_deg=params.hfov_deg, cam_forward_m=1.0)


def session_tables(info: SessionInfo, params) -> SessionTables:
    """Build one session in memory: plan, frame-time tables, scene, labels and counterfactual."""
    fps = float(params.fps)
    width, height = params.size
    n_frames = session_n_frames(params)
    plan = session_plan(info, params)
    ego, agents = session_frame_tables(plan, info, params)
    app = appearance_table(plan)
    cam = session_camera(params)
    scene = Scene(cam, plan.world, params.seed, plan.lighting, ego, agents, app)
    step_of_frame = frame_steps(plan, ego)
    boxes_at = _cached_boxes(scene, (max(width // 2, 1), max(height // 2, 1)))
    stim = EVT.stimulus_events(plan.trace, {a.iid: a.cls for a in plan.agents})
    goals = EVT.goal_events(plan.legs, plan.trace)
    events, risk = label_rows(info.session_id, stim, goals, step_of_frame, boxes_at, int(round(n_frames * 1000 / fps)))
    cf = CF.counterfactual_table(plan, stim, ego, boxes_at, fps) if params.counterfactual else CF.empty_table()
    return SessionTables(camera=camera_json(plan, cam, info, params), ego=ego[list(SY.EGO_COLUMNS)],
                         can=ego[list(SY.CAN_COLUMNS)], timestamps=ego[list(HL.TIMESTAMPS_COLUMNS)], agents=agents,
                         appearance=app[list(SY.APPEARANCE_COLUMNS)], route=route_table(plan),
                         constraints=constraints_table(plan, ego, step_of_frame), lights=lights_table(plan, ego),
                         counterfactual=cf, scene=scene, events=events, risk_boxes=risk, n_frames=n_frames,
                         n_stimuli=len(stim))


def write_session_tables(root: str, info: SessionInfo, params, t: SessionTables) -> None:
    """Write a built session under root: calibration, CAN, timestamps and video, and its ground truth."""
    sdir = os.path.join(root, info.folder)
    gdir = os.path.join(root, HL.GROUND_TRUTH_DIR, info.session_id)
    vdir = os.path.join(sdir, os.path.dirname(HL.TIMESTAMPS_FILE))
    for d in (vdir, os.path.join(sdir, os.path.dirname(HL.CAN_FILE)), gdir):
        os.makedirs(d, exist_ok=True)
    for p in (os.path.join(gdir, SY.CAMERA_FILE), os.path.join(sdir, HL.CALIBRATION_FILE)):
        with open(p, "w") as fh:
            json.dump(t.camera, fh, indent=1, sort_keys=True)
    write_parquet(t.can, os.path.join(sdir, HL.CAN_FILE))
    t.timestamps.to_csv(os.path.join(sdir, HL.TIMESTAMPS_FILE), index=False)
    for name, table in ((SY.EGO_TABLE, t.ego), (SY.AGENTS_TABLE, t.agents), (SY.APPEARANCE_TABLE, t.appearance),
                        (SY.ROUTE_TABLE, t.route), (SY.CONSTRAINTS_TABLE, t.constraints),
                        (SY.LIGHTS_TABLE, t.lights), (SY.COUNTERFACTUAL_TABLE, t.counterfactual)):
        write_parquet(table, os.path.join(gdir, name))
    write_video(t.scene, os.path.join(vdir, f"{info.session_id}.mp4"), float(params.fps), params.noise_sigma,
                video_noise_seed(info))


def video_noise_seed(info: SessionInfo) -> int:
    """Seed of a session video's photometric effects (rendered counterfactuals draw the same)."""
    return info.seed + 11


def write_session(root: str, info: SessionInfo, params) -> dict:
    """Write one session under root; return its label rows and counts."""
    tables = session_tables(info, params)
    write_session_tables(root, info, params, tables)
    return {"events": tables.events, "risk_boxes": tables.risk_boxes, "frames": tables.n_frames,
            "stim": tables.n_stimuli}
