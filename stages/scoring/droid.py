"""DROID causal inference (paper Algorithm 2): Go score after removing each tracklet.

For one window the model sees 1 + N inputs: the window untouched (row 0) and,
for each of the N distinct tracklets present in any frame, the window with that
tracklet removed.  ``intervention_batch`` (stages.driver_model.intervention —
the same function training uses, so train- and test-time interventions cannot
drift apart) builds the 1 + N rows; they go through the model in chunks of
``chunk_size`` rows so that memory is bounded whatever N is.

``score_window_sequential`` is the slow reference — one forward per
intervention through ``remove_tracklet`` — that the batched path must match to
floating-point tolerance (tests/stages/test_score.py).  ``score_window_incremental``
gives the same result recomputing only what each removal reaches: per layer for I3D
backbones (stages/driver_model/incremental.py; tests/driver_model/test_incremental.py), per
frame for the per-frame MobileNetV2 (stages/driver_model/frame_features.py;
tests/driver_model/test_frame_features.py), and ``intervention_scorer`` picks a path for
the score stage from what bench/bench_score.py and bench/bench_shared_windows.py measured
on CPU.

Candidates (docs/MODEL.md) are the tracklets that are a valid node -- matched to a
detection -- at the window's last (label) frame; only they can be the pick.
Every present tracklet is still removed (its Δ is reported), but the placebo
rows (stages/scoring/placebo.py) are built for candidates only, so a window
costs 1 + N + C rows.  The risk object is argmax over candidates of
go_removed; the correlation baselines use the row-0 ego attention
(stages/scoring/baselines.py).  Boxes are reported at the last frame of the
window in which the tracklet is a valid node (for a candidate: the label
frame's detection), at model size; the score stage scales them to source px.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import torch

from stages.driver_model.batch import WindowBatch
from stages.driver_model.intervention import intervention_batch, remove_boxes, remove_tracklet
from stages.scoring import DEFAULT_CHUNK_SIZE
from stages.scoring.baselines import tracklet_attention
from stages.scoring.placebo import placebo_boxes


@dataclass(frozen=True)
class WindowScores:
    """Model outputs for one window and its interventions (N = tracklets present)."""

    track_ids: np.ndarray        # (N,) int64, ascending
    go_baseline: float           # P(go), no intervention
    p_stop_baseline: float
    intention_prob: np.ndarray   # (C_int,) float32, no intervention
    go_removed: np.ndarray       # (N,) float32, P(go) with tracklet k removed
    attention: np.ndarray        # (N,) float32, correlation score (mean ego attention)
    box_model: np.ndarray        # (N, 4) float32 xyxy model px, last frame where present
    last_frame: np.ndarray       # (N,) int32, window frame (0..T-1) the box comes from
    frames_present: np.ndarray   # (N,) int16
    candidate: np.ndarray        # (N,) bool, a valid node at the last frame
    attention_last: np.ndarray   # (N,) float32, ego attention at the last graph step (0 if absent)
    hole_area: np.ndarray        # (N,) float32, sum over frames of its box area (model px^2)
    go_placebo: np.ndarray       # (N,) float32, P(go) with its placebo removed (NaN: none built)
    placebo_clear: np.ndarray    # (N,) bool, the placebo touched no object
    readout_last: np.ndarray | None = None   # (N,) float32 attention read-out at the last frame
    #                                          (attention variants; 0 if absent there), else None

    @property
    def risk_index(self) -> int | None:
        """Index of the DROID risk object (argmax of go_removed over candidates), None if none."""
        if not self.candidate.any():
            return None
        return int(np.argmax(np.where(self.candidate, self.go_removed, -np.inf)))


def present_tracklets(window: WindowBatch) -> np.ndarray:
    """Distinct track ids (>= 0) that are valid nodes in some frame of the window, ascending."""
    tid = window.node_object[0]  # (T, N)
    valid = window.node_valid[0] & (tid >= 0)
    return np.unique(tid[valid].cpu().numpy()).astype(np.int64)


def _tracklet_geometry(window: WindowBatch, track_ids: np.ndarray):
    tid = window.node_object[0].cpu().numpy()      # (T, N)
    valid = window.node_valid[0].cpu().numpy()       # (T, N)
    box = window.node_box[0].cpu().numpy()           # (T, N, 4)
    objects = _object_arrays(window)   # converted once, not once per tracklet
    boxes = np.zeros((len(track_ids), 4), np.float32)
    last = np.zeros(len(track_ids), np.int32)
    count = np.zeros(len(track_ids), np.int16)
    area = np.zeros(len(track_ids), np.float32)
    for i, k in enumerate(track_ids):
        t_idx, n_idx = np.nonzero((tid == k) & valid)
        j = int(np.argmax(t_idx))  # latest frame; a tracklet occupies one slot per frame
        boxes[i], last[i], count[i] = box[t_idx[j], n_idx[j]], t_idx[j], len(t_idx)
        b = object_boxes(tid, valid, box, objects, int(k))
        b = b[np.isfinite(b).all(axis=1)]
        area[i] = float(np.sum(np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)))
    return boxes, last, count, area, tid, valid


def tracklet_boxes(window: WindowBatch, track_id: int) -> np.ndarray:
    """(T, 4) float32 box of one object per frame of a B=1 window (its node box, else its first
    object box: the frames where it is tracked but not among the top-K nodes), NaN where absent."""
    return object_boxes(window.node_object[0].cpu().numpy(), window.node_valid[0].cpu().numpy(),
                         window.node_box[0].cpu().numpy(), _object_arrays(window), track_id)


def _object_arrays(window: WindowBatch):
    """(object ids (T, M), object boxes (T, M, 4)) of a B=1 window as numpy, or None."""
    if window.object_id is None:
        return None
    return window.object_id[0].cpu().numpy(), window.object_box[0].cpu().numpy()


def object_boxes(tid, valid, box, objects, track_id: int) -> np.ndarray:
    """(T, 4) boxes of one object from (T, N) node objects, validity, (T, N, 4) node boxes and
    (object ids (T, M), object boxes (T, M, 4)) or None; NaN where absent."""
    out = np.full((tid.shape[0], 4), np.nan, np.float32)
    if objects is not None:
        oid, obox = objects
        o_t, o_m = np.nonzero(oid == track_id)
        out[o_t[::-1]] = obox[o_t[::-1], o_m[::-1]]   # reversed: the first box of a frame is written last
    t_idx, n_idx = np.nonzero((tid == track_id) & valid)
    out[t_idx] = box[t_idx, n_idx]
    return out


class RowBoxes:
    """A batch's node and object boxes as numpy, per row: what placebo holes and decoys (training)
    and candidate placebos (scoring) are placed by."""

    def __init__(self, batch: WindowBatch) -> None:
        self.node_object = batch.node_object.detach().cpu().numpy()  # (B, T, N)
        self.node_valid = batch.node_valid.detach().cpu().numpy()
        self.node_box = batch.node_box.detach().cpu().numpy()
        self.object_id = None if batch.object_id is None else batch.object_id.detach().cpu().numpy()
        self.object_box = None if batch.object_box is None else batch.object_box.detach().cpu().numpy()

    def thing_nodes(self, b: int) -> np.ndarray:
        """(T, N) bool: valid Thing nodes of row b (not the ego)."""
        return self.node_valid[b] & (self.node_object[b] >= 0)

    def own(self, b: int, k: int) -> np.ndarray:
        """(T, 4) boxes of object k in row b, NaN where absent."""
        arrays = None if self.object_id is None else (self.object_id[b], self.object_box[b])
        return object_boxes(self.node_object[b], self.node_valid[b], self.node_box[b], arrays, k)

    def tracked(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Every tracked box of row b, also those outside the top-K nodes: (T, M, 4), (T, M) valid."""
        if self.object_id is None:
            return self.node_box[b], self.thing_nodes(b)
        return (np.concatenate([self.node_box[b], self.object_box[b]], axis=1),
                np.concatenate([self.thing_nodes(b), self.object_id[b] >= 0], axis=1))


