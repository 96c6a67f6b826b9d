"""`graphs` stage: per-sampled-frame Ego-Thing and Ego-Stuff graph inputs (schemas/graphs.py).

Per frame: node slot 0 is the ego (box = the whole frame at model size),
slots 1..K the frame's top-K tracked Things by detection score (ties: lower
track id first, so the order is deterministic); a Thing keeps its track id in
every frame, which is what lets the model and the interventions follow a
tracklet through a window.  Windows are assembled later from `labels`, so the
inputs are frames-derived only and a label change never invalidates graphs.

Spatial indicators (paper eq. 4): ``THING_ADJ[i, j] = 1[||p_i - p_j|| <= mu_thing]``
over valid nodes including the ego row/column, with self-loops for every
valid node (a node whose depth was invalid keeps only its self-loop), and
``STUFF_ADJ[s] = 1[STUFF_DIST[s] <= mu_stuff]`` for present Stuff classes.

Thresholds follow the depth artifact's kind:

- relative depth: the paper's mu_thing = 3.0 and mu_stuff = 0.6, in the
  relative unit of stages/unproject.py (depth of the ground at the ego pixel);
- metric depth: mu_thing = 10 m and mu_stuff = 2 m.  The relative unit is
  about 3.2 m for an HDD-like camera (80 deg HFOV, 1.5 m high, level:
  f h / (H / 2) = 0.596 W * 1.5 / (0.281 W)), so 3.0 and 0.6 relative units are
  9.5 m and 1.9 m; rounded, these are the metric defaults.  On SynthHDD the
  two settings connect a similar fraction of node pairs
  (bench/bench_perception.py prints both summaries).

The summary (stored in the manifest) reports the fraction of connected node
pairs so a user can see what a threshold does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.stage import Stage, StageContext
from schemas import depth as DP
from schemas import frames as FR
from schemas import tracks as TK
from schemas import graphs as GR
from schemas import unproject as UP
from schemas.labelspace import STUFF_CLASSES


@dataclass(frozen=True)
class GraphsParams:
    top_k: int = 20  # paper: most HDDS frames have no more than 20 objects
    mu_thing: float | None = None  # None = by depth kind (below)
    mu_stuff: float | None = None
    mu_thing_relative: float = 3.0  # paper
    mu_stuff_relative: float = 0.6  # paper
    mu_thing_metric: float = 10.0  # m; see module doc
    mu_stuff_metric: float = 2.0  # m


def thresholds(params: GraphsParams, depth_kind: str) -> tuple[float, float]:
    """(mu_thing, mu_stuff) for a depth kind, explicit params winning."""
    metric = depth_kind == DP.KIND_METRIC
    mu_t = params.mu_thing if params.mu_thing is not None else (
        params.mu_thing_metric if metric else params.mu_thing_relative)
    mu_s = params.mu_stuff if params.mu_stuff is not None else (
        params.mu_stuff_metric if metric else params.mu_stuff_relative)
    return float(mu_t), float(mu_s)


def select_top_k(frame: np.ndarray, track_id: np.ndarray, score: np.ndarray, n_frames: int,
                 k: int) -> np.ndarray:
    """(F, K) row indices of each frame's top-K detections by score, -1 for empty slots."""
    slots = np.full((n_frames, k), -1, dtype=np.int64)
    if frame.size == 0 or k == 0:
        return slots
    # sort by frame, then score descending, then track id ascending
    order = np.lexsort((track_id, -score.astype(np.float64), frame))
    f_sorted = frame[order]
    starts = np.searchsorted(f_sorted, np.arange(n_frames))
    rank = np.arange(len(order)) - starts[f_sorted]
    keep = rank < k
    slots[f_sorted[keep], rank[keep]] = order[keep]
    return slots


