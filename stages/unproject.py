"""`unproject` stage: Things and ego in 3D, Ego-Stuff 28x28 masks and distances to ego.

Paper (sec. 4.2): a Thing's 3D position is its box centre unprojected with the
depth at that pixel, ``[x y z]^T = depth(u, v) K^-1 [u v 1]^T``; the ego is the
unprojected middle-bottom pixel; for each Stuff class the binary mask is
downsampled to 28x28, every mask cell is unprojected, and the minimum 3D
distance to the ego is kept.

Choices where the paper is silent:

- Maps: depth and labels are read at the depth map's size (labels resized with
  nearest neighbour if they differ); boxes (perception px) are scaled to it.
  The camera is the one the `depth` stage recorded (attr ``camera``), so both
  stages always agree on intrinsics.
- ``position``: ``center`` (paper), ``median`` (median depth over the box's
  pixels that segmentation labels with the detection's class, or over the whole
  box when fewer than ``median_min_pixels`` are; robust to a centre pixel that
  hits the background between a pedestrian's legs), ``bottom`` (depth at the
  box's bottom-centre pixel, i.e. where the object stands on the road: the only
  correct choice for `ground-plane` depth), ``auto`` = ``bottom`` for
  `ground-plane` depth, ``center`` otherwise.  The unprojected pixel is always
  the box centre.
- Relative depth (MiDaS-like inverse depth ``inv``, unknown scale and shift):
  the relative depth is ``inv_ego / inv`` where ``inv_ego`` is the median of
  ``inv`` over a small patch around the ego pixel, so the ego pixel sits at
  relative depth 1 (the ground just in front of the car; about 3 m for an
  HDD-like camera) and positions are in those units.  This keeps the paper's
  thresholds (mu 3.0 / 0.6) meaningful whatever the model's output scale.
- 28x28 grid: it covers the whole frame (the model sees the frame squashed to
  224x224 and Mixed_3c is 28x28 over it).  A cell belongs to a class's mask
  when at least ``mask_threshold`` of its pixels have that class (0.1 keeps
  thin lane markings and small traffic lights, drops boundary noise).  The 3D
  point of a mask cell is the mean of the 3D points of that class's pixels in
  the cell (exact, one bincount per coordinate), not the cell centre, which may
  lie on another class.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from pipeline.stage import Stage, StageContext
from schemas import depth as DP
from schemas import frames as FR
from schemas import segmentation as SG
from schemas import tracks as TK
from schemas import unproject as UP
from schemas.labelspace import LABEL_INDEX, STUFF_CLASSES, STUFF_INDEX, THING_CLASSES
from stages.perception.camera import Camera, camera_from_dict

POSITIONS = ("auto", "center", "median", "bottom")


@dataclass(frozen=True)
class UnprojectParams:
    position: str = "auto"  # center (paper) | median | bottom | auto (see module doc)
    median_min_pixels: int = 4  # fewer class pixels in the box -> median over the whole box
    mask_threshold: float = 0.1  # fraction of a 28x28 cell's pixels for the class to own it
    relative_patch: float = 0.03  # half-size (fraction of W and of H) of the ego patch for relative depth


# -- pure functions ------------------------------------------------------------
def relative_depth(inv: np.ndarray, patch: float = 0.03) -> np.ndarray:
    """(H, W) relative inverse depth -> relative depth with the ego patch at 1.

    Non-positive inverse depth (behind the far field after an unknown shift)
    becomes ``inf``.
    """
    h, w = inv.shape
    ph, pw = max(1, int(round(patch * h))), max(1, int(round(patch * w)))
    region = inv[h - ph:, max(0, w // 2 - pw): w // 2 + pw]
    ref = float(np.median(region))
    if not np.isfinite(ref) or ref <= 0:
        ref = float(np.nanmax(inv)) if np.isfinite(inv).any() else 1.0
    inv = inv.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(inv > 0, ref / inv, np.inf)


def ego_pixel(size: tuple[int, int]) -> tuple[float, float]:
    """Middle-bottom pixel centre (u, v) of a (W, H) map (pixel centres at integers)."""
    w, h = size
    return float(w // 2), float(h - 1)


def _pix(coord: np.ndarray, limit: int) -> np.ndarray:
    return np.clip(np.round(coord).astype(np.int64), 0, limit - 1)


def thing_depths(depth: np.ndarray, labels: np.ndarray | None, boxes: np.ndarray, class_names,
                 mode: str, median_min_pixels: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth per box and the pixel it is attached to.

    ``depth`` (H, W) depth-like map, ``labels`` (H, W) uint8 or None, ``boxes``
    (N, 4) xyxy in map px.  Returns ``u, v`` (N,) box centres and ``z`` (N,).
    """
    h, w = depth.shape
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    u = (boxes[:, 0] + boxes[:, 2]) / 2.0
    v = (boxes[:, 1] + boxes[:, 3]) / 2.0
    if mode == "center":
        z = depth[_pix(v, h), _pix(u, w)].astype(np.float64)
    elif mode == "bottom":
        vb = boxes[:, 3]  # the box's bottom edge: where the object stands
        z = depth[_pix(vb, h), _pix(u, w)].astype(np.float64)
    elif mode == "median":
        z = np.empty(len(boxes))
        for i, (x1, y1, x2, y2) in enumerate(boxes):
            c0, c1 = int(np.clip(np.floor(x1), 0, w - 1)), int(np.clip(np.ceil(x2), 1, w))
            r0, r1 = int(np.clip(np.floor(y1), 0, h - 1)), int(np.clip(np.ceil(y2), 1, h))
            patch = depth[r0:max(r1, r0 + 1), c0:max(c1, c0 + 1)]
            if labels is not None:
                own = labels[r0:max(r1, r0 + 1), c0:max(c1, c0 + 1)] == LABEL_INDEX.get(class_names[i], 255)
                if own.sum() >= median_min_pixels:
                    patch = patch[own]
            vals = patch[np.isfinite(patch)]
            z[i] = float(np.median(vals)) if vals.size else np.inf
    else:
        raise ValueError(f"unproject: position must be one of {POSITIONS[1:]}, got {mode!r}")
    return u, v, z


