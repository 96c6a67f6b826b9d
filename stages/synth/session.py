"""Write one SynthHDD session: video, CAN, calibration, ground truth, and its label rows.

Design note
-----------
Order of work for a session: build the plan (route, agents, final ego trace),
resample everything from the 0.1 s simulation to the video frame times, write
the ground-truth tables, then render the video through the same Scene the
truth reader uses, then derive events, risk boxes and the counterfactual
table.  Label rows (events, risk boxes) are returned to the release writer,
which concatenates sessions into the release-wide annotation tables.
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


def write_video(scene: Scene, path: str, fps: float, noise_sigma: float, seed: int, crf: int = 23) -> int:
    """Render every frame and encode H.264 (PyAV libx264).  Returns the frame count."""
    import av

    cam = scene.camera
    photo = Photometric((cam.width, cam.height), seed, sigma=noise_sigma)
    container = av.open(path, mode="w")
    try:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height = cam.width, cam.height
        stream.pix_fmt = "yuv420p"
        stream.thread_count = 1
        stream.options = {"crf": str(crf), "preset": "ultrafast"}
        n = 0
        exposure = scene.ego[SY.COL_EXPOSURE].to_numpy()
        for f in range(scene.n_frames()):
            img = scene.render(f)["image"]
            img = photo.apply(img, float(exposure[f]))
            frame = av.VideoFrame.from_ndarray(img, format="bgr24")
            for packet in stream.encode(frame):
                container.mux(packet)
            n += 1
        for packet in stream.encode():
            container.mux(packet)
    finally:
        container.close()
    return n


def write_session(root: str, info: SessionInfo, params) -> dict:
    """Write one session under root; return its label rows and counts."""
    fps = float(params.fps)
    width, height = params.size
    n_frames = int(math.floor(params.duration * fps + 1e-9))
    plan = SCN.build_session(seed=info.seed, session_index=info.index, duration=params.duration + 1.0,
                            world_seed=info.seed % 100000, recipe=params.recipe)
    rng = np.random.default_rng(info.seed + 7)
    ego, agents = frame_tables(plan, fps, n_frames, rng, math.radians(params.pitch_deg), params.vibration)
    app = appearance_table(plan)
    K = intrinsics(width, height, params.hfov_deg)
    cam = Camera(K=K, width=width, height=height, camera_height_m=params.camera_height_m,
                 pitch_rad=math.radians(params.pitch_deg), fps=fps, hfov_deg=params.hfov_deg, cam_forward_m=1.0)
    scene = Scene(cam, plan.world, params.seed, plan.lighting, ego, agents, app)
    sdir = os.path.join(root, info.folder)
    gdir = os.path.join(root, HL.GROUND_TRUTH_DIR, info.session_id)
    vdir = os.path.join(sdir, os.path.dirname(HL.TIMESTAMPS_FILE))
    for d in (vdir, os.path.join(sdir, os.path.dirname(HL.CAN_FILE)), gdir):
        os.makedirs(d, exist_ok=True)
    # ---------------------------------------------------------------- camera + tables
    camera_json = {SY.CAMERA_K: K.tolist(), SY.CAMERA_WIDTH: width, SY.CAMERA_HEIGHT: height,
                   "camera_height_m": params.camera_height_m, "pitch_rad": cam.pitch_rad, "fps": fps,
                   "hfov_deg": params.hfov_deg, "cam_forward_m": cam.cam_forward_m, "lighting": plan.lighting,
                   "tile_seed": params.seed, "world": plan.world.to_json(), "session_id": info.session_id,
                   "extrinsics": {"frame": "ego", "translation_m": [cam.cam_forward_m, 0.0, params.camera_height_m],
                                  "pitch_rad": cam.pitch_rad, "roll_rad": 0.0, "yaw_rad": 0.0}}
    for p in (os.path.join(gdir, SY.CAMERA_FILE), os.path.join(sdir, HL.CALIBRATION_FILE)):
        with open(p, "w") as fh:
            json.dump(camera_json, fh, indent=1, sort_keys=True)
    write_parquet(ego[list(SY.EGO_COLUMNS)], os.path.join(gdir, SY.EGO_TABLE))
    write_parquet(ego[list(SY.CAN_COLUMNS)], os.path.join(sdir, HL.CAN_FILE))
    write_parquet(agents, os.path.join(gdir, SY.AGENTS_TABLE))
    write_parquet(app[list(SY.APPEARANCE_COLUMNS)], os.path.join(gdir, SY.APPEARANCE_TABLE))
    path = plan.route.path
    sub = np.arange(0, len(path.s), max(int(round(1.0 / (path.s[1] - path.s[0]))), 1))
    off, _ = deviation_offsets(path, AgentArrays.build(plan.agents, plan.n_steps), set())
    write_parquet(pd.DataFrame({SY.COL_ARC_LENGTH: path.s[sub], SY.COL_X: path.pts[sub, 0], SY.COL_Y: path.pts[sub, 1],
                                SY.COL_OFFSET: off[sub]}), os.path.join(gdir, SY.ROUTE_TABLE))
    ego[list(HL.TIMESTAMPS_COLUMNS)].to_csv(os.path.join(sdir, HL.TIMESTAMPS_FILE), index=False)
    tr = plan.trace
    kf = np.clip(np.round(ego[SY.COL_TIMESTAMP_MS].to_numpy() / 1000.0 / DT).astype(int), 0, len(tr.s) - 1)
    write_parquet(pd.DataFrame({SY.COL_FRAME: ego[SY.COL_FRAME], SY.COL_KIND: [KIND_CODES[k] for k in tr.kind[kf]],
                                SY.COL_AGENT_ID: tr.agent[kf].astype(np.int64)}),
                  os.path.join(gdir, SY.CONSTRAINTS_TABLE))
    lights = []
    for leg in plan.legs:
        if plan.world.control(leg.i, leg.j) != "signal":
            continue
        for f, tms in zip(ego[SY.COL_FRAME], ego[SY.COL_TIMESTAMP_MS]):
            lights.append((int(f), leg.i, leg.j, leg.heading, plan.world.light_state(leg.i, leg.j, leg.heading,
                                                                                      tms / 1000.0)))
    types = {SY.COL_FRAME: np.int64, SY.COL_INTERSECTION_I: np.int64, SY.COL_INTERSECTION_J: np.int64}
    write_parquet(pd.DataFrame(lights, columns=list(SY.LIGHTS_COLUMNS)).astype(types),
                  os.path.join(gdir, SY.LIGHTS_TABLE))
    # ---------------------------------------------------------------- video
    video = os.path.join(vdir, f"{info.session_id}.mp4")
    write_video(scene, video, fps, params.noise_sigma, info.seed + 11)
    # ---------------------------------------------------------------- events
    cls_of = {a.iid: a.cls for a in plan.agents}
    stim = EVT.stimulus_events(tr, cls_of)
    goals = EVT.goal_events(plan.legs, tr)
    dur_ms = int(round(n_frames * 1000 / fps))
    ev_rows = []
    ms = lambda k: int(round(k * DT * 1000))  # noqa: E731
    for name, t0, t1 in goals:
        if t0 * 1000 < dur_ms:
            ev_rows.append((info.session_id, HL.LAYER_GOAL, GOAL_IDS[name], int(round(t0 * 1000)),
                            min(int(round(t1 * 1000)), dur_ms)))
    risk_rows = []
    step_of_frame = kf
    box_cache: dict = {}

    def boxes_at(f):
        if f not in box_cache:
            box_cache[f] = scene.boxes(f, vis_size=(max(width // 2, 1), max(height // 2, 1)))
        return box_cache[f]

    for e in stim:
        if ms(e.k0) >= dur_ms:
            continue
        ev_rows.append((info.session_id, HL.LAYER_STIMULUS, STIMULUS_IDS[e.response], ms(e.k0),
                        min(ms(e.k1 + 1), dur_ms)))
        # cause sub-events
        seg_start = 0
        for q in range(1, len(e.cause) + 1):
            if q == len(e.cause) or e.cause[q] != e.cause[seg_start]:
                ev_rows.append((info.session_id, HL.LAYER_CAUSE, CAUSE_IDS[e.cause[seg_start]],
                                ms(e.k0 + seg_start), min(ms(e.k0 + q), dur_ms)))
                seg_start = q
        # risk boxes on every frame of the event with a visible risk object
        frames = np.nonzero((step_of_frame >= e.k0) & (step_of_frame <= e.k1))[0]
        for f in frames:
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
            risk_rows.append((info.session_id, int(f), float(h.x1), float(h.y1), float(h.x2), float(h.y2), cause,
                              rid))
    # ---------------------------------------------------------------- counterfactual
    cf = CF.counterfactual_table(plan, stim, ego, boxes_at, fps) if params.counterfactual else \
        CF.empty_table()
    write_parquet(cf, os.path.join(gdir, SY.COUNTERFACTUAL_TABLE))
    return {"events": ev_rows, "risk_boxes": risk_rows, "frames": n_frames, "stim": len(stim)}