def candidate_placebos(window: WindowBatch, track_ids: np.ndarray, candidate: np.ndarray, seed: int):
    """Placebo (T, 4) boxes for each candidate (None where none can be placed); see placebo.py."""
    rows = RowBoxes(window)
    box, valid = rows.tracked(0)   # every tracked box, also those outside the top-K nodes
    h, w = window.frames.shape[2:4]
    out = []
    for k, is_cand in zip(track_ids, candidate):
        if not is_cand:
            out.append(None)
            continue
        rng = np.random.default_rng([seed & 0xFFFFFFFF, int(k) & 0xFFFFFFFF])
        out.append(placebo_boxes(rows.own(0, int(k)), box, valid, w, h, rng))
    return out


def _readout_last(readout0: np.ndarray | None, tid: np.ndarray, valid: np.ndarray,
                  track_ids: np.ndarray) -> np.ndarray | None:
    """(N,) the read-out of each object's node at the window's last frame (0 where it is not one)."""
    if readout0 is None:
        return None
    out = np.zeros(len(track_ids), np.float32)
    for i, k in enumerate(track_ids):
        slot = np.flatnonzero((tid[-1] == k) & valid[-1])
        if len(slot):
            out[i] = float(readout0[-1, slot[0]])
    return out


def _finish(window, track_ids, go, p_stop0, intention0, attention0, go_placebo, placebo_clear,
            readout0=None) -> WindowScores:
    boxes, last, count, area, tid, valid = _tracklet_geometry(window, track_ids)
    # the model's graphs run at the Mixed_3c rate: step i <-> frame (i + 1) * stride - 1
    stride = tid.shape[0] // attention0.shape[0]
    steps = np.arange(stride - 1, tid.shape[0], stride)
    attention = tracklet_attention(attention0, tid[steps], valid[steps], track_ids)
    attention_last = tracklet_attention(attention0[-1:], tid[steps[-1:]], valid[steps[-1:]], track_ids)
    candidate = last == tid.shape[0] - 1
    return WindowScores(
        track_ids=track_ids, go_baseline=float(go[0]), p_stop_baseline=float(p_stop0),
        intention_prob=intention0.astype(np.float32), go_removed=go[1:].astype(np.float32),
        attention=attention, box_model=boxes, last_frame=last, frames_present=count,
        candidate=candidate, attention_last=attention_last, hole_area=area,
        go_placebo=np.asarray(go_placebo, np.float32), placebo_clear=np.asarray(placebo_clear, bool),
        readout_last=_readout_last(readout0, tid, valid, track_ids),
    )


