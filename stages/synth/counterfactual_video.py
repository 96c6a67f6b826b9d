"""Rendered counterfactual windows: one object taken out of a SynthHDD session.

Design note
-----------
The counterfactual table (stages/synth/counterfactual.py) says whether the ego
would still stop without an object; this module renders what the camera would
have seen, for a window of source frames ending at a Test2 frame.  Two kinds,
named apart (schemas/synth.py CF_VIDEO_KINDS):

- ``removed``: the factual ego table (same camera path, same jitter), the
  agents table without object k.  The renderer has no shadows or lighting
  between objects, so the frames differ from the factual ones exactly on k's
  visible pixels, which show what was behind k: pixel-exact inpainting.  This
  is what the paper's masking intervention approximates.
- ``resimulated``: the ego re-simulated without k from the window's first
  frame (other agents follow fixed plans and never react to the ego, so they
  are unchanged) and rendered along its new path; the camera motion itself
  then differs.  Its true response at the last frame is the counterfactual
  table's rule (``stops_without``): still Stop, or Go.

Both are Scenes over the session's full frame range, so any frame can be
rendered, and SessionTruth can wrap them for the `sim` perception backends.
The session is rebuilt from its seed (the generator is deterministic), so a
release on disk needs nothing beyond its SynthParams and session index.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from schemas import hdd_layout as HL
from schemas import synth as SY
from stages.synth import counterfactual as CF
from stages.synth import scenarios as SCN
from stages.synth.agents import DT
from stages.synth.render import Photometric
from stages.synth.scene import Camera, Scene


@dataclasses.dataclass
class SessionWorld:
    """A session rebuilt in memory: its plan and the tables its video was rendered from."""

    info: object          # stages.synth.session.SessionInfo
    params: object        # stages.synth.SynthParams
    plan: SCN.SessionPlan
    camera: Camera
    ego: pd.DataFrame     # SY.EGO_COLUMNS at the video frame times
    agents: pd.DataFrame  # SY.AGENT_COLUMNS
    appearance: pd.DataFrame
    n_frames: int

    def scene(self, ego: pd.DataFrame | None = None, agents: pd.DataFrame | None = None) -> Scene:
        return Scene(self.camera, self.plan.world, self.params.seed, self.plan.lighting,
                     self.ego if ego is None else ego, self.agents if agents is None else agents, self.appearance)

    def step_of_frame(self, frame: int) -> int:
        """The simulation step nearest a video frame's time."""
        ms = int(self.ego[SY.COL_TIMESTAMP_MS].iloc[int(frame)])
        return int(min(max(round(ms / 1000.0 / DT), 0), len(self.plan.trace.s) - 1))


def session_world(info, params) -> SessionWorld:
    """Rebuild session ``info`` of a release written with ``params`` (as session_tables does)."""
    from stages.synth.session import (appearance_table, session_camera, session_frame_tables, session_n_frames,
                                      session_plan)

    plan = session_plan(info, params)
    ego, agents = session_frame_tables(plan, info, params)
    return SessionWorld(info, params, plan, session_camera(params), ego[list(SY.EGO_COLUMNS)], agents,
                        appearance_table(plan), session_n_frames(params))


def release_world(release_root: str, session_id: str) -> SessionWorld:
    """session_world of one session of a SynthHDD release on disk (its params from the summary)."""
    import json
    import os

    from stages.synth import SynthParams, session_infos

    summary_path = os.path.join(release_root, SY.SUMMARY_FILE)
    if not os.path.isfile(os.path.join(release_root, SY.SUCCESS_MARKER)) or not os.path.isfile(summary_path):
        raise ValueError(f"{release_root}: not a complete SynthHDD release (no {SY.SUCCESS_MARKER} or "
                         f"{SY.SUMMARY_FILE})")
    with open(summary_path) as fh:
        stored = json.load(fh).get("params")
    try:
        params = SynthParams(**{**stored, "size": tuple(stored["size"])})
    except (TypeError, KeyError, ValueError) as exc:
        raise ValueError(f"{summary_path}: params this generator cannot rebuild: {exc}") from exc
    infos = {i.session_id: i for i in session_infos(params)}
    if session_id not in infos:
        raise ValueError(f"{release_root}: no session {session_id!r}; it has {sorted(infos)}")
    return session_world(infos[session_id], params)