class StuffGrid:
    """Precomputed 28x28 cell index of every pixel of an (H, W) map."""

    def __init__(self, size: tuple[int, int], cells: int = UP.MASK_SIZE):
        w, h = size
        self.size = (w, h)
        self.cells = cells
        rows = (np.arange(h) * cells) // h
        cols = (np.arange(w) * cells) // w
        self.cell = (rows[:, None] * cells + cols[None, :]).ravel()  # (H*W,) int64 cell id
        self.n_cells = cells * cells
        self.pixels_per_cell = np.bincount(self.cell, minlength=self.n_cells).astype(np.float64)
        us, vs = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        self.u, self.v = us.ravel(), vs.ravel()  # (H*W,) pixel centres
        # label index -> stuff slot (0..S-1), -1 for other labels
        self.slot = np.full(256, len(STUFF_INDEX), dtype=np.int64)
        self.slot[np.asarray(STUFF_INDEX)] = np.arange(len(STUFF_INDEX))
        self._centred = None

    def stuff(self, labels: np.ndarray, depth: np.ndarray, camera: Camera, ego: np.ndarray, threshold: float):
        """Masks (S, 28, 28) uint8, present (S,) uint8, min distance to ego (S,) float32.

        ``labels`` (H, W) uint8, ``depth`` (H, W) depth-like map (non-finite =
        invalid), ``ego`` (3,).  The 3D point of an owned cell is the mean of
        the unprojected points of the class's pixels in it, computed from
        per-cell sums of z, z*(u - cx) and z*(v - cy) (unprojection is linear
        in depth), never materialising a point per pixel.
        """
        if self._centred is not camera:  # u - cx, v - cy for this camera, cached
            self.du, self.dv = self.u - camera.cx, self.v - camera.cy
            self._centred = camera
        n_s = len(STUFF_INDEX)
        # every pixel gets a joint (slot, cell) key; non-stuff pixels go to a spare slot n_s
        # (full-size arrays and weights instead of boolean selection: several times faster)
        key = self.slot[labels.ravel()] * self.n_cells + self.cell  # (H*W,)
        n = (n_s + 1) * self.n_cells
        z = depth.ravel().astype(np.float64)
        ok = np.isfinite(z) & (z > 0)
        z = np.where(ok, z, 0.0)
        count = np.bincount(key, minlength=n)[: n_s * self.n_cells].reshape(n_s, self.n_cells)
        fcount = np.bincount(key, weights=ok, minlength=n)[: n_s * self.n_cells].reshape(n_s, self.n_cells)
        sz = np.bincount(key, weights=z, minlength=n)[: n_s * self.n_cells]
        sx = np.bincount(key, weights=z * self.du, minlength=n)[: n_s * self.n_cells] / camera.fx
        sy = np.bincount(key, weights=z * self.dv, minlength=n)[: n_s * self.n_cells] / camera.fy
        sums = np.stack([sx, sy, sz], axis=-1).reshape(n_s, self.n_cells, 3)
        mask = count / self.pixels_per_cell[None, :] >= threshold  # (S, cells)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = sums / fcount[..., None]  # (S, cells, 3)
        dist = np.linalg.norm(mean - np.asarray(ego, dtype=np.float64)[None, None, :], axis=-1)
        dist = np.where(mask & (fcount > 0), dist, np.inf)
        masks = mask.reshape(n_s, self.cells, self.cells).astype(np.uint8)
        return masks, mask.any(axis=1).astype(np.uint8), dist.min(axis=1).astype(np.float32)