def window_candidates(window: WindowBatch, track_ids: np.ndarray) -> np.ndarray:
    """(N,) bool: the tracklet is a valid node at the window's last frame."""
    tid = window.node_object[0, -1].cpu().numpy()
    valid = window.node_valid[0, -1].cpu().numpy()
    return np.isin(track_ids, tid[valid])


def forward_outputs(model, batch: WindowBatch, device):
    """-> (P(go, stop) (B, 2), intention (B, C), ego attention (B, T', N), read-out (B, T, N) or None)."""
    return _numpy_outputs(model(batch.to(device)))


def _numpy_outputs(out):
    probs = torch.softmax(out.response_logits.float(), dim=-1)          # (B, 2)
    intention = torch.softmax(out.intention_logits.float(), dim=-1)      # (B, C_int)
    readout = None if out.readout is None else out.readout.float().cpu().numpy()
    return probs.cpu().numpy(), intention.cpu().numpy(), out.ego_attention.float().cpu().numpy(), readout


def output_row(outputs, i: int) -> tuple:
    """Row i of `_forward`'s outputs: (p (2,), intention (C,), ego_attention (T', N), read-out or None)."""
    probs, intention, attention, readout = outputs
    return probs[i], intention[i], attention[i], None if readout is None else readout[i]


@torch.inference_mode()
def score_baseline(model, window: WindowBatch, device="cpu"):
    """Row 0 only: (p (2,), intention (C,), ego_attention (T', N), read-out (T, N) or None)."""
    return output_row(forward_outputs(model, window, device), 0)


