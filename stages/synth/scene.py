"""A session's renderable scene: static boxes, agent appearance, per-frame states.

Design note
-----------
The video writer and the ground-truth reader go through this one class, so
the truth maps are re-rendered from exactly the states that made the video.
Agent states are per video frame (interpolated from the 0.1 s simulation when
the session is written) and stored in agents.parquet; static boxes are rebuilt
from the WorldSpec; traffic-light colours are a function of (WorldSpec, time).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from schemas import synth as SY
from stages.synth import world as W
from stages.synth.camera import Pose, project, rotation_world_to_cam, scale_intrinsics
from stages.synth.render import LIGHTINGS, NEAR, BoxSet, render

STATIC_RADIUS = 180.0  # m: static boxes farther than this from the camera are not drawn


@dataclass
class Camera:
    K: np.ndarray          # (3, 3) at (width, height)
    width: int
    height: int
    camera_height_m: float
    pitch_rad: float
    fps: float
    hfov_deg: float
    cam_forward_m: float

    def pose(self, ego_row) -> Pose:
        """Camera pose for one ego-table row (x, y, yaw, cam_pitch_rad, cam_roll_rad, cam_dz_m)."""
        yaw = float(ego_row[SY.COL_YAW])
        C = np.array([float(ego_row[SY.COL_X]) + self.cam_forward_m * math.cos(yaw),
                      float(ego_row[SY.COL_Y]) + self.cam_forward_m * math.sin(yaw),
                      self.camera_height_m + float(ego_row[SY.COL_CAM_DZ_M])])
        return Pose(C, rotation_world_to_cam(yaw, float(ego_row[SY.COL_CAM_PITCH_RAD]),
                                             float(ego_row[SY.COL_CAM_ROLL_RAD])))


class Scene:
    """Everything needed to render any frame of a session."""

    def __init__(self, camera: Camera, world: W.WorldSpec, tile_seed: int, lighting: str,
                 ego: pd.DataFrame, agents: pd.DataFrame, appearance: pd.DataFrame):
        self.camera = camera
        self.world = world
        self.tile_seed = tile_seed
        self.lighting = LIGHTINGS[lighting]
        self.ego = ego.set_index(SY.COL_FRAME, drop=False)
        self._ego_np = {c: ego[c].to_numpy() for c in ego.columns}
        self.agents = agents.reset_index(drop=True)
        fr = self.agents[SY.COL_FRAME].to_numpy()
        # rows of frame f are self.agents[self._start[f]:self._start[f+1]] (table sorted by frame)
        self._start = np.searchsorted(fr, np.arange(len(ego) + 1))
        self._a = {c: self.agents[c].to_numpy() for c in (SY.COL_INSTANCE_ID, SY.COL_X, SY.COL_Y, SY.COL_Z, SY.COL_YAW,
                                                            SY.COL_LENGTH, SY.COL_WIDTH, SY.COL_HEIGHT)}
        self.parts = {int(r.instance_id): json.loads(r.parts) for r in appearance.itertuples()}
        # per agent: part offsets (P, 3), half extents (P, 3), colours (P, 3), labels (P,)
        self._parts_np = {}
        for iid, parts in self.parts.items():
            self._parts_np[iid] = (np.array([p[2:5] for p in parts], float), np.array([p[5:8] for p in parts], float) / 2,
                                   np.array([p[1] for p in parts], np.uint8), np.array([p[0] for p in parts], np.uint8))
        self.cls = dict(zip(appearance[SY.COL_INSTANCE_ID].astype(int), appearance[SY.COL_CLASS]))
        xs, ys = ego[SY.COL_X].to_numpy(), ego[SY.COL_Y].to_numpy()
        bi = range(int(np.floor(xs.min() / W.BLOCK)) - 2, int(np.floor(xs.max() / W.BLOCK)) + 2)
        bj = range(int(np.floor(ys.min() / W.BLOCK)) - 2, int(np.floor(ys.max() / W.BLOCK)) + 2)
        sb = W.static_boxes(world, bi, bj)
        m = len(sb.center)
        self.static = BoxSet(sb.center, sb.size / 2, np.zeros(m), sb.colour, sb.label, np.zeros(m, np.int32),
                             sb.light)
        self.lamps = sb.lights

    # ------------------------------------------------------------------ per frame
    def n_frames(self) -> int:
        return len(self.ego)

    def time_s(self, frame: int) -> float:
        return float(self._ego_np[SY.COL_TIMESTAMP_MS][int(frame)]) / 1000.0

    def _rows(self, frame: int) -> slice:
        f = int(frame)
        return slice(int(self._start[f]), int(self._start[f + 1]))

    def agent_rows(self, frame: int) -> pd.DataFrame:
        return self.agents.iloc[self._rows(frame)]

    def agent_boxes(self, frame: int, only: int | None = None) -> BoxSet:
        """Part boxes of the agents at a frame (or of agent ``only``)."""
        sl = self._rows(frame)
        iids = self._a[SY.COL_INSTANCE_ID][sl]
        sel = np.arange(len(iids)) if only is None else np.nonzero(iids == only)[0]
        if not len(sel):
            return BoxSet.concat([])
        offs, halves, cols, labs, yaws, xs, ys, ids = [], [], [], [], [], [], [], []
        for q in sel:
            o, hf, c, lb = self._parts_np[int(iids[q])]
            offs.append(o); halves.append(hf); cols.append(c); labs.append(lb)
            r = sl.start + q
            yaws.append(np.full(len(o), self._a[SY.COL_YAW][r]))
            xs.append(np.full(len(o), self._a[SY.COL_X][r]))
            ys.append(np.full(len(o), self._a[SY.COL_Y][r]))
            ids.append(np.full(len(o), iids[q], np.int32))
        o = np.concatenate(offs)
        yaw = np.concatenate(yaws)
        c, s = np.cos(yaw), np.sin(yaw)
        centre = np.stack([np.concatenate(xs) + c * o[:, 0] - s * o[:, 1],
                           np.concatenate(ys) + s * o[:, 0] + c * o[:, 1], o[:, 2]], -1)
        n = len(o)
        return BoxSet(centre, np.concatenate(halves), yaw, np.concatenate(cols), np.concatenate(labs),
                      np.concatenate(ids), np.full(n, -1, np.int32))

    def boxes_for(self, frame: int, pose: Pose) -> BoxSet:
        near = np.hypot(*(self.static.center[:, :2] - pose.C[:2]).T) < STATIC_RADIUS + \
            np.abs(self.static.half[:, :2]).max(1)
        st = self.static
        sub = BoxSet(st.center[near], st.half[near], st.yaw[near], st.colour[near], st.label[near],
                     st.inst[near], st.lamp[near])
        return BoxSet.concat([sub, self.agent_boxes(frame)])

    def lamp_colours(self, t: float) -> np.ndarray:
        out = np.zeros((max(len(self.lamps), 1), 3), np.uint8)
        for k, (i, j, a) in enumerate(self.lamps):
            out[k] = W.LAMP_BGR[self.world.light_state(i, j, a, t)]
        return out

    def pose(self, frame: int) -> Pose:
        f = int(frame)
        return self.camera.pose({k: self._ego_np[k][f] for k in (SY.COL_X, SY.COL_Y, SY.COL_YAW, SY.COL_CAM_PITCH_RAD,
                                                                 SY.COL_CAM_ROLL_RAD, SY.COL_CAM_DZ_M)})

    def render(self, frame: int, size: tuple[int, int] | None = None, truth: bool = False,
               colour: bool = True) -> dict:
        size = (self.camera.width, self.camera.height) if size is None else tuple(size)
        K = scale_intrinsics(self.camera.K, (self.camera.width, self.camera.height), size)
        pose = self.pose(frame)
        return render(K, size, pose, self.boxes_for(frame, pose), self.lamp_colours(self.time_s(frame)),
                      seed=self.tile_seed, lighting=self.lighting, truth=truth, colour=colour)

    # ------------------------------------------------------------------ 2D boxes
    def boxes(self, frame: int, vis_size: tuple[int, int] | None = None) -> pd.DataFrame:
        """Visible agents at a frame: BOX_COLUMNS of schemas.synth (source px, camera coords).

        visible_fraction = visible instance pixels / pixels of the object drawn alone, both
        at vis_size (default: source size); truncation = share of the projected 3D box
        outside the image.
        """
        cam = self.camera
        W_, H_ = cam.width, cam.height
        vis_size = (W_, H_) if vis_size is None else tuple(vis_size)
        pose = self.pose(frame)
        sl = self._rows(frame)
        if sl.stop <= sl.start:
            return _box_frame([])
        Kv = scale_intrinsics(cam.K, (W_, H_), vis_size)
        # projected 3D boxes first: they are the regions where instance pixels matter
        a = self._a
        proj = {}
        for q in range(sl.start, sl.stop):
            box3 = BoxSet(np.array([[a[SY.COL_X][q], a[SY.COL_Y][q], a[SY.COL_Z][q]]]),
                          np.array([[a[SY.COL_LENGTH][q] / 2, a[SY.COL_WIDTH][q] / 2, a[SY.COL_HEIGHT][q] / 2]]),
                          np.array([a[SY.COL_YAW][q]]),
                          np.zeros((1, 3), np.uint8), np.zeros(1, np.uint8), np.zeros(1, np.int32),
                          np.full(1, -1, np.int32))
            proj[int(a[SY.COL_INSTANCE_ID][q])] = projected_box(cam.K, pose, box3.corners()[0])
        sx, sy = vis_size[0] / W_, vis_size[1] / H_
        roi = np.array([[b[0] * sx - 1, b[1] * sy - 1, b[2] * sx + 1, b[3] * sy + 1] for b in proj.values()
                        if b is not None and b[2] >= 0 and b[0] <= W_ and b[3] >= 0 and b[1] <= H_])
        if not len(roi):
            return _box_frame([])
        # instance pass only: no ground (it never hides an object standing on it), only faces
        # that can touch an agent's box
        inst = render(Kv, vis_size, pose, self.boxes_for(frame, pose), self.lamp_colours(self.time_s(frame)),
                      truth=True, colour=False, ground=False, roi=roi)[SY.INSTANCE]
        counts = np.bincount(inst.ravel(), minlength=int(a[SY.COL_INSTANCE_ID][sl].max()) + 1)
        out = []
        # the agents' column arrays, not a DataFrame's rows: pandas' per-row cost was a third of this call
        for iid, x, y, z in zip(a[SY.COL_INSTANCE_ID][sl].tolist(), a[SY.COL_X][sl].tolist(),
                                a[SY.COL_Y][sl].tolist(), a[SY.COL_Z][sl].tolist()):
            if iid >= len(counts) or counts[iid] == 0:
                continue
            centre = np.array([x, y, z])
            bb = proj.get(iid)
            if bb is None:
                continue
            u0, v0, u1, v1 = bb
            cx0, cy0, cx1, cy1 = max(u0, 0.0), max(v0, 0.0), min(u1, W_ - 1.0), min(v1, H_ - 1.0)
            if cx1 <= cx0 or cy1 <= cy0:
                continue
            trunc = 1.0 - (cx1 - cx0) * (cy1 - cy0) / max((u1 - u0) * (v1 - v0), 1e-9)
            alone = silhouette_area(Kv, vis_size, pose, self.agent_boxes(frame, only=iid))
            vis = float(min(counts[iid] / max(alone, 1), 1.0))
            pc = pose.to_cam(centre)
            out.append((iid, self.cls[iid], cx0, cy0, cx1, cy1, vis, float(trunc),
                        float(pc[2]), float(pc[0]), float(pc[1]), float(pc[2])))
        return _box_frame(out)


def _box_frame(rows: list[tuple]) -> pd.DataFrame:
    """BOX_COLUMNS from row tuples in that order, typed as schemas/synth.py says whether or not
    there are rows (pandas infers float64 from no values)."""
    cols = SY.BOX_COLUMNS
    ids, classes, *floats = list(zip(*rows)) if rows else [()] * len(cols)
    data = {SY.COL_INSTANCE_ID: np.array(ids, np.int64), SY.COL_CLASS: pd.Series(list(classes), dtype=str)}
    data.update((c, np.array(v, np.float32)) for c, v in zip(cols[2:], floats))
    return pd.DataFrame(data)


_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def projected_box(K: np.ndarray, pose: Pose, corners_w: np.ndarray):
    """(u0, v0, u1, v1) of the 3D box's projection (near-plane clipped, not image clipped),
    or None if the box is behind the camera."""
    cc = pose.to_cam(corners_w)
    pts = [p for p in cc if p[2] >= NEAR]
    for a, b in _EDGES:
        za, zb = cc[a, 2], cc[b, 2]
        if (za >= NEAR) != (zb >= NEAR):
            t = (NEAR - za) / (zb - za)
            pts.append(cc[a] + t * (cc[b] - cc[a]))
    if not pts:
        return None
    uv = project(K, np.array(pts))
    return float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())


def silhouette_area(K: np.ndarray, size: tuple[int, int], pose: Pose, boxes: BoxSet) -> int:
    """Pixels covered by these boxes drawn alone (inside the image): the union of their
    front faces, filled into the boxes' bounding rectangle."""
    if not len(boxes.center):
        return 0
    cc = pose.to_cam(boxes.corners())                      # (M, 8, 3)
    if (cc[..., 2] < NEAR).any():                          # partly behind the camera: slow path
        r = render(K, size, pose, boxes, np.zeros((1, 3), np.uint8), truth=True, colour=False, ground=False)
        return int((r[SY.INSTANCE] != 0).sum())
    uv = project(K, cc)                                    # (M, 8, 2)
    x0 = max(int(np.floor(uv[..., 0].min())), 0)
    y0 = max(int(np.floor(uv[..., 1].min())), 0)
    x1 = min(int(np.ceil(uv[..., 0].max())) + 1, size[0])
    y1 = min(int(np.ceil(uv[..., 1].max())) + 1, size[1])
    if x1 <= x0 or y1 <= y0:
        return 0
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    pts = np.round((uv - np.array([x0, y0])) * 16).astype(np.int32)
    for m in range(len(pts)):
        # the convex hull of a box's 8 projected corners is its silhouette
        hull = cv2.convexHull(np.ascontiguousarray(pts[m]))
        cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return int(mask.sum())