def object_slots(frame: np.ndarray, track_id: np.ndarray, score: np.ndarray, box: np.ndarray,
                 n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Every tracked box per frame: (F, M) track ids (EMPTY_TRACK_ID padded) and (F, M, 4) boxes,
    by descending score within a frame; M = the most boxes in one frame (at least 1)."""
    counts = np.bincount(frame, minlength=n_frames) if len(frame) else np.zeros(n_frames, np.int64)
    m = max(1, int(counts.max(initial=0)))
    tids = np.full((n_frames, m), GR.EMPTY_TRACK_ID, np.int64)
    boxes = np.zeros((n_frames, m, 4), np.float32)
    if len(frame):
        order = np.lexsort((track_id, -score, frame))
        f = frame[order]
        first = np.searchsorted(f, f, side="left")
        slot = np.arange(len(f)) - first
        tids[f, slot] = track_id[order]
        boxes[f, slot] = box[order]
    return tids, boxes


def _objects_of(track_ids: np.ndarray, object_of_track: dict) -> np.ndarray:
    """Object id of each track id of an array; padding (negative ids) is kept as it is."""
    out = track_ids.copy()
    real = track_ids >= 0
    if real.any():
        keys = np.array(sorted(object_of_track), np.int64)
        values = np.array([object_of_track[k] for k in keys], np.int64)
        out[real] = values[np.searchsorted(keys, track_ids[real])]
    return out


def adjacency(pos: np.ndarray, valid: np.ndarray, mu: float) -> np.ndarray:
    """(F, N, N) uint8 spatial indicator from positions (F, N, 3) and validity (F, N).

    Pairs of valid nodes with finite positions within ``mu`` are 1; every valid
    node has its self-loop; invalid nodes have an all-zero row and column.
    """
    with np.errstate(invalid="ignore"):  # unknown (NaN / inf) positions: never within mu
        diff = pos[:, :, None, :].astype(np.float64) - pos[:, None, :, :]
        dist = np.sqrt((diff ** 2).sum(-1))  # (F, N, N)
        adj = (dist <= mu) & valid[:, :, None] & valid[:, None, :]
    n = pos.shape[1]
    eye = np.eye(n, dtype=bool)[None]
    adj = np.where(eye, valid[:, :, None] & eye, adj)
    return adj.astype(np.uint8)


def connected_pair_fraction(adj: np.ndarray, valid: np.ndarray) -> tuple[float, int]:
    """Fraction of unordered pairs of valid nodes (i < j) that are connected, and the pair count."""
    iu = np.triu_indices(adj.shape[1], k=1)
    both = valid[:, iu[0]] & valid[:, iu[1]]
    pairs = int(both.sum())
    linked = int((adj[:, iu[0], iu[1]].astype(bool) & both).sum())
    return (linked / pairs if pairs else 0.0), pairs


def merge_things(things: pd.DataFrame, tracks: pd.DataFrame, n_frames: int, clip_id: str) -> pd.DataFrame:
    """unproject's Thing rows with their tracker boxes and object ids (TK.BOX_COLUMNS, TK.COL_OBJECT_ID).

    ``tracks`` has the unproject frame / track-id column names; every Thing row must have
    exactly one tracks row and a frame below ``n_frames``.
    """
    try:
        things = things.merge(tracks, on=[UP.COL_FRAME, UP.COL_TRACK_ID], how="left", validate="one_to_one")
    except pd.errors.MergeError:
        raise ValueError(f"clip {clip_id}: the tracks table has a track twice in one frame") from None
    if len(things) and things[list(TK.BOX_COLUMNS)].isna().any().any():
        raise ValueError(f"clip {clip_id}: unproject rows without a tracks row; the artifacts are inconsistent")
    if len(things) and (things[UP.COL_FRAME].max() >= n_frames):
        raise ValueError(f"clip {clip_id}: unproject has frame {things[UP.COL_FRAME].max()} but frames has {n_frames}")
    return things


@dataclass(frozen=True)
class ClipGraphs:
    """Every array of a `graphs` artifact except the Stuff masks (copied from unproject as they are),
    keyed by its schemas/graphs.py name, and the Thing rows' frames (for the summary)."""

    arrays: dict[str, np.ndarray]
    thing_frames: np.ndarray  # (R,) int64


def build_graphs(things: pd.DataFrame, object_of_track: dict, ego_pos: np.ndarray, stuff_present: np.ndarray,
                 stuff_dist: np.ndarray, n: int, model_size: list[int], perception: list[int], top_k: int,
                 mu_t: float, mu_s: float) -> ClipGraphs:
    """The graphs of a clip's n frames from its merged Thing rows (merge_things), the ego's
    position (n, 3) and the Stuff presence / distance (n, S) of unproject: pure compute."""
    sx, sy = model_size[0] / perception[0], model_size[1] / perception[1]
    frame = things[UP.COL_FRAME].to_numpy(np.int64)
    tid = things[UP.COL_TRACK_ID].to_numpy(np.int64)
    score = things[UP.COL_SCORE].to_numpy(np.float32)
    k = int(top_k)
    slots = select_top_k(frame, tid, score, n, k)  # (F, K)
    filled = slots >= 0
    rows = np.where(filled, slots, 0)
    nn = k + 1

    node_tid = np.full((n, nn), GR.EMPTY_TRACK_ID, dtype=np.int64)
    node_valid = np.zeros((n, nn), dtype=bool)
    node_class = np.full((n, nn), -1, dtype=np.int8)
    node_score = np.zeros((n, nn), dtype=np.float32)
    node_box = np.zeros((n, nn, 4), dtype=np.float32)
    node_pos = np.zeros((n, nn, 3), dtype=np.float32)

    node_tid[:, 0] = GR.EGO_TRACK_ID
    node_valid[:, 0] = True
    node_score[:, 0] = 1.0
    node_box[:, 0] = [0.0, 0.0, model_size[0], model_size[1]]
    node_pos[:, 0] = np.asarray(ego_pos, dtype=np.float32)
    box = np.zeros((0, 4))
    if len(things):
        box = things[list(TK.BOX_COLUMNS)].to_numpy(np.float64) * np.array([sx, sy, sx, sy])
        box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, model_size[0])
        box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, model_size[1])
    if len(things) and k:
        pos = things[list(UP.POS_COLUMNS)].to_numpy(np.float32)
        pos = np.where(things[UP.COL_VALID].to_numpy(bool)[:, None], pos, np.nan)
        node_tid[:, 1:] = np.where(filled, tid[rows], GR.EMPTY_TRACK_ID)
        node_valid[:, 1:] = filled
        node_class[:, 1:] = np.where(filled, things[UP.COL_CLASS_ID].to_numpy(np.int8)[rows], -1)
        node_score[:, 1:] = np.where(filled, score[rows], 0.0)
        node_box[:, 1:] = np.where(filled[..., None], box[rows], 0.0)
        node_pos[:, 1:] = np.where(filled[..., None], pos[rows], 0.0)  # NaN: detected, depth invalid
    object_tid, object_box = object_slots(frame, tid, score, box, n)
    node_object_id = node_tid.copy()
    node_object_id[:, 1:] = _objects_of(node_tid[:, 1:], object_of_track)
    stuff_present = np.asarray(stuff_present, dtype=np.uint8)
    stuff_dist = np.asarray(stuff_dist, dtype=np.float32)
    return ClipGraphs(arrays={
        GR.NODE_TRACK_ID: node_tid, GR.NODE_VALID: node_valid.astype(np.uint8), GR.NODE_CLASS: node_class,
        GR.NODE_SCORE: node_score, GR.NODE_BOX: node_box, GR.NODE_POS: node_pos,
        GR.THING_ADJ: adjacency(node_pos, node_valid, mu_t),  # (F, N, N)
        GR.NODE_OBJECT_ID: node_object_id, GR.OBJECT_ID: _objects_of(object_tid, object_of_track),
        GR.OBJECT_TRACK_ID: object_tid, GR.OBJECT_BOX: object_box,
        GR.STUFF_PRESENT: stuff_present, GR.STUFF_DIST: stuff_dist,
        GR.STUFF_ADJ: ((stuff_dist <= mu_s) & stuff_present.astype(bool)).astype(np.uint8),
    }, thing_frames=frame)