def _without(agents: pd.DataFrame, instance_id: int) -> pd.DataFrame:
    return agents[agents[SY.COL_INSTANCE_ID] != int(instance_id)].reset_index(drop=True)


def removed_scene(world: SessionWorld, instance_id: int) -> Scene:
    """The factual camera path with object ``instance_id`` not drawn (see module note)."""
    return world.scene(agents=_without(world.agents, instance_id))


@dataclasses.dataclass
class Resimulation:
    """The ego re-simulated without one object from ``start_frame`` on."""

    scene: Scene
    ego: pd.DataFrame      # SY.EGO_COLUMNS; equal to the factual ego before start_frame
    ego_stops: bool        # at end_frame the re-simulated ego is still in this Stop / Deviate
    response: str          # HL.RESPONSE_STOP or HL.RESPONSE_GO


def resimulated(world: SessionWorld, instance_id: int, start_frame: int, end_frame: int) -> Resimulation:
    """Re-simulate the ego without ``instance_id`` from ``start_frame``; its response at ``end_frame``."""
    if not 0 <= start_frame <= end_frame < world.n_frames:
        raise ValueError(f"session {world.info.session_id}: window frames {start_frame}..{end_frame} "
                         f"outside 0..{world.n_frames - 1}")
    k0, k_end = world.step_of_frame(start_frame), world.step_of_frame(end_frame)
    k1 = min(k_end + int(round(CF.CF_TAIL_S / DT)), world.plan.n_steps)
    trace, responding = CF.resimulate(world.plan, int(instance_id), k0, k1)
    from stages.synth.session import session_frame_tables

    ego, _ = session_frame_tables(dataclasses.replace(world.plan, trace=trace), world.info, world.params)
    ego = ego[list(SY.EGO_COLUMNS)]
    stops = CF.stops_without(world.plan, trace, responding, k_end)
    return Resimulation(world.scene(ego=ego, agents=_without(world.agents, instance_id)), ego, stops,
                        HL.RESPONSE_STOP if stops else HL.RESPONSE_GO)


def counterfactual_scene(world: SessionWorld, kind: str, instance_id: int, start_frame: int,
                         end_frame: int) -> tuple[Scene, str | None]:
    """(scene, true response at end_frame or None where the kind does not re-simulate) of one kind."""
    if kind == SY.CF_VIDEO_REMOVED:
        return removed_scene(world, instance_id), None
    if kind == SY.CF_VIDEO_RESIMULATED:
        r = resimulated(world, instance_id, start_frame, end_frame)
        return r.scene, r.response
    raise ValueError(f"counterfactual video kind must be one of {SY.CF_VIDEO_KINDS}, got {kind!r}")


def render_frames(world: SessionWorld, scene: Scene, frames) -> np.ndarray:
    """(len(frames), H, W, 3) uint8 BGR at the source size with the session video's photometric
    effects: the same gains and, frame for frame, the same noise as write_video draws."""
    from stages.synth.session import video_noise_seed

    frames = [int(f) for f in frames]
    cam = scene.camera
    photo = Photometric((cam.width, cam.height), video_noise_seed(world.info), sigma=world.params.noise_sigma)
    banks = [photo.next_bank() for _ in range(max(frames, default=-1) + 1)]
    exposure = scene.ego[SY.COL_EXPOSURE].to_numpy()
    out = np.empty((len(frames), cam.height, cam.width, 3), np.uint8)
    for q, f in enumerate(frames):
        out[q] = photo.apply(scene.render(f)["image"], float(exposure[f]), bank=banks[f])
    return out
