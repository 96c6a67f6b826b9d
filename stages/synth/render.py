"""Numpy + OpenCV renderer: ground by ray casting into the ground tile, boxes by z-buffer.

Design note
-----------
One function renders both the video frame (colour) and the ground truth
(semantic labels, depth, instance ids), so the two can never disagree about
geometry.  The ground is the flat plane z = 0: each pixel's ray is intersected
with it and the top-down tile (world.ground_tile) is sampled by cv2.remap.
Everything else is an oriented box (a vehicle, a person, a building are a few
boxes each).  Front-facing faces are clipped against the near plane, filled
with cv2.fillConvexPoly into their bounding rectangle, and merged through an
inverse-depth buffer: for a planar face 1/z is affine in (u, v), so a face's
exact per-pixel depth costs one broadcast add.  Depth is camera z in metres;
sky is schemas.synth.SKY_DEPTH_M.

Photometric effects (lighting preset, exposure, colour gains, sensor noise)
apply to the colour frame only.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from schemas.labelspace import LABEL_INDEX
from schemas.synth import DEPTH, INSTANCE, SEMANTIC, SKY_DEPTH_M
from stages.synth import world as W
from stages.synth.camera import Pose

NEAR = 0.15  # m: near clipping plane

# unit-cube corners (sx, sy, sz) and faces (convex quads, outward normal)
_CORNERS = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], np.float64)
_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [1, 2, 6, 5], [0, 4, 7, 3], [2, 3, 7, 6], [0, 1, 5, 4]])
_NORMALS = np.array([[0, 0, -1], [0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], np.float64)


@dataclass(frozen=True)
class Lighting:
    name: str
    sun: tuple[float, float, float]   # unit vector towards the sun (world)
    ambient: float
    diffuse: float
    tint: tuple[float, float, float]  # BGR gains
    sky_top: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]


LIGHTINGS = {
    "sunny": Lighting("sunny", (0.45, -0.35, 0.82), 0.55, 0.5, (1.0, 1.0, 1.0), (200, 140, 80), (235, 215, 190)),
    "overcast": Lighting("overcast", (0.1, 0.1, 0.99), 0.75, 0.2, (1.0, 0.98, 0.96), (185, 180, 175),
                         (215, 212, 208)),
    "dusk": Lighting("dusk", (-0.8, 0.3, 0.25), 0.38, 0.45, (0.75, 0.85, 1.05), (120, 80, 90), (110, 150, 230)),
}


@dataclass
class BoxSet:
    """Oriented boxes: centre (M, 3) world m, half extents (M, 3) in the box frame
    (along heading, left, up), yaw (M,) rad, colour (M, 3) uint8 BGR, label (M,) uint8,
    inst (M,) int32 (0 = stuff), lamp (M,) int32 index into the lamp colours or -1."""

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    colour: np.ndarray
    label: np.ndarray
    inst: np.ndarray
    lamp: np.ndarray

    @staticmethod
    def concat(sets: list["BoxSet"]) -> "BoxSet":
        sets = [s for s in sets if len(s.center)]
        if not sets:
            return BoxSet(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3), np.uint8),
                          np.zeros(0, np.uint8), np.zeros(0, np.int32), np.zeros(0, np.int32))
        return BoxSet(*[np.concatenate([getattr(s, f) for s in sets]) for f in
                        ("center", "half", "yaw", "colour", "label", "inst", "lamp")])

    def corners(self) -> np.ndarray:
        """(M, 8, 3) world corners."""
        loc = _CORNERS[None] * self.half[:, None, :]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = c * loc[..., 0] - s * loc[..., 1]
        y = s * loc[..., 0] + c * loc[..., 1]
        return np.stack([x, y, loc[..., 2]], -1) + self.center[:, None, :]


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a (k, 3) camera-frame polygon against z >= NEAR."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def render(K: np.ndarray, size: tuple[int, int], pose: Pose, boxes: BoxSet, lamp_bgr: np.ndarray,
           seed: int = 0, lighting: Lighting = LIGHTINGS["sunny"], truth: bool = False,
           colour: bool = True, ground: bool = True, roi: np.ndarray | None = None) -> dict:
    """Render one frame.

    Returns a dict with ``image`` (H, W, 3) uint8 BGR before photometric noise (if colour)
    and, if truth, ``semantic`` (H, W) uint8, ``depth`` (H, W) float32 m, ``instance``
    (H, W) int32.  ``ground=False`` draws the boxes alone (no ground, no sky: the flat
    ground never hides an object standing on it).  ``roi`` (R, 4) x0, y0, x1, y1: truth
    faces outside every rectangle are skipped (only pixels inside the ROIs are valid).
    """
    width, height = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not ground:  # objects alone (silhouettes): no ground, no sky
        invz = np.zeros((height, width), np.float32)
        img = np.zeros((height, width, 3), np.uint8) if colour else None
        sem = np.zeros((height, width), np.uint8)
        inst = np.zeros((height, width), np.int32)
        return _draw_boxes(K, size, pose, boxes, lamp_bgr, lighting, truth, colour, invz, img, sem, inst, roi)
    tile_col, tile_lab = W.ground_tile(seed)
    # Camera-frame ray of pixel (u, v) is ((u-cx)/fx, (v-cy)/fy, 1); its world z component is
    # affine in (u, v), so the ground's inverse depth -rz/h is exact from two broadcast vectors.
    Rt = pose.R.astype(np.float64)  # rows: camera axes in world coords; world ray = Rt.T @ ray_c
    us = (np.arange(width, dtype=np.float64) - cx) / fx
    vs = (np.arange(height, dtype=np.float64) - cy) / fy
    h = float(pose.C[2])
    rz_u = (Rt[0, 2] * us).astype(np.float32)[None, :]
    rz_v = (Rt[1, 2] * vs + Rt[2, 2]).astype(np.float32)[:, None]
    invz = np.maximum(-(rz_u + rz_v) / np.float32(h), np.float32(0.0))   # (H, W) 1/m, 0 = sky
    ground2 = invz > np.float32(1e-6)
    # tile coordinates are smooth (projective) in (u, v): compute them at half resolution
    # relative to the tile period the camera is in, and let remap's BORDER_WRAP wrap them
    hw, hh = (width + 1) // 2, (height + 1) // 2
    us2 = (np.arange(hw, dtype=np.float64) * 2 + 0.5 - cx) / fx
    vs2 = (np.arange(hh, dtype=np.float64) * 2 + 0.5 - cy) / fy
    per = W.TILE_PERIOD
    ox, oy = np.floor(pose.C[0] / per) * per, np.floor(pose.C[1] / per) * per
    def comp(i):
        return ((Rt[0, i] * us2).astype(np.float32)[None, :] + (Rt[1, i] * vs2 + Rt[2, i]).astype(np.float32)[:, None])
    rx, ry, rz = comp(0), comp(1), comp(2)
    t = np.float32(h) / np.maximum(-rz, np.float32(h / 300.0))   # m along the ray, clamped at 300 m
    inv_res = np.float32(1.0 / W.TILE_RES)
    mapx = ((np.float32(pose.C[0] - ox) + t * rx) * inv_res - np.float32(0.5))
    mapy = ((np.float32(pose.C[1] - oy) + t * ry) * inv_res - np.float32(0.5))
    mapx = cv2.resize(mapx, (width, height), interpolation=cv2.INTER_LINEAR)
    mapy = cv2.resize(mapy, (width, height), interpolation=cv2.INTER_LINEAR)
    img = None
    if colour:
        img = cv2.remap(tile_col, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        gain = lighting.ambient + lighting.diffuse * max(0.0, lighting.sun[2])
        img = cv2.transform(img, np.diag(np.array(lighting.tint) * min(gain, 1.2)))
        cv2.copyTo(_sky(width, height, lighting), (~ground2).view(np.uint8), img)
    if truth:
        sem = cv2.remap(tile_lab, mapx, mapy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_WRAP)
        sem[~ground2] = LABEL_INDEX["sky"]
        inst = np.zeros((height, width), np.int32)
    else:
        sem = inst = None
    return _draw_boxes(K, size, pose, boxes, lamp_bgr, lighting, truth, colour, invz, img, sem, inst, roi)


@dataclass
class _Projection:
    """The boxes worth drawing, projected.  Over all M boxes: camera-frame corners cc (M, 8, 3),
    allfront (M,) every corner beyond NEAR, pixel corners u, v (M, 8).  Over the K kept ones:
    keep (K,) their indices, cos_yaw, sin_yaw (K,), uv (K, 8, 2) pixel corners, nw (K, 6, 3)
    world face normals, facing (K, 6) faces that look towards the camera."""

    cc: np.ndarray
    allfront: np.ndarray
    u: np.ndarray
    v: np.ndarray
    keep: np.ndarray
    cos_yaw: np.ndarray
    sin_yaw: np.ndarray
    uv: np.ndarray
    nw: np.ndarray
    facing: np.ndarray


def _project_boxes(K, size, pose, boxes: BoxSet) -> _Projection | None:
    """Project the box corners; keep the boxes in view that are not sub-pixel static ones (None if no box is left)."""
    width, height = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cw = boxes.corners()                     # (M, 8, 3) world
    cc = pose.to_cam(cw)                     # (M, 8, 3) camera
    z = cc[..., 2]
    front = z > NEAR
    zc = np.maximum(z, NEAR)
    u = cc[..., 0] / zc * fx + cx
    v = cc[..., 1] / zc * fy + cy
    anyfront = front.any(1)
    allfront = front.all(1)
    off = (u.max(1) < -1) | (u.min(1) > width) | (v.max(1) < -1) | (v.min(1) > height)
    # sub-pixel static boxes (far trees, poles) cost a Python iteration each and change
    # nothing visible; agents (inst > 0) are always drawn
    tiny = allfront & ((u.max(1) - u.min(1)) * (v.max(1) - v.min(1)) < 0.5) & (boxes.inst == 0)
    keep = np.nonzero(anyfront & ~(allfront & off) & ~tiny)[0]
    if not len(keep):
        return None
    kc, ks = np.cos(boxes.yaw[keep]), np.sin(boxes.yaw[keep])
    # world normals (K, 6, 3)
    nw = np.stack([kc[:, None] * _NORMALS[None, :, 0] - ks[:, None] * _NORMALS[None, :, 1],
                   ks[:, None] * _NORMALS[None, :, 0] + kc[:, None] * _NORMALS[None, :, 1],
                   np.broadcast_to(_NORMALS[None, :, 2], (len(keep), 6))], -1)
    fc = cw[keep][:, _FACES].mean(2)                              # (K, 6, 3) face centres
    facing = ((fc - pose.C) * nw).sum(-1) < 0                    # (K, 6)
    uv = np.stack([u[keep], v[keep]], -1)                        # (K, 8, 2)
    return _Projection(cc=cc, allfront=allfront, u=u, v=v, keep=keep, cos_yaw=kc, sin_yaw=ks, uv=uv, nw=nw,
                       facing=facing)


def _face_pixels(K, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of a camera-frame polygon in front of the near plane."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return poly[:, 0] / poly[:, 2] * fx + cx, poly[:, 1] / poly[:, 2] * fy + cy


def _face_colours(boxes: BoxSet, p: _Projection, lighting: Lighting, lamp_bgr) -> np.ndarray:
    """(K, 6, 3) uint8 sun-shaded face colours of the kept boxes; lamps glow unshaded in their lamp colour."""
    sun = np.array(lighting.sun)
    shades = lighting.ambient + lighting.diffuse * np.clip(p.nw @ sun, 0, 1)  # (K, 6)
    lamp = boxes.lamp[p.keep]
    base = boxes.colour[p.keep].astype(np.float64)
    if len(lamp_bgr):
        base[lamp >= 0] = lamp_bgr[lamp[lamp >= 0]]
    shades[lamp >= 0] = 1.0
    return np.clip(base[:, None, :] * shades[..., None], 0, 255).astype(np.uint8)


def _paint_order(pose, boxes: BoxSet, p: _Projection) -> np.ndarray:
    """Kept-box positions far to near by the distance to each box's nearest point (painter's algorithm)."""
    kc, ks = p.cos_yaw, p.sin_yaw
    rel = pose.C[None, :2] - boxes.center[p.keep, :2]
    lx = np.abs(kc * rel[:, 0] + ks * rel[:, 1]) - boxes.half[p.keep, 0]
    ly = np.abs(-ks * rel[:, 0] + kc * rel[:, 1]) - boxes.half[p.keep, 1]
    dist = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
    return np.argsort(-dist, kind="stable")


def _paint_faces(img: np.ndarray, K, pose, boxes: BoxSet, p: _Projection, fcol: np.ndarray) -> None:
    """Fill the camera-facing faces into the colour image, far to near."""
    order = _paint_order(pose, boxes, p)
    fpts = np.ascontiguousarray(np.round(p.uv * 16).astype(np.int32)[:, _FACES])       # (K, 6, 4, 2)
    cols = fcol.tolist()
    ko, fo = np.nonzero(p.facing[order])
    for k, f in zip(order[ko].tolist(), fo.tolist()):
        m = p.keep[k]
        if p.allfront[m]:
            pts = fpts[k, f]
        else:
            poly = _clip_near(p.cc[m][_FACES[f]])
            if len(poly) < 3:
                continue
            pts = np.round(np.stack(_face_pixels(K, poly), -1) * 16).astype(np.int32)
        cv2.fillConvexPoly(img, pts, cols[k][f], lineType=cv2.LINE_8, shift=4)


def _truth_boxes(p: _Projection, roi) -> list[int]:
    """Kept-box positions to draw into the truth maps: those that meet an ROI (all without ROIs)."""
    tk = np.arange(len(p.keep))
    if roi is not None:
        # whole boxes outside every ROI are skipped before the per-face loop
        bu0, bu1 = p.u[p.keep].min(1), p.u[p.keep].max(1)
        bv0, bv1 = p.v[p.keep].min(1), p.v[p.keep].max(1)
        hit_roi = ((roi[None, :, 0] < bu1[:, None]) & (roi[None, :, 2] > bu0[:, None]) &
                   (roi[None, :, 1] < bv1[:, None]) & (roi[None, :, 3] > bv0[:, None])).any(1)
        tk = tk[hit_roi | ~p.allfront[p.keep]]  # boxes crossing the near plane have no reliable bounds
    return tk.tolist()


def _face_rect(pu, pv, size, roi) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (x0, x1, y0, y1), ends exclusive, of a face in the image; None if empty or outside the ROIs.
    pu, pv: the face's pixel corners and roi the rectangles (x0, y0, x1, y1) as lists of floats
    (Python scalars: a face has 4 to 8 corners and a frame a few ROIs, where numpy's per-call
    overhead would dominate)."""
    width, height = size
    x0, x1 = max(math.floor(min(pu)), 0), min(math.ceil(max(pu)) + 1, width)
    y0, y1 = max(math.floor(min(pv)), 0), min(math.ceil(max(pv)) + 1, height)
    if x1 <= x0 or y1 <= y0:
        return None
    if roi is not None and not any(r[0] < x1 and r[2] > x0 and r[1] < y1 and r[3] > y0 for r in roi):
        return None
    return x0, x1, y0, y1