def _intervention_rows(window: WindowBatch, placebo: bool, seed: int):
    """-> (the 1 + N + P rows, track ids (N,), placebos (N,) or None each, rows with a placebo)."""
    batch, track_ids = intervention_batch(window)
    track_ids_np = track_ids[1:].cpu().numpy().astype(np.int64)
    candidate = window_candidates(window, track_ids_np)
    placebos = candidate_placebos(window, track_ids_np, candidate, seed) if placebo else [None] * len(track_ids_np)
    with_placebo = [i for i, pl in enumerate(placebos) if pl is not None]
    if with_placebo:
        boxes = torch.from_numpy(np.stack([placebos[i].boxes for i in with_placebo]))
        batch = WindowBatch.cat([batch, remove_boxes(window.repeat(len(with_placebo)), boxes)])
    return batch, track_ids_np, placebos, with_placebo


def _scores_from_rows(window, track_ids_np, placebos, with_placebo, go_parts, row0, first) -> WindowScores:
    go_rows = np.concatenate(go_parts) if go_parts else np.zeros(0, np.float32)
    go_all = np.concatenate([[row0[0][0]], go_rows]) if first else go_rows  # (1 + N + P,)
    n = len(track_ids_np)
    go_placebo = np.full(n, np.nan, np.float32)
    go_placebo[with_placebo] = go_all[1 + n:]
    clear = np.array([pl is not None and pl.clear for pl in placebos], bool)
    return _finish(window, track_ids_np, go_all[:1 + n], row0[0][1], row0[1], row0[2], go_placebo, clear,
                   row0[3])


