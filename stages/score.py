"""`score` stage (per test clip): DROID risk scores, the baselines, and per-window predictions.

Inputs: the trained model (`train`, fan-in), the clip's `graphs`, `frames` and
`labels`.  Outputs (schemas/scores.py):

- RISK_SCORES_TABLE: for each scored window, every tracklet present in it,
  once per method (causation / correlation / random).
- PREDICTIONS_TABLE: the un-intervened P(go/stop) and intention probabilities
  of every window of the clip (what `evaluate` needs for the Test1 metrics and
  the response PR curves; one forward per window, cheap next to 1 + N).

Which windows get the interventions (param `windows`): ``test2`` (default)
the windows of the one-frame-per-event sets (test2, test2_mid; schemas/labels.py);
``test2_dense`` those and every dense Test2 window (about ten times as many);
``predicted_stop`` the windows the model predicts Stop (P(go) < 0.5, Algorithm
2 runs "given a Stop scenario"); ``all`` every window.  ``frame_stride`` k > 0
adds every k-th window of the clip (by window end) to ``test2`` / ``predicted_stop``:
the frame-level metrics of the evaluation (stages/metrics/frame_level.py) need
scored Go and Stop frames, and every window costs 1 + N + C forwards, so a
stride keeps them affordable.  A clip without labels (windows table absent or
empty, or no window with a response label) is scored on every window whatever
the param says: there is no Test2 flag to select by.

Per window, every tracklet present is removed; the candidates (valid node at
the label frame) also get a placebo removal (stages/scoring/placebo.py) and
are ranked first by every method (stages/scoring/baselines.py); the proximity
baselines read the 3D positions of the `graphs` artifact at the box's frame.

Boxes: the graphs hold node boxes at model size; frames attrs give the source
size, so a box is scaled by source/model per axis (the model frame is the whole
source frame resized, aspect not kept).  The box of a tracklet is the one at
the last frame of the window where it is a valid node.

How the 1 + N + C rows are computed (param `intervention_path`, results equal within the
project's tolerance, so it is not part of the fingerprint): ``batched`` runs every row
through the whole model; ``incremental`` recomputes only what a removal reaches: for an
I3D backbone (stages/driver_model/incremental.py) the backbone once clean and, per row,
each layer's dirty box; for the per-frame MobileNetV2 under a graph variant
(stages/driver_model/frame_features.py) the backbone and graphs of each distinct frame once
for the whole clip (consecutive windows share 19 of 20 frames, and a removal changes a
frame the same way in every window that holds it), so the predictions and the
interventions of every window share them; ``loop`` is the one-forward-per-removal
reference; ``auto`` (default) picks, on CPU, ``incremental`` one row per forward for a
full-width I3D (`paper`), ``incremental`` with ``chunk_size`` for the per-frame backbone,
``batched`` one row per forward for the other MobileNetV2 variants (memory-bound with more
rows), and ``batched`` with ``chunk_size`` otherwise (`tiny`, and any GPU): measured by
bench/bench_score.py and bench/bench_shared_windows.py, see `intervention_scorer` in
stages/scoring/droid.py.  The path and rows per forward used are written to the score info
and the stage's result.

Memory: the clip's model-size frames (about 150 KB a frame at 224 px) and graph
arrays are held in memory, read once; the 1 + N rows of a window go through the
model `chunk_size` rows at a time; the baseline predictions of all windows go
`chunk_size` windows at a time; the per-frame path keeps about 1 KB per distinct frame
(at most 256 MiB, least recently used dropped first).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from pipeline.stage import Stage, StageContext, content_path, execution_knob
from schemas import frames as FR
from schemas import graphs as GR
from schemas import labels as LB
from schemas import scores as SC
from schemas import train as TR
from schemas.labelspace import THING_CLASSES
from stages.metrics.droid import box_iou
from stages.scoring import DEFAULT_CHUNK_SIZE
from stages.scoring.baselines import box_area, random_scores, ranks, window_seed

if TYPE_CHECKING:  # torch is imported where a task runs, never to declare the stage
    from stages.scoring.droid import WindowScores

WINDOW_MODES = ("test2", "test2_dense", "predicted_stop", "all")
INTERVENTION_PATHS = ("auto", "incremental", "batched", "loop")


@dataclass(frozen=True)
class ScoreParams:
    windows: str = "test2"              # see module docstring
    chunk_size: int = execution_knob(DEFAULT_CHUNK_SIZE, "batch")  # rows per forward (interventions, predictions)
    intervention_path: str = execution_knob("auto", "batch")       # see module docstring
    predict_all: bool = True           # baseline prediction for every window (Test1 metrics)
    frame_stride: int = 0               # > 0: also every k-th window (frame-level metrics); see module doc
    placebo: bool = True                # placebo removal per candidate (causation_placebo)
    # driver_attention: a directory of the user's per-clip saliency maps (stages/scoring/saliency.py)
    saliency_dir: str | None = content_path(kind="dir")
    saliency_reduce: str = "mean"       # "mean" (the paper's average weight in the box) | "mass"

    def __post_init__(self):
        if self.windows not in WINDOW_MODES:
            raise ValueError(f"score: windows must be one of {WINDOW_MODES}, got {self.windows!r}")
        if self.chunk_size < 1:
            raise ValueError(f"score: chunk_size must be >= 1, got {self.chunk_size}")
        if self.intervention_path not in INTERVENTION_PATHS:
            raise ValueError(f"score: intervention_path must be one of {INTERVENTION_PATHS}, "
                             f"got {self.intervention_path!r}")
        if self.frame_stride < 0:
            raise ValueError(f"score: frame_stride must be >= 0, got {self.frame_stride}")
        if self.saliency_reduce not in ("mean", "mass"):
            raise ValueError(f"score: saliency_reduce must be 'mean' or 'mass', got {self.saliency_reduce!r}")


def _windows_rows(ctx: StageContext, T: int) -> tuple[dict[str, np.ndarray], bool]:
    """Column arrays of the windows to consider and whether the clip is labelled."""
    labels = ctx.inputs.get("labels")
    table = labels.table(LB.WINDOWS_TABLE) if labels is not None and labels.exists(LB.WINDOWS_TABLE) else None
    if table is not None and table.num_rows:
        cols = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
        labelled = bool(np.any(cols[LB.COL_RESPONSE] >= 0))
        return cols, labelled
    # unlabelled: every full window of the clip
    index = ctx.inputs["frames"].table(FR.INDEX_TABLE)
    n = index.num_rows
    ends = np.arange(T - 1, n, dtype=np.int32)
    source_frame = index.column(FR.COL_SOURCE_FRAME).to_numpy()
    timestamp = index.column(FR.COL_TIMESTAMP_MS).to_numpy()
    nan = np.full(len(ends), np.nan, np.float32)
    cols = {
        LB.COL_SESSION: np.full(len(ends), ctx.clip.session, object),
        LB.COL_CLIP_ID: np.full(len(ends), ctx.clip.clip_id, object),
        LB.COL_WINDOW_END_IDX: ends,
        LB.COL_WINDOW_END_FRAME: source_frame[ends].astype(np.int64),
        LB.COL_TIMESTAMP_MS: timestamp[ends].astype(np.int64),
        LB.COL_INTENTION: np.full(len(ends), -1, np.int8),
        LB.COL_RESPONSE: np.full(len(ends), -1, np.int8),
        LB.COL_SPLIT: np.full(len(ends), "", object),
        **{flag: np.zeros(len(ends), bool) for flag in LB.TEST2_SETS.values()},
        **{c: nan for c in LB.RISK_BOX},
    }
    return cols, False


def _test2_any(cols, dense: bool) -> np.ndarray:
    """(W,) bool: the window is in test2 / test2_mid (and test2_dense when ``dense``)."""
    n = len(cols[LB.COL_WINDOW_END_IDX])
    out = np.zeros(n, bool)
    flags = [LB.COL_TEST2, LB.COL_TEST2_MID] + ([LB.COL_TEST2_DENSE] if dense else [])
    for flag in flags:
        if flag in cols:  # older windows tables have `test2` only
            out |= np.asarray(cols[flag], bool)
    return out


def _box_scale(ctx: StageContext) -> np.ndarray:
    """(4,) multiplier from model px to source px for xyxy."""
    frames_attrs = ctx.inputs["frames"].attrs()
    graphs_attrs = ctx.inputs["graphs"].attrs()
    try:
        sw, sh = frames_attrs[FR.ATTR_SOURCE_SIZE]
        mw, mh = graphs_attrs.get(GR.ATTR_MODEL_SIZE) or frames_attrs[FR.ATTR_MODEL_SIZE]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"score: clip {ctx.clip.clip_id}: frames/graphs attrs lack source_size/model_size "
                         f"({exc!r})") from exc
    return np.array([sw / mw, sh / mh, sw / mw, sh / mh], np.float32)


def _node_facts(end_idx: int, T: int, scores: WindowScores, node_object: np.ndarray, node_class: np.ndarray,
                node_pos: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Class name and 3D distance to ego (NaN if unknown) of each object at its box's frame.

    node_object (F, K+1): the object id of each node (NODE_OBJECT_ID; scores are per object)."""
    classes, dist = [], np.full(len(scores.track_ids), np.nan, np.float32)
    for i, (oid, t) in enumerate(zip(scores.track_ids, scores.last_frame)):
        f = end_idx - T + 1 + int(t)
        slot = np.flatnonzero(node_object[f] == oid)
        c = int(node_class[f, slot[0]]) if len(slot) else -1
        classes.append(THING_CLASSES[c] if 0 <= c < len(THING_CLASSES) else "unknown")
        if len(slot):
            d = float(np.linalg.norm(node_pos[f, slot[0]].astype(np.float64) - node_pos[f, 0].astype(np.float64)))
            dist[i] = d if np.isfinite(d) else np.nan
    return classes, dist