def _face_inverse_depth(K, n_c: np.ndarray, poly: np.ndarray, rect) -> np.ndarray | None:
    """(h, w) float32 1/z of a face's plane over its rectangle, clamped to the face's depth range; None if edge-on."""
    # Python floats: the same IEEE double arithmetic as numpy scalars, without their overhead
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    x0, x1, y0, y1 = rect
    # face plane n.X = d (camera coords): 1/z is affine in (u, v)
    d = float(n_c @ poly[0])
    if abs(d) < 1e-9:
        return None
    n0, n1, n2 = n_c.tolist()
    a = n0 / (fx * d)
    b = n1 / (fy * d)
    c0 = (n2 - n0 * cx / fx - n1 * cy / fy) / d
    iz = (np.arange(x0, x1, dtype=np.float32) * np.float32(a))[None, :] + \
         (np.arange(y0, y1, dtype=np.float32) * np.float32(b) + np.float32(c0))[:, None]
    # boundary pixels of thin or edge-on faces extrapolate the plane: clamp
    # to the face's own depth range (maximum then minimum: np.clip's result, at less cost per call)
    izv = [1.0 / z for z in poly[:, 2].tolist()]
    np.maximum(iz, np.float32(min(izv)), out=iz)
    np.minimum(iz, np.float32(max(izv)), out=iz)
    return iz