# -- stage ---------------------------------------------------------------------
def _resolve_position(position: str, depth_backend: str) -> str:
    if position not in POSITIONS:
        raise ValueError(f"unproject: params.position must be one of {POSITIONS}, got {position!r}")
    if position == "auto":
        return "bottom" if depth_backend == "ground-plane" else "center"
    return position


def _tracks_frame(tracks) -> dict:
    """The tracks table's columns as numpy arrays, keyed by column name, and "box" (n, 4)."""
    cols = {
        TK.COL_FRAME: tracks[TK.COL_FRAME].to_numpy(zero_copy_only=False).astype(np.int64),
        TK.COL_TRACK_ID: tracks[TK.COL_TRACK_ID].to_numpy(zero_copy_only=False).astype(np.int64),
        TK.COL_CLASS_ID: tracks[TK.COL_CLASS_ID].to_numpy(zero_copy_only=False).astype(np.int64),
        TK.COL_SCORE: tracks[TK.COL_SCORE].to_numpy(zero_copy_only=False).astype(np.float32),
        "box": np.stack([tracks[c].to_numpy(zero_copy_only=False).astype(np.float64) for c in TK.BOX_COLUMNS],
                        axis=1).reshape(-1, 4),
    }
    return cols


@dataclass(frozen=True)
class FrameUnprojection:
    """One frame in 3D: the ego, the Stuff masks and distances, and each given box's position."""

    ego: np.ndarray            # (3,)
    stuff_mask: np.ndarray     # (S, 28, 28) uint8
    stuff_present: np.ndarray  # (S,) uint8
    stuff_dist: np.ndarray     # (S,) float32, inf where absent
    u: np.ndarray              # (r,) the unprojected pixel of each box (depth-map px)
    v: np.ndarray
    z: np.ndarray              # (r,) its depth (NaN / <= 0: invalid)
    xyz: np.ndarray            # (r, 3), NaN where the depth is invalid


def unproject_frame(dmap: np.ndarray, labels: np.ndarray, boxes: np.ndarray, class_names: np.ndarray,
                    camera: Camera, grid: StuffGrid, quantity: str, position: str,
                    p: UnprojectParams) -> FrameUnprojection:
    """Unproject one frame: ``dmap`` (H, W) as the depth artifact stores it, ``labels`` the
    segmentation (resized to (H, W) here), ``boxes`` (r, 4) at depth-map px with their classes."""
    import cv2  # only where the task runs: declaring the stage stays light

    h, w = dmap.shape
    if quantity == DP.QUANTITY_INVERSE_DEPTH:
        dmap = relative_depth(dmap, p.relative_patch)
    if labels.shape != (h, w):
        labels = cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)
    ego_u, ego_v = ego_pixel((w, h))
    ego = camera.unproject(ego_u, ego_v, dmap[int(ego_v), int(ego_u)])  # (3,)
    masks, present, dist = grid.stuff(labels, dmap, camera, ego, p.mask_threshold)
    if not len(boxes):
        empty = np.zeros(0, np.float32)
        return FrameUnprojection(ego, masks, present, dist, empty, empty, empty, np.zeros((0, 3), np.float32))
    u, v, z = thing_depths(dmap, labels, boxes, class_names, position, p.median_min_pixels)
    ok = np.isfinite(z) & (z > 0)
    return FrameUnprojection(ego, masks, present, dist, u, v, z, camera.unproject(u, v, np.where(ok, z, np.nan)))


