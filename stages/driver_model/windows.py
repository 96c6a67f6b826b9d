"""Window assembly: cached `frames` + `graphs` artifacts -> `WindowBatch`.

A window is T sampled frames ending at `end_idx` (sampled index within the
clip); its labels are those of the windows table row (the last frame's
label, docs/DATA_MODEL.md).  Everything is read from the cached Zarr arrays through the
artifact readers, never from the video, so a training epoch costs one Zarr
slice per array per window.

Windows near a clip start (end_idx < T-1): the labels stage only emits
windows with end_idx >= T-1, but scoring or ad-hoc inspection may ask for an
earlier one.  The missing leading frames are filled by repeating frame 0 and
its graph (edge padding), so the model sees a still scene rather than a black
one; the mask stays 1 there because nothing was removed.

Counterfactual truth (SynthHDD only): ``counterfactual_truth`` reads a clip's
labels counterfactual table (one row per ground-truth object visible at a Stop
window's label frame, with whether removing it makes the ego go); assembly
matches those boxes one-to-one by IoU to the objects at the window's last frame
(the label frame for label_offset 0) and marks each object slot causal / not /
unknown (``WindowBatch.object_causal``), what counterfactual-supervised
augmentation reads (stages/training/augment.py).

`WindowDataset` is what a torch DataLoader iterates: it holds only readers
and small refs, so it pickles cheaply into worker processes; the opened Zarr
arrays are cached per clip inside each process and dropped when pickled.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import pyarrow as pa
import torch
from torch.utils.data import Dataset

from schemas import frames as FR
from schemas import graphs as GR
from schemas import hdd_layout as HL
from schemas import labels as LB
from stages.driver_model.batch import WindowBatch

TRUTH_MATCH_IOU = 0.5  # a ground-truth box labels the object it overlaps by more (the evaluation's match_iou)

GRAPH_ARRAYS = (GR.NODE_TRACK_ID, GR.NODE_VALID, GR.NODE_BOX, GR.THING_ADJ, GR.STUFF_MASK, GR.STUFF_ADJ)
# the objects an intervention removes (schemas/graphs.py, "Objects"); every graphs artifact
# written by the graphs stage has them, hand-built arrays may leave them out
OBJECT_ARRAYS = (GR.NODE_OBJECT_ID, GR.OBJECT_ID, GR.OBJECT_BOX)
# read where present: what category-aware augmentation needs (stages/training/augment.py)
OPTIONAL_ARRAYS = (GR.NODE_CLASS,)


class WindowError(ValueError):
    """A window cannot be assembled from the cached artifacts (message names clip and array)."""


@dataclass(frozen=True)
class WindowRef:
    """One row of a windows table, reduced to what assembly needs."""

    clip_id: str
    end_idx: int
    intention: int = -1  # -1 = unlabelled
    response: int = -1
    cause: int = -1      # index into hdd_layout.CAUSE_CLASSES; -1 = unlabelled or unknown


def window_refs(labels_reader, split: str | None = None) -> list[WindowRef]:
    """Rows of one clip's windows table (optionally only `split`) as WindowRefs."""
    cols = [LB.COL_CLIP_ID, LB.COL_WINDOW_END_IDX, LB.COL_INTENTION, LB.COL_RESPONSE, LB.COL_SPLIT]
    try:
        table = labels_reader.table(LB.WINDOWS_TABLE, columns=cols + [LB.COL_CAUSE]).to_pydict()
    except (KeyError, pa.ArrowInvalid):   # a windows table from before cause labels: read without
        table = labels_reader.table(LB.WINDOWS_TABLE, columns=cols).to_pydict()
    causes = table.get(LB.COL_CAUSE) or [None] * len(table[LB.COL_CLIP_ID])
    cause_index = {name: i for i, name in enumerate(HL.CAUSE_CLASSES)}
    refs = []
    for clip_id, end, intent, resp, sp, cause in zip(*(table[c] for c in cols), causes):
        if split is None or sp == split:
            refs.append(WindowRef(str(clip_id), int(end), int(intent), int(resp), cause_index.get(cause, -1)))
    return refs


@dataclass(frozen=True)
class WindowTruth:
    """The counterfactual truth of one window: ground-truth boxes at its label frame (C, 4) xyxy in
    model px and whether removing each makes the ego go (C,) bool."""

    boxes: np.ndarray
    causal: np.ndarray