def _zbuffer_faces(K, size, pose, boxes: BoxSet, p: _Projection, roi, invz, sem, inst) -> None:
    """Merge the camera-facing faces into the inverse-depth buffer and the semantic / instance maps."""
    nc = p.nw @ pose.R.T                                            # (K, 6, 3) camera normals
    roi_list = None if roi is None else roi.tolist()
    for k in _truth_boxes(p, roi):
        m = p.keep[k]
        label, instance = boxes.label[m], boxes.inst[m]
        polys = p.cc[m][_FACES]                                     # (6, 4, 3) camera-frame faces
        front = bool(p.allfront[m])
        if front:
            uvs = p.uv[k][_FACES]                                   # (6, 4, 2) their pixel corners
            uvs_list = uvs.tolist()
        for f in np.nonzero(p.facing[k])[0].tolist():
            poly = polys[f]
            if front:
                uv = uvs[f]
                pu, pv = [c[0] for c in uvs_list[f]], [c[1] for c in uvs_list[f]]
            else:
                poly = _clip_near(poly)
                if len(poly) < 3:
                    continue
                uv = np.stack(_face_pixels(K, poly), -1)
                pu, pv = uv[:, 0].tolist(), uv[:, 1].tolist()
            rect = _face_rect(pu, pv, size, roi_list)
            if rect is None:
                continue
            iz = _face_inverse_depth(K, nc[k, f], poly, rect)
            if iz is None:
                continue
            x0, x1, y0, y1 = rect
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            pts = np.round((uv - np.array([x0, y0], np.float64)) * 16).astype(np.int32)
            cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=4)
            zb = invz[y0:y1, x0:x1]
            hit = mask.view(np.bool_) & (iz > zb)
            np.copyto(zb, iz, where=hit)
            np.copyto(sem[y0:y1, x0:x1], label, where=hit)
            np.copyto(inst[y0:y1, x0:x1], instance, where=hit)