@torch.inference_mode()
def score_window_batched(model, window: WindowBatch, chunk_size: int = DEFAULT_CHUNK_SIZE,
                         device="cpu", baseline=None, placebo: bool = True, seed: int = 0) -> WindowScores:
    """All 1 + N (+ C placebo) rows in chunks of ``chunk_size``.

    ``baseline`` = a previous ``score_baseline`` result: row 0 is then not
    recomputed (the predicted-Stop mode computes it first to decide).
    ``seed`` places the placebos (the score stage derives it from the window).
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    batch, track_ids_np, placebos, with_placebo = _intervention_rows(window, placebo, seed)
    first = 1 if baseline is not None else 0
    go_parts, row0 = [], baseline
    for start in range(first, batch.batch_size, chunk_size):
        outputs = forward_outputs(model, batch.select(slice(start, start + chunk_size)), device)
        if row0 is None:
            row0 = output_row(outputs, 0)
        go_parts.append(outputs[0][:, 0])
    return _scores_from_rows(window, track_ids_np, placebos, with_placebo, go_parts, row0, first)


def _has_i3d_backbone(model) -> bool:
    from stages.driver_model.i3d import I3DBackbone
    return isinstance(getattr(model, "backbone", None), I3DBackbone) and not model.training


def supports_incremental(model) -> bool:
    """Whether `score_window_incremental` can run this model, in eval mode: an I3D backbone
    (dirty boxes per layer), or a per-frame backbone under a graph variant (dirty frames:
    stages/driver_model/frame_features.py)."""
    from stages.driver_model.frame_features import supports_frame_features
    return _has_i3d_backbone(model) or supports_frame_features(model)


@torch.inference_mode()
def score_window_incremental(model, window: WindowBatch, chunk_size: int = DEFAULT_CHUNK_SIZE,
                             device="cpu", baseline=None, placebo: bool = True, seed: int = 0,
                             full_above: float = 0.5, frame_cache=None) -> WindowScores:
    """`score_window_batched`'s result recomputing only what each removal reaches.

    I3D backbones (stages/driver_model/incremental.py): one clean pass, then per row the
    layers' dirty boxes; the graphs and heads run in full, ``chunk_size`` rows at a time.
    A per-frame backbone (stages/driver_model/frame_features.py): backbone and graphs only
    for the frames a row changes; ``frame_cache`` (a FrameFeatureCache of this model) carries
    the frames over from earlier windows of the clip, else a fresh one is used."""
    from stages.driver_model.frame_features import FrameFeatureCache, supports_frame_features
    from stages.driver_model.incremental import CleanTrace

    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if not supports_incremental(model):
        raise ValueError("score_window_incremental needs a driver model in eval mode with an I3D backbone, or a "
                         "per-frame backbone under a graph variant; got backbone "
                         f"{type(getattr(model, 'backbone', None)).__name__}, variant "
                         f"{getattr(getattr(model, 'config', None), 'variant', None)!r}"
                         f"{' in training mode' if model.training else ''}")
    batch, track_ids_np, placebos, with_placebo = _intervention_rows(window, placebo, seed)
    first = 1 if baseline is not None else 0
    if supports_frame_features(model):
        cache = frame_cache if frame_cache is not None else FrameFeatureCache(model)
        go_parts, row0 = [], baseline
        for start in range(first, batch.batch_size, chunk_size):
            outputs = _numpy_outputs(cache.outputs(batch.select(slice(start, start + chunk_size)).to(device)))
            if row0 is None:
                row0 = output_row(outputs, 0)
            go_parts.append(outputs[0][:, 0])
        return _scores_from_rows(window, track_ids_np, placebos, with_placebo, go_parts, row0, first)
    batch = batch.to(device)
    clean = batch.select(slice(0, 1))
    x0, m0, box_scale = model.backbone_inputs(clean)
    trace = CleanTrace(model.backbone, x0)
    go_parts, row0 = [], baseline
    for start in range(first, batch.batch_size, chunk_size):
        rows = batch.select(slice(start, start + chunk_size))
        parts = [trace.features] if start == 0 else []
        removed = rows.select(slice(1, None)) if start == 0 else rows
        if removed.batch_size:
            x, m = _removal_inputs(model, removed, clean, x0, m0)   # per chunk: the inputs of 1 + N + C rows
            parts.append(trace.removals(x, m, full_above))          # at once would be the largest allocation
        feats = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
        outputs = _numpy_outputs(model.forward_features(rows, feats, box_scale))
        if row0 is None:
            row0 = output_row(outputs, 0)
        go_parts.append(outputs[0][:, 0])
    return _scores_from_rows(window, track_ids_np, placebos, with_placebo, go_parts, row0, first)


def _removal_inputs(model, rows: WindowBatch, clean: WindowBatch, x0: torch.Tensor, m0: torch.Tensor):
    """`model.backbone_inputs(rows)`'s x and mask for removal rows of the one-window batch
    `clean` (whose inputs are x0, m0): frames are prepared independently, so only the frames
    a row changes are resized, the rest copied from the clean window."""
    r = rows.batch_size
    changed = ((rows.frames != clean.frames).flatten(2).any(dim=2)
               | (rows.mask != clean.mask).flatten(2).any(dim=2))                  # (R, T)
    x, m = x0.expand(r, *x0.shape[1:]).clone(), m0.expand(r, *m0.shape[1:]).clone()
    row, frame = changed.nonzero(as_tuple=True)
    if len(row):
        xf, mf = model.frame_inputs(rows.frames[row, frame], rows.mask[row, frame])   # (F,3,S,S), (F,1,S,S)
        x[row, :, frame], m[row, :, frame] = xf, mf
    return x, m


# The I3D width from which the incremental path pays on CPU: bench/bench_score.py on the 2-core
# machine, N = 10, one row per forward: `paper` (width 1.0) 2.1x the loop and 3.0x batched
# (chunk 8); `tiny` (width 0.25) 0.77x batched, its layers too small for the saved
# multiply-adds to outweigh one call per layer and row.
INCREMENTAL_MIN_WIDTH = 0.5


class Scorer(NamedTuple):
    """What `intervention_scorer` picked for a score stage."""

    path: str                  # "incremental" | "batched" | "loop"
    rows_per_forward: int
    score_window: Callable     # (model, window, device, baseline=, placebo=, seed=) -> WindowScores
    predict: Callable          # (model, windows: list[WindowBatch], device) -> [output_row, ...]


def intervention_scorer(model, path: str, device, chunk_size: int) -> Scorer:
    """The scoring path for a score stage's `intervention_path` ("auto" | "incremental" |
    "batched" | "loop"; see stages/score.py), for one clip.

    "auto" on CPU: the incremental path, one row per forward, for an I3D backbone of width
    >= INCREMENTAL_MIN_WIDTH; the incremental path with ``chunk_size`` rows per forward for a
    per-frame backbone that supports it (each distinct frame computed once for the clip:
    its predictions and interventions share one FrameFeatureCache); batched one row per
    forward for the other MobileNetV2 variants (8 rows x 20 frames of partial convs at once
    are memory-bound: 1.9x slower than one row at a time at N = 10); else batched with
    ``chunk_size``.  On other devices batched with ``chunk_size`` (not measured there).
    """
    from stages.driver_model.frame_features import FrameFeatureCache, supports_frame_features
    from stages.driver_model.mobilenet import MobileNetV2Backbone

    backbone = getattr(model, "backbone", None)
    per_frame = supports_frame_features(model)
    if path == "auto":
        on_cpu = torch.device(device).type == "cpu"
        if on_cpu and _has_i3d_backbone(model) and backbone.width >= INCREMENTAL_MIN_WIDTH:
            path, chunk_size = "incremental", 1
        elif on_cpu and per_frame:
            path = "incremental"
        elif on_cpu and isinstance(backbone, MobileNetV2Backbone):
            path, chunk_size = "batched", 1     # 8 rows x 20 frames of partial convs are memory-bound
        else:
            path = "batched"
    predict = _predict_batched
    if path == "incremental":
        if not supports_incremental(model):
            raise ValueError(f"score: intervention_path 'incremental' needs an I3D backbone, or a per-frame one under "
                             f"a graph variant; this model has {type(backbone).__name__} and variant "
                             f"{model.config.variant!r} (use 'auto' or 'batched')")
        fn = score_window_incremental
        if per_frame:
            cache = FrameFeatureCache(model)

            def fn(model, window, chunk_size, device, baseline=None, placebo=True, seed=0):
                return score_window_incremental(model, window, chunk_size, device, baseline=baseline,
                                                placebo=placebo, seed=seed, frame_cache=cache)

            def predict(model, windows, device):
                outputs = _numpy_outputs(cache.outputs(WindowBatch.cat(windows).to(device)))
                return [output_row(outputs, i) for i in range(len(windows))]
    elif path == "batched":
        fn = score_window_batched
    elif path == "loop":
        def fn(model, window, chunk_size, device, baseline=None, placebo=True, seed=0):
            return score_window_sequential(model, window, device, placebo=placebo, seed=seed)
        chunk_size = 1
    else:
        raise ValueError(f"score: unknown intervention_path {path!r}")

    def score(model, window, device, baseline=None, placebo=True, seed=0):
        return fn(model, window, chunk_size, device, baseline=baseline, placebo=placebo, seed=seed)
    return Scorer(path, chunk_size, score, predict)


def _predict_batched(model, windows: list[WindowBatch], device) -> list[tuple]:
    """The no-intervention outputs of windows stacked as one batch, one row each."""
    outputs = forward_outputs(model, WindowBatch.cat(windows), device)
    return [output_row(outputs, i) for i in range(len(windows))]


@torch.inference_mode()
def score_window_sequential(model, window: WindowBatch, device="cpu", placebo: bool = True,
                            seed: int = 0) -> WindowScores:
    """Reference: one forward for the window, then one per removal and one per placebo."""
    probs0, intention0, attention0, readout0 = forward_outputs(model, window, device)
    track_ids = present_tracklets(window)
    go = [probs0[0, 0]]
    for k in track_ids:
        removed = remove_tracklet(window, torch.tensor([k], dtype=torch.int64))
        go.append(forward_outputs(model, removed, device)[0][0, 0])
    candidate = window_candidates(window, track_ids)
    placebos = candidate_placebos(window, track_ids, candidate, seed) if placebo else [None] * len(track_ids)
    go_placebo = np.full(len(track_ids), np.nan, np.float32)
    for i, pl in enumerate(placebos):
        if pl is not None:
            moved = remove_boxes(window, torch.from_numpy(pl.boxes)[None])
            go_placebo[i] = forward_outputs(model, moved, device)[0][0, 0]
    clear = np.array([pl is not None and pl.clear for pl in placebos], bool)
    return _finish(window, track_ids, np.asarray(go), probs0[0, 1], intention0[0], attention0[0],
                   go_placebo, clear, None if readout0 is None else readout0[0])