def run(ctx: StageContext) -> dict:
    import torch

    from stages.driver_model.checkpoint import load_checkpoint
    from stages.driver_model.windows import GRAPH_ARRAYS, assemble_window, optional_object_arrays
    from stages.scoring.droid import intervention_scorer

    params: ScoreParams = ctx.params
    clip = ctx.clip
    train, frames, graphs = ctx.inputs["train"], ctx.inputs["frames"], ctx.inputs["graphs"]
    model, config, _extra = load_checkpoint(train.local_path(TR.CHECKPOINT_FILE), device=ctx.device)
    model.eval()
    fingerprint = train.fingerprint
    version = ctx.code_version or "unknown"  # computed once per run by the orchestration
    T = config.frames
    scorer = intervention_scorer(model, params.intervention_path, ctx.device, params.chunk_size)

    cols, labelled = _windows_rows(ctx, T)
    n_windows = len(cols[LB.COL_WINDOW_END_IDX])
    mode = params.windows if labelled else "all"
    strided = np.zeros(n_windows, bool)
    if params.frame_stride and mode != "all":
        strided = np.asarray(cols[LB.COL_WINDOW_END_IDX]) % params.frame_stride == 0
    if mode in ("test2", "test2_dense"):
        selected = _test2_any(cols, dense=mode == "test2_dense") | strided
    else:
        selected = np.ones(n_windows, bool)  # predicted_stop narrows after the baseline pass
    predict = np.ones(n_windows, bool) if params.predict_all else selected

    scale = _box_scale(ctx)
    # scores are per object: node facts are looked up by object id (track id in older graphs)
    node_tid = np.asarray(graphs.array(GR.NODE_OBJECT_ID if graphs.exists(GR.NODE_OBJECT_ID)
                                       else GR.NODE_TRACK_ID)[:])    # (F, K+1)
    node_class = np.asarray(graphs.array(GR.NODE_CLASS)[:])     # (F, K+1)
    node_pos = np.asarray(graphs.array(GR.NODE_POS)[:])         # (F, K+1, 3)
    # the clip's model-size frames and graph arrays, read once: consecutive windows share 19 of
    # their 20 frames, so reading per window would read every frame 20 times
    frames_arr = np.asarray(frames.array(FR.RGB_MODEL)[:])
    graph_arrs = {name: np.asarray(graphs.array(name)[:]) for name in GRAPH_ARRAYS}
    graph_arrs.update({name: np.asarray(arr[:]) for name, arr in
                       optional_object_arrays(graphs, f"clip {clip.clip_id}").items()})
    fragment_arrs = ({GR.OBJECT_ID: graph_arrs[GR.OBJECT_ID],
                      GR.OBJECT_TRACK_ID: np.asarray(graphs.array(GR.OBJECT_TRACK_ID)[:])}
                     if GR.OBJECT_ID in graph_arrs and graphs.exists(GR.OBJECT_TRACK_ID) else {})
    if node_tid.shape[0] < int(np.max(cols[LB.COL_WINDOW_END_IDX], initial=-1)) + 1:
        raise ValueError(f"score: clip {clip.clip_id}: graphs has {node_tid.shape[0]} frames but a window "
                         f"ends at sampled idx {int(np.max(cols[LB.COL_WINDOW_END_IDX]))}")

    saliency = None
    if params.saliency_dir:
        from stages.scoring.saliency import load_saliency
        saliency = load_saliency(params.saliency_dir, clip.clip_id, frames_arr.shape[0])
    extra = ExtraMethods(config.readout_method, saliency, params.saliency_reduce,
                         tuple(frames.attrs()[FR.ATTR_SOURCE_SIZE]))

    pred_rows: dict[str, list] = {c: [] for c in SC.PREDICTIONS_COLUMNS}
    risk_rows: dict[str, list] = {c: [] for c in SC.RISK_SCORES_COLUMNS}
    n_scored = 0
    todo = np.flatnonzero(predict)
    for start in range(0, len(todo), params.chunk_size):
        idxs = todo[start:start + params.chunk_size]
        windows = [assemble_window(frames_arr, graph_arrs, int(cols[LB.COL_WINDOW_END_IDX][i]), T, None,
                                   f"clip {clip.clip_id}") for i in idxs]
        with torch.inference_mode():   # baseline outputs: (p (2,), intention, ego attention, read-out or None)
            baselines = scorer.predict(model, windows, ctx.device)
        for i, window, base in zip(idxs, windows, baselines):
            p, intention = base[0], base[1]
            _append_prediction(pred_rows, cols, i, p, intention, fingerprint)
            go_baseline = float(p[0])
            if not selected[i] or (mode == "predicted_stop" and go_baseline >= 0.5 and not strided[i]):
                continue
            end_frame = int(cols[LB.COL_WINDOW_END_FRAME][i])
            scores = scorer.score_window(model, window, ctx.device, baseline=base, placebo=params.placebo,
                                  seed=window_seed(clip.clip_id, end_frame))
            end_idx = int(cols[LB.COL_WINDOW_END_IDX][i])
            classes, distance = _node_facts(end_idx, T, scores, node_tid, node_class, node_pos)
            fragments = fragments_in_window(fragment_arrs, end_idx, T, scores.track_ids)
            _append_risk(risk_rows, cols, i, scores, classes, distance, scale, end_idx, T, fingerprint, version,
                         clip.clip_id, extra, fragments)
            n_scored += 1

    ctx.out.write_table(SC.RISK_SCORES_TABLE, pa.table(risk_rows, schema=SC.risk_scores_schema(fingerprint)))
    ctx.out.write_table(SC.PREDICTIONS_TABLE, pa.table(pred_rows, schema=SC.predictions_schema(fingerprint)))
    # a JSON file, not group attrs: this artifact has no arrays (and so no Zarr group)
    ctx.out.write_json(SC.SCORE_INFO, {SC.INFO_MODEL_FINGERPRINT: fingerprint, SC.INFO_CODE_VERSION: version,
                                       SC.INFO_WINDOWS_MODE: mode, SC.INFO_FRAME_STRIDE: params.frame_stride,
                                       SC.INFO_LABELLED: labelled, SC.INFO_VARIANT: config.variant,
                                       SC.INFO_INTERVENTION_PATH: scorer.path,
                                       SC.INFO_ROWS_PER_FORWARD: scorer.rows_per_forward,
                                       SC.INFO_MODEL_CONFIG: config.to_dict()})
    return {"windows": int(len(todo)), "scored": n_scored, "risk_rows": len(risk_rows[SC.COL_TRACK_ID]),
            "intervention_path": scorer.path}