def counterfactual_truth(labels_reader, frames_reader, graphs_reader=None) -> dict[int, WindowTruth]:
    """window end_idx -> WindowTruth of one clip, from its labels counterfactual table ({} without one:
    not a SynthHDD clip).  Boxes are scaled from source to model px with the frames attrs."""
    if not labels_reader.exists(LB.COUNTERFACTUAL_TABLE):
        return {}
    where = f"clip {getattr(labels_reader, 'clip_id', '?')}"
    cf = labels_reader.table(LB.COUNTERFACTUAL_TABLE, columns=[LB.COL_WINDOW_END_FRAME, *LB.BOX, LB.COL_CAUSAL])
    if cf.num_rows == 0:
        return {}
    attrs = frames_reader.attrs()
    graph_attrs = graphs_reader.attrs() if graphs_reader is not None else {}
    try:
        sw, sh = attrs[FR.ATTR_SOURCE_SIZE]
        mw, mh = graph_attrs.get(GR.ATTR_MODEL_SIZE) or attrs[FR.ATTR_MODEL_SIZE]
    except (KeyError, TypeError, ValueError) as exc:
        raise WindowError(f"{where}: frames attrs lack source_size / model_size ({exc!r})") from exc
    scale = np.array([mw / sw, mh / sh, mw / sw, mh / sh], np.float32)
    windows = labels_reader.table(LB.WINDOWS_TABLE, columns=[LB.COL_WINDOW_END_FRAME, LB.COL_WINDOW_END_IDX])
    end_idx = dict(zip(windows.column(0).to_pylist(), windows.column(1).to_pylist()))
    cols = cf.to_pydict()
    boxes = np.stack([np.asarray(cols[c], np.float32) for c in LB.BOX], axis=1) * scale
    frame = np.asarray(cols[LB.COL_WINDOW_END_FRAME], np.int64)
    causal = np.asarray(cols[LB.COL_CAUSAL], bool)
    out = {}
    for f in np.unique(frame):
        if int(f) in end_idx:
            rows = frame == f
            out[int(end_idx[int(f)])] = WindowTruth(boxes[rows], causal[rows])
    return out


def object_causality(object_id: np.ndarray, object_box: np.ndarray, truth: WindowTruth) -> np.ndarray:
    """(T, M) int64 for one window's object slots (T, M) / boxes (T, M, 4): 1 = removing the object
    makes the ego go, 0 = it does not, -1 = unknown (no ground-truth box matched at the last frame)."""
    from stages.metrics.droid import match_instances

    out = np.full(object_id.shape, -1, np.int64)
    last = object_id[-1] >= 0
    if not last.any() or not len(truth.boxes):
        return out
    match = match_instances(object_box[-1][last], truth.boxes, TRUTH_MATCH_IOU)
    for k, m in zip(object_id[-1][last], match):
        if m >= 0:
            out[object_id == k] = int(truth.causal[m])
    return out


NO_TRUTH = WindowTruth(np.zeros((0, 4), np.float32), np.zeros(0, bool))


def _window_rows(end_idx: int, T: int, n_frames: int, where: str) -> tuple[int, int]:
    """(first row to read, number of padding rows in front) for a window ending at end_idx."""
    if not 0 <= end_idx < n_frames:
        raise WindowError(f"{where}: window end index {end_idx} outside the clip's {n_frames} sampled frames")
    start = end_idx - T + 1
    return max(start, 0), max(-start, 0)


def _read(arr, first: int, end_idx: int, pad: int) -> np.ndarray:
    data = np.asarray(arr[first:end_idx + 1])
    if pad:
        data = np.concatenate([np.repeat(data[:1], pad, axis=0), data], axis=0)
    return data


def future_labels(frame_response: np.ndarray, end_idx: int, T: int, steps: int) -> np.ndarray:
    """(T, steps) int64: the response label of frame f+1 .. f+steps for each frame f of the window
    ending at ``end_idx`` (``frame_response[f]``; -1 outside the clip or where unlabelled)."""
    f = end_idx - T + 1 + np.arange(T)[:, None] + np.arange(1, steps + 1)[None, :]
    inside = (f >= 0) & (f < len(frame_response))
    return np.where(inside, np.asarray(frame_response, np.int64)[np.clip(f, 0, max(len(frame_response) - 1, 0))],
                    -1).astype(np.int64)