def graphs_summary(graphs: ClipGraphs, n: int, top_k: int) -> dict:
    """What a threshold does: connected node pairs, Ego-Thing and Ego-Stuff connections, nodes per frame."""
    a = graphs.arrays
    thing_adj, node_valid = a[GR.THING_ADJ], a[GR.NODE_VALID].astype(bool)
    frac, pairs = connected_pair_fraction(thing_adj, node_valid)
    n_things = node_valid[:, 1:].sum()
    frame = graphs.thing_frames
    per_frame = np.bincount(frame, minlength=n) if len(frame) else np.zeros(n, dtype=np.int64)
    present = a[GR.STUFF_PRESENT].astype(bool)
    return {
        "connected_pair_fraction": round(frac, 4),
        "node_pairs": pairs,
        "ego_thing_connected_fraction": round(float(thing_adj[:, 0, 1:].sum() / n_things), 4) if n_things else 0.0,
        "stuff_connected_fraction": round(float(a[GR.STUFF_ADJ][present].mean()), 4) if present.any() else 0.0,
        "mean_thing_nodes": round(float(n_things / n), 3) if n else 0.0,
        "frames_over_top_k": int((per_frame > top_k).sum()),
    }


def write_graphs(out, graphs: ClipGraphs, stuff_mask, n: int, attrs: dict) -> None:
    """Write the arrays chunked by window, copy unproject's Stuff masks chunk by chunk, set the attrs."""
    chunk = max(1, min(n, FR.WINDOW_CHUNK))
    for name, array in graphs.arrays.items():
        out.write_array(name, array, chunks=(chunk, *array.shape[1:]))
    s = len(STUFF_CLASSES)
    masks = out.create_array(GR.STUFF_MASK, shape=(n, s, GR.MASK_SIZE, GR.MASK_SIZE), dtype="uint8",
                             chunks=(chunk, s, GR.MASK_SIZE, GR.MASK_SIZE))
    for start in range(0, n, FR.WINDOW_CHUNK):
        masks[start:start + FR.WINDOW_CHUNK] = np.asarray(stuff_mask[start:start + FR.WINDOW_CHUNK])
    out.set_attrs(**attrs)