def _append_prediction(rows, cols, i, p, intention, fingerprint) -> None:
    rows[SC.COL_SESSION].append(str(cols[LB.COL_SESSION][i]))
    rows[SC.COL_CLIP_ID].append(str(cols[LB.COL_CLIP_ID][i]))
    rows[SC.COL_WINDOW_END_IDX].append(int(cols[LB.COL_WINDOW_END_IDX][i]))
    rows[SC.COL_WINDOW_END_FRAME].append(int(cols[LB.COL_WINDOW_END_FRAME][i]))
    rows[SC.COL_TIMESTAMP_MS].append(int(cols[LB.COL_TIMESTAMP_MS][i]))
    rows[SC.COL_SPLIT].append(str(cols[LB.COL_SPLIT][i] or ""))
    rows[SC.COL_TEST2].append(bool(cols[LB.COL_TEST2][i]))
    rows[SC.COL_RESPONSE].append(int(cols[LB.COL_RESPONSE][i]))
    rows[SC.COL_INTENTION].append(int(cols[LB.COL_INTENTION][i]))
    rows[SC.COL_P_GO].append(float(p[0]))
    rows[SC.COL_P_STOP].append(float(p[1]))
    rows[SC.COL_INTENTION_PROB].append([float(v) for v in intention])
    rows[SC.COL_MODEL_FINGERPRINT].append(fingerprint)