def _read_camera(depth_attrs: dict, seg_attrs: dict, map_size: tuple[int, int],
                 clip_id: str) -> tuple[Camera, tuple[int, int]]:
    """The depth stage's camera at the depth map's size and the perception size the boxes are in."""
    if not depth_attrs.get(DP.ATTR_CAMERA):
        raise ValueError(f"clip {clip_id}: depth artifact has no '{DP.ATTR_CAMERA}' attr; rebuild it")
    camera = camera_from_dict(depth_attrs[DP.ATTR_CAMERA], where=f"depth artifact of clip {clip_id}")
    if tuple(camera.size) != tuple(map_size):
        camera = camera.scaled(map_size)
    perception = depth_attrs.get(DP.ATTR_PERCEPTION_SIZE, seg_attrs.get(SG.ATTR_PERCEPTION_SIZE))
    return camera, tuple(int(x) for x in perception)


def _things_table(cols: dict, order: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray,
                  xyz: np.ndarray) -> pa.Table:
    """THINGS_TABLE: the tracks rows in frame order with their unprojection."""
    return pa.table(
        {
            UP.COL_FRAME: pa.array(cols[TK.COL_FRAME][order].astype(np.int32)),
            UP.COL_TRACK_ID: pa.array(cols[TK.COL_TRACK_ID][order]),
            UP.COL_CLASS_ID: pa.array(cols[TK.COL_CLASS_ID][order].astype(np.int8)),
            UP.COL_SCORE: pa.array(cols[TK.COL_SCORE][order]),
            UP.COL_U: pa.array(u),
            UP.COL_V: pa.array(v),
            UP.COL_DEPTH: pa.array(z.astype(np.float32)),
            UP.COL_X: pa.array(xyz[:, 0]),
            UP.COL_Y: pa.array(xyz[:, 1]),
            UP.COL_Z: pa.array(xyz[:, 2]),
            UP.COL_VALID: pa.array(np.isfinite(xyz).all(axis=1)),
        },
        schema=UP.THINGS_SCHEMA,
    )