def run(ctx: StageContext) -> dict:
    p: GraphsParams = ctx.params
    if p.top_k < 0:
        raise ValueError(f"graphs: top_k must be >= 0, got {p.top_k}")
    clip_id = ctx.clip.clip_id if ctx.clip else "?"
    un, frames = ctx.inputs["unproject"], ctx.inputs["frames"]
    uattrs, fattrs = un.attrs(), frames.attrs()
    kind = uattrs[UP.ATTR_DEPTH_KIND]
    mu_t, mu_s = thresholds(p, kind)
    n = frames.table(FR.INDEX_TABLE).num_rows
    perception = [int(x) for x in fattrs[FR.ATTR_PERCEPTION_SIZE]]
    model_size = [int(x) for x in fattrs.get(FR.ATTR_MODEL_SIZE, (224, 224))]

    # Thing rows come from unproject (one per tracks row, with 3D position); the
    # tracks table is an input so that node boxes are the tracker's own boxes.
    tracks = ctx.inputs["tracks"].table(TK.TRACKS_TABLE, columns=[TK.COL_FRAME, TK.COL_TRACK_ID, TK.COL_OBJECT_ID,
                                                                 *TK.BOX_COLUMNS])
    tracks = tracks.to_pandas().rename(columns={TK.COL_FRAME: UP.COL_FRAME, TK.COL_TRACK_ID: UP.COL_TRACK_ID})
    # the object (stitched tracklets) of each track: the unit an intervention removes
    object_of_track = dict(zip(tracks[UP.COL_TRACK_ID].to_numpy(np.int64), tracks[TK.COL_OBJECT_ID].to_numpy(np.int64)))
    things = merge_things(un.table(UP.THINGS_TABLE).to_pandas(), tracks, n, clip_id)

    graphs = build_graphs(things, object_of_track, un.array(UP.EGO_POS)[:], un.array(UP.STUFF_PRESENT)[:],
                          un.array(UP.STUFF_DIST)[:], n, model_size, perception, p.top_k, mu_t, mu_s)
    write_graphs(ctx.out, graphs, un.array(UP.STUFF_MASK), n, {
        GR.ATTR_TOP_K: int(p.top_k),
        GR.ATTR_MU_THING: mu_t,
        GR.ATTR_MU_STUFF: mu_s,
        GR.ATTR_DEPTH_KIND: kind,
        GR.ATTR_MODEL_SIZE: model_size,
        GR.ATTR_PERCEPTION_SIZE: perception,
        GR.ATTR_STUFF_CLASSES: list(STUFF_CLASSES),
    })
    return {"frames": n, "depth_kind": kind, "mu_thing": mu_t, "mu_stuff": mu_s,
            **graphs_summary(graphs, n, int(p.top_k))}


STAGE = Stage(
    name="graphs",
    run=run,
    version="2",
    inputs=("unproject", "tracks", "frames"),
    params=GraphsParams,
    schema_version=GR.SCHEMA_VERSION,
    description="per-frame top-K Thing nodes + ego, spatial indicators, 28x28 Stuff masks",
)