def _draw_boxes(K, size, pose, boxes, lamp_bgr, lighting, truth, colour, invz, img, sem, inst, roi=None) -> dict:
    """Draw the boxes over the given buffers (see render)."""
    p = _project_boxes(K, size, pose, boxes) if len(boxes.center) else None
    if p is not None and colour:
        _paint_faces(img, K, pose, boxes, p, _face_colours(boxes, p, lighting, lamp_bgr))
    if p is not None and truth:
        _zbuffer_faces(K, size, pose, boxes, p, roi, invz, sem, inst)
    out: dict = {}
    if colour:
        out["image"] = img
    if truth:
        with np.errstate(divide="ignore"):
            depth = np.where(invz > 1.0 / SKY_DEPTH_M, 1.0 / np.maximum(invz, 1e-12), SKY_DEPTH_M)
        out[SEMANTIC] = sem
        out[DEPTH] = depth.astype(np.float32)
        out[INSTANCE] = inst
    return out


@functools.lru_cache(maxsize=16)
def _sky(width: int, height: int, lighting: Lighting) -> np.ndarray:
    """(H, W, 3) uint8 vertical sky gradient."""
    t = np.linspace(0.0, 1.0, height)[:, None]
    top, hor = np.array(lighting.sky_top, float), np.array(lighting.sky_horizon, float)
    g = (top * (1 - t) + hor * t).astype(np.uint8)[:, None, :]
    return np.ascontiguousarray(np.broadcast_to(g, (height, width, 3)))