@dataclass(frozen=True)
class ExtraMethods:
    """The optional methods of a clip (schemas/scores.py OPTIONAL_METHODS)."""

    readout_method: str | None = None        # the model variant's attention read-out, if it has one
    saliency: np.ndarray | None = None       # (F, H, W) the user's driver-attention maps
    saliency_reduce: str = "mean"
    source_size: tuple = (0, 0)              # (W, H) source px, what the boxes are in


def method_scores(clip_id: str, end_frame: int, scores: WindowScores, boxes_source: np.ndarray,
                  distance: np.ndarray, extra: ExtraMethods | None = None,
                  box_frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """method -> (n,) score, higher = more risky (schemas/scores.py says what each is).

    ``box_frames`` (n,) = the sampled index each box comes from (driver attention reads that map)."""
    n = len(scores.track_ids)
    optional: dict[str, np.ndarray] = {}
    if extra is not None and extra.readout_method and scores.readout_last is not None:
        optional[extra.readout_method] = scores.readout_last
    if extra is not None and extra.saliency is not None:
        from stages.scoring.saliency import box_saliency
        optional[SC.METHOD_DRIVER_ATTENTION] = box_saliency(extra.saliency, box_frames, boxes_source,
                                                            extra.source_size, extra.saliency_reduce)
    delta = scores.go_removed - scores.go_baseline
    placebo_delta = np.nan_to_num(scores.go_placebo - scores.go_baseline, nan=0.0)
    return {
        SC.METHOD_CAUSATION: scores.go_removed,
        SC.METHOD_CAUSATION_PLACEBO: (delta - placebo_delta).astype(np.float32),
        SC.METHOD_CORRELATION: scores.attention_last,
        SC.METHOD_CORRELATION_MEAN: scores.attention,
        SC.METHOD_RANDOM: random_scores(clip_id, end_frame, n),
        SC.METHOD_NEAREST: (-np.nan_to_num(distance.astype(np.float64), nan=np.inf)).astype(np.float32),
        SC.METHOD_LARGEST_BOX: box_area(boxes_source),
        SC.METHOD_HOLE_VOLUME: scores.hole_area,
        **optional,
    }


def fragments_in_window(graph_arrs: dict, end_idx: int, T: int, object_ids: np.ndarray) -> np.ndarray:
    """(N,) int16 tracklets of each object with a box in the T frames ending at end_idx.

    graph_arrs: OBJECT_ID and OBJECT_TRACK_ID (F, M) of the clip, or {} (each tracklet its own object)."""
    if GR.OBJECT_ID not in graph_arrs:
        return np.ones(len(object_ids), np.int16)
    lo = end_idx - T + 1
    oid = graph_arrs[GR.OBJECT_ID][max(lo, 0):end_idx + 1].ravel()
    tid = graph_arrs[GR.OBJECT_TRACK_ID][max(lo, 0):end_idx + 1].ravel()
    return np.array([max(1, len(np.unique(tid[oid == o]))) for o in np.asarray(object_ids)], np.int16)


def _append_risk(rows, cols, i, scores: WindowScores, classes, distance, scale, end_idx, T, fingerprint,
                 version, clip_id, extra: ExtraMethods | None = None, fragments: np.ndarray | None = None) -> None:
    n = len(scores.track_ids)
    if n == 0:
        return
    if fragments is None:
        fragments = np.ones(n, np.int16)
    boxes = scores.box_model * scale                                       # (n, 4) source px
    gt = np.array([cols[c][i] for c in LB.RISK_BOX], np.float64)          # (4,) source px, NaN if none
    gt_iou = box_iou(boxes, gt[None])[:, 0] if np.all(np.isfinite(gt)) else np.full(n, np.nan)
    end_frame = int(cols[LB.COL_WINDOW_END_FRAME][i])
    delta = scores.go_removed - scores.go_baseline
    per_window = {
        SC.COL_SESSION: str(cols[LB.COL_SESSION][i]), SC.COL_CLIP_ID: str(cols[LB.COL_CLIP_ID][i]),
        SC.COL_WINDOW_END_FRAME: end_frame, SC.COL_TIMESTAMP_MS: int(cols[LB.COL_TIMESTAMP_MS][i]),
        SC.COL_GO_BASELINE: scores.go_baseline, SC.COL_MODEL_FINGERPRINT: fingerprint,
        SC.COL_CODE_VERSION: version, SC.COL_WINDOW_END_IDX: end_idx,
        SC.COL_SPLIT: str(cols[LB.COL_SPLIT][i] or ""), SC.COL_TEST2: bool(cols[LB.COL_TEST2][i]),
        SC.COL_PREDICTED_STOP: scores.go_baseline < 0.5,
    }
    per_track = {
        SC.COL_TRACK_ID: scores.track_ids.astype(np.int64), SC.COL_CLASS: classes,
        **{c: boxes[:, j].astype(np.float64) for j, c in enumerate(SC.BOX)},
        SC.COL_GO_REMOVED: scores.go_removed, SC.COL_DELTA: delta, SC.COL_ATTENTION: scores.attention,
        SC.COL_FRAMES_PRESENT: scores.frames_present,
        SC.COL_LAST_FRAME_IDX: end_idx - T + 1 + scores.last_frame.astype(np.int64),
        SC.COL_GT_IOU: gt_iou, SC.COL_CANDIDATE: scores.candidate, SC.COL_GO_PLACEBO: scores.go_placebo,
        SC.COL_PLACEBO_CLEAR: scores.placebo_clear, SC.COL_ATTENTION_LAST: scores.attention_last,
        SC.COL_DISTANCE: distance, SC.COL_HOLE_AREA: scores.hole_area, SC.COL_FRAGMENTS: fragments,
    }
    box_frames = end_idx - T + 1 + scores.last_frame.astype(np.int64)
    tie_seed = window_seed(clip_id, end_frame)
    for method, value in method_scores(clip_id, end_frame, scores, boxes, distance, extra, box_frames).items():
        rank = ranks(value, scores.track_ids, scores.candidate, tie_seed=tie_seed)
        for k in range(n):
            for c, v in per_window.items():
                rows[c].append(v)
            for c, v in per_track.items():
                rows[c].append(v[k].item() if hasattr(v[k], "item") else v[k])
            rows[SC.COL_RISK_SCORE].append(float(value[k]))
            rows[SC.COL_RANK].append(int(rank[k]))
            rows[SC.COL_METHOD].append(method)


STAGE = Stage(
    name="score",
    run=run,
    version="2",
    inputs=("train", "graphs", "frames", "labels"),
    params=ScoreParams,
    splits=("val", "test"),
    schema_version=SC.SCHEMA_VERSION,
    gpu=True,
    description="DROID risk scores (1+N interventions + placebos per window) and the baselines",
)