def assemble_window(frames_arr, graph_arrs: Mapping[str, Any], end_idx: int, T: int = LB.WINDOW_LENGTH,
                    labels: tuple[int, int] | None = None, where: str = "window",
                    future: np.ndarray | None = None, cause: int | None = None,
                    truth: WindowTruth | None = None) -> WindowBatch:
    """Build a B=1 WindowBatch from opened arrays (zarr or numpy); see module doc.

    ``future`` (T, D) = `future_labels` of the window, for TRN decoder supervision; ``cause`` its
    cause label (an index into hdd_layout.CAUSE_CLASSES), for category-aware augmentation;
    ``truth`` its counterfactual truth (needs the object arrays), for counterfactual-supervised
    augmentation: without it ``object_causal`` is unset, with it every slot is set (-1 unknown)."""
    n_frames = frames_arr.shape[0]
    for name, arr in graph_arrs.items():
        if arr.shape[0] != n_frames:
            raise WindowError(f"{where}: graphs array {name!r} has {arr.shape[0]} frames, "
                              f"frames artifact has {n_frames}")
    first, pad = _window_rows(end_idx, T, n_frames, where)
    rgb = _read(frames_arr, first, end_idx, pad)  # (T, H, W, 3) uint8
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise WindowError(f"{where}: {FR.RGB_MODEL} must be (F, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    g = {name: _read(arr, first, end_idx, pad) for name, arr in graph_arrs.items()}
    T_, H, W = rgb.shape[:3]
    intention, response = labels if labels is not None else (-1, -1)
    objects = {}
    if GR.OBJECT_ID in g:
        objects = dict(
            node_object_id=torch.from_numpy(g[GR.NODE_OBJECT_ID].astype(np.int64))[None],   # (1, T, N)
            object_id=torch.from_numpy(g[GR.OBJECT_ID].astype(np.int64))[None],             # (1, T, M)
            object_box=torch.from_numpy(g[GR.OBJECT_BOX].astype(np.float32))[None],         # (1, T, M, 4)
        )
    if future is not None:
        objects["future_response"] = torch.from_numpy(np.asarray(future, np.int64))[None]   # (1, T, D)
    if GR.NODE_CLASS in g:
        objects["node_class"] = torch.from_numpy(g[GR.NODE_CLASS].astype(np.int64))[None]           # (1, T, N)
    if cause is not None:
        objects["cause"] = torch.tensor([cause], dtype=torch.int64)  # not a column: a WindowBatch field
    if truth is not None:
        if GR.OBJECT_ID not in g:
            raise WindowError(f"{where}: counterfactual truth needs the graphs artifact's object arrays")
        causal = object_causality(g[GR.OBJECT_ID].astype(np.int64), g[GR.OBJECT_BOX].astype(np.float32), truth)
        objects["object_causal"] = torch.from_numpy(causal)[None]                            # (1, T, M)
    return WindowBatch(**objects,
        frames=torch.from_numpy(np.ascontiguousarray(rgb))[None],                        # (1, T, H, W, 3) uint8
        mask=torch.ones(1, T_, H, W, dtype=torch.float32),                                # (1, T, H, W) 1 = keep
        node_box=torch.from_numpy(g[GR.NODE_BOX].astype(np.float32))[None],               # (1, T, N, 4) model px
        node_valid=torch.from_numpy(g[GR.NODE_VALID] != 0)[None],                         # (1, T, N) bool
        node_track_id=torch.from_numpy(g[GR.NODE_TRACK_ID].astype(np.int64))[None],       # (1, T, N)
        thing_adj=torch.from_numpy(g[GR.THING_ADJ].astype(np.float32))[None],             # (1, T, N, N)
        # the schema stores binary 28x28 masks (0/1); anything non-zero counts as inside
        stuff_mask=torch.from_numpy((g[GR.STUFF_MASK] != 0).astype(np.float32))[None],    # (1, T, S, 28, 28)
        stuff_adj=torch.from_numpy(g[GR.STUFF_ADJ].astype(np.float32))[None],             # (1, T, S)
        intention=torch.tensor([intention], dtype=torch.int64),
        response=torch.tensor([response], dtype=torch.int64),
    )


def _open_arrays(frames_reader, graphs_reader, where: str):
    try:
        frames_arr = frames_reader.array(FR.RGB_MODEL)
        graph_arrs = {name: graphs_reader.array(name) for name in GRAPH_ARRAYS}
    except (KeyError, FileNotFoundError) as exc:
        raise WindowError(f"{where}: cached artifact lacks an array needed for windows: {exc}") from exc
    graph_arrs.update(optional_object_arrays(graphs_reader, where))
    graph_arrs.update({name: graphs_reader.array(name) for name in OPTIONAL_ARRAYS if graphs_reader.exists(name)})
    return frames_arr, graph_arrs


def optional_object_arrays(graphs_reader, where: str) -> dict[str, Any]:
    """The object arrays of a graphs artifact: all of them, or none (then nodes alone are removed)."""
    found = {}
    for name in OBJECT_ARRAYS:
        if graphs_reader.exists(name):
            found[name] = graphs_reader.array(name)
    if found and len(found) != len(OBJECT_ARRAYS):
        raise WindowError(f"{where}: graphs artifact has only some object arrays ({sorted(found)}); "
                          f"expected all of {list(OBJECT_ARRAYS)}")
    return found


def load_window(frames_reader, graphs_reader, end_idx: int, T: int = LB.WINDOW_LENGTH,
                labels: tuple[int, int] | None = None) -> WindowBatch:
    """The window of T frames ending at `end_idx`, from a clip's frames and graphs readers.

    `labels` = (intention, response) or None (both -1).  Returns B = 1.
    """
    where = f"clip {getattr(graphs_reader, 'clip_id', '?')}"
    frames_arr, graph_arrs = _open_arrays(frames_reader, graphs_reader, where)
    return assemble_window(frames_arr, graph_arrs, end_idx, T, labels, where)


def collate(windows: Sequence[WindowBatch]) -> WindowBatch:
    """Concatenate single windows (or batches) into one batch."""
    return WindowBatch.cat(list(windows))


class WindowDataset(Dataset):
    """Windows of many clips; item i is a B=1 WindowBatch (use `collate` in the loader).

    `clips` maps clip_id -> (frames_reader, graphs_reader).  ``truth`` maps clip_id -> its
    `counterfactual_truth`; given, every item carries ``object_causal`` (all -1 for a window
    without truth), so that items of different windows batch together.
    """

    def __init__(self, clips: Mapping[str, tuple[Any, Any]], refs: Sequence[WindowRef],
                 T: int = LB.WINDOW_LENGTH, future_steps: int = 0,
                 truth: Mapping[str, Mapping[int, WindowTruth]] | None = None):
        missing = sorted({r.clip_id for r in refs} - set(clips))
        if missing:
            raise WindowError(f"windows refer to clips without frames/graphs artifacts: {missing[:5]}")
        self.clips = dict(clips)
        self.refs = list(refs)
        self.T = T
        self.future_steps = int(future_steps)
        self.truth = None if truth is None else {c: dict(t) for c, t in truth.items()}
        # response label of each sampled frame = that of the window ending there (the refs' own labels)
        self._frame_response: dict[str, np.ndarray] = {}
        if self.future_steps:
            last: dict[str, int] = {}
            for r in self.refs:
                last[r.clip_id] = max(last.get(r.clip_id, -1), r.end_idx)
            self._frame_response = {c: np.full(n + 1, -1, np.int64) for c, n in last.items()}
            for r in self.refs:
                self._frame_response[r.clip_id][r.end_idx] = r.response
        self._open: dict[str, tuple[Any, dict]] = {}  # per-process cache of opened arrays

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i: int) -> WindowBatch:
        ref = self.refs[i]
        where = f"clip {ref.clip_id}"
        if ref.clip_id not in self._open:
            self._open[ref.clip_id] = _open_arrays(*self.clips[ref.clip_id], where)
        frames_arr, graph_arrs = self._open[ref.clip_id]
        future = None
        if self.future_steps:
            responses = self._frame_response[ref.clip_id]
            n_frames = frames_arr.shape[0]
            if len(responses) < n_frames:   # frames after the last labelled window: unknown
                responses = np.concatenate([responses, np.full(n_frames - len(responses), -1, np.int64)])
            future = future_labels(responses[:n_frames], ref.end_idx, self.T, self.future_steps)
        truth = None
        if self.truth is not None:
            truth = self.truth.get(ref.clip_id, {}).get(ref.end_idx, NO_TRUTH)
        return assemble_window(frames_arr, graph_arrs, ref.end_idx, self.T, (ref.intention, ref.response), where,
                               future, ref.cause, truth)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_open"] = {}  # zarr handles are re-opened in the worker
        return state