class Photometric:
    """Exposure drift, colour gains and sensor noise, seeded per session.

    Noise comes from a small bank of precomputed frames (random offsets per
    frame) because drawing fresh Gaussian noise per pixel costs more than the
    whole render.
    """

    def __init__(self, size: tuple[int, int], seed: int, sigma: float = 3.0):
        w, h = size
        rng = np.random.default_rng(seed)
        self.rng = rng
        bank = rng.normal(0, sigma, (4, h, w, 3))
        self.pos = np.clip(bank, 0, 255).astype(np.uint8)
        self.neg = np.clip(-bank, 0, 255).astype(np.uint8)
        self.gains = 1.0 + rng.uniform(-0.06, 0.06, 3)

    def next_bank(self) -> int:
        """The noise frame of the next video frame (one draw per frame, in frame order)."""
        return int(self.rng.integers(0, len(self.pos)))

    def apply(self, img: np.ndarray, exposure: float, bank: int | None = None) -> np.ndarray:
        """Photometric effects of one frame; ``bank`` from next_bank, drawn here when None."""
        g = self.gains * exposure
        img = cv2.transform(img, np.diag(g))
        k = self.next_bank() if bank is None else int(bank)
        img = cv2.add(img, self.pos[k])
        return cv2.subtract(img, self.neg[(k + 1) % len(self.neg)])