def run(ctx: StageContext) -> dict:
    p: UnprojectParams = ctx.params
    clip_id = ctx.clip.clip_id if ctx.clip else "?"
    depth_r, seg_r, tracks_r = ctx.inputs["depth"], ctx.inputs["segmentation"], ctx.inputs["tracks"]
    dattrs, sattrs = depth_r.attrs(), seg_r.attrs()
    kind = dattrs[DP.ATTR_KIND]
    quantity = dattrs.get(DP.ATTR_QUANTITY, DP.QUANTITY_DEPTH if kind == DP.KIND_METRIC else DP.QUANTITY_INVERSE_DEPTH)
    position = _resolve_position(p.position, dattrs.get(DP.ATTR_BACKEND, ""))
    depth_arr, label_arr = depth_r.array(DP.DEPTH), seg_r.array(SG.LABEL_MAP)
    n, h, w = depth_arr.shape
    if label_arr.shape[0] != n:
        raise ValueError(f"clip {clip_id}: depth has {n} frames but segmentation has {label_arr.shape[0]}")
    camera, perception = _read_camera(dattrs, sattrs, (w, h), clip_id)
    sx, sy = w / perception[0], h / perception[1]

    cols = _tracks_frame(tracks_r.table(TK.TRACKS_TABLE))
    track_frames = cols[TK.COL_FRAME]
    if len(track_frames) and (track_frames.min() < 0 or track_frames.max() >= n):
        raise ValueError(f"clip {clip_id}: tracks reference frames {track_frames.min()}..{track_frames.max()} "
                         f"outside the clip's {n} sampled frames")
    order = np.argsort(track_frames, kind="stable")
    bounds = np.searchsorted(track_frames[order], np.arange(n + 1))
    class_names = np.asarray([THING_CLASSES[c] if 0 <= c < len(THING_CLASSES) else "" for c in cols[TK.COL_CLASS_ID]])

    grid = StuffGrid((w, h))
    n_stuff, chunk = len(STUFF_CLASSES), max(1, min(n, FR.WINDOW_CHUNK))
    ego_pos = np.zeros((n, 3), dtype=np.float32)
    stuff_mask = ctx.out.create_array(UP.STUFF_MASK, shape=(n, n_stuff, UP.MASK_SIZE, UP.MASK_SIZE), dtype="uint8",
                                      chunks=(chunk, n_stuff, UP.MASK_SIZE, UP.MASK_SIZE))
    stuff_present = np.zeros((n, n_stuff), dtype=np.uint8)
    stuff_dist = np.full((n, n_stuff), np.inf, dtype=np.float32)
    m = len(order)
    out_u, out_v, out_z = np.zeros(m, np.float32), np.zeros(m, np.float32), np.zeros(m, np.float32)
    out_xyz = np.full((m, 3), np.nan, dtype=np.float32)
    for start in range(0, n, FR.WINDOW_CHUNK):  # a window-sized block of maps in memory at a time
        stop = min(n, start + FR.WINDOW_CHUNK)
        dblock = np.asarray(depth_arr[start:stop], dtype=np.float32)  # (b, H, W)
        lblock = np.asarray(label_arr[start:stop])  # (b, Hs, Ws) uint8
        masks = np.zeros((stop - start, n_stuff, UP.MASK_SIZE, UP.MASK_SIZE), dtype=np.uint8)
        for j, f in enumerate(range(start, stop)):
            rows = order[bounds[f]:bounds[f + 1]]
            one = unproject_frame(dblock[j], lblock[j], cols["box"][rows] * np.array([sx, sy, sx, sy]),
                                  class_names[rows], camera, grid, quantity, position, p)
            ego_pos[f], masks[j], stuff_present[f], stuff_dist[f] = one.ego, one.stuff_mask, one.stuff_present, \
                one.stuff_dist
            sel = slice(bounds[f], bounds[f + 1])
            out_u[sel], out_v[sel], out_z[sel], out_xyz[sel] = one.u / sx, one.v / sy, one.z, one.xyz
        stuff_mask[start:stop] = masks

    table = _things_table(cols, order, out_u, out_v, out_z, out_xyz)
    ctx.out.write_table(UP.THINGS_TABLE, table, schema=UP.THINGS_SCHEMA)
    ctx.out.write_array(UP.EGO_POS, ego_pos, chunks=(chunk, 3))
    ctx.out.write_array(UP.STUFF_PRESENT, stuff_present, chunks=(chunk, n_stuff))
    ctx.out.write_array(UP.STUFF_DIST, stuff_dist, chunks=(chunk, n_stuff))
    unit = ("metres" if kind == DP.KIND_METRIC else
            "relative: inverse depth normalised so the ego patch (middle-bottom) has depth 1")
    ctx.out.set_attrs(**{
        UP.ATTR_DEPTH_KIND: kind,
        UP.ATTR_POSITION: position,
        UP.ATTR_CAMERA: camera.to_dict(),
        UP.ATTR_MAP_SIZE: [w, h],
        UP.ATTR_PERCEPTION_SIZE: list(perception),
        UP.ATTR_STUFF_CLASSES: list(STUFF_CLASSES),
        UP.ATTR_RELATIVE_UNIT: unit,
    })
    return {
        "frames": n,
        "things": int(m),
        "valid_things": int(table[UP.COL_VALID].to_numpy().sum()),
        "depth_kind": kind,
        "position": position,
        "stuff_present_fraction": {c: round(float(stuff_present[:, i].mean()), 4) if n else 0.0
                                   for i, c in enumerate(STUFF_CLASSES)},
    }


STAGE = Stage(
    name="unproject",
    run=run,
    version="1",
    inputs=("tracks", "depth", "segmentation"),
    params=UnprojectParams,
    schema_version=UP.SCHEMA_VERSION,
    description="Thing and ego 3D positions, Ego-Stuff 28x28 masks and min distance to ego",
)
