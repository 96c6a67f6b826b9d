"""Stage 3 (beyond the paper): distil the single-shot risk head from the model's own causal
inference (stages/driver_model/single_shot.py).

After stages 1 and 2 the model is frozen (eval mode) and:

1. `distillation_windows` picks train windows labelled Stop, evenly spaced over the train
   set in its order (the paper runs causal inference "given a Stop scenario"; the labels are
   the response labels every source has, no ground truth about causes);
2. per window, the teacher is the scoring code itself (stages/scoring/droid.py,
   `intervention_scorer`, no placebos): delta = go_removed - go_baseline of each object that
   is a node at the last frame (`teacher_targets`);
3. the head's inputs are computed once per window (`DriverModel.risk_head_inputs`): the
   rest of the model is frozen, so they do not change while the head trains;
4. the head alone is fitted with Adam on `distillation_loss` for `iters` steps of
   `batch_size` windows drawn by `schedule.step_rng(seed, 3, step)`, so a run is a function
   of its seed.

Cost: the teacher is causal inference on `windows` windows (1 + N forwards each, what
scoring a test window costs); the fit itself takes seconds.  This stage writes no resumable
checkpoint: a kill re-runs it after stages 1 and 2 resume from theirs.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from schemas import labels as LB
from schemas import train as TR
from stages.driver_model.batch import WindowBatch
from stages.driver_model.single_shot import distillation_loss, last_frame_objects
from stages.training.schedule import step_rng

STAGE = 3           # its rows in the training log
TAU_FLOOR = 1e-4    # the teacher's spread is floored here: a model whose removals change nothing


@dataclass(frozen=True)
class DistillSettings:
    iters: int = 300
    lr: float = 1e-3
    windows: int = 128            # train Stop windows whose causal inference is the teacher
    batch_size: int = 32
    squared_weight: float = 1.0   # distillation_loss: weight of the squared error beside the listwise term
    seed: int = 0


@dataclass
class DistillResult:
    log_rows: dict[str, list] = field(default_factory=dict)
    windows: int = 0              # windows with at least one candidate, fitted
    candidates: int = 0
    tau: float = float("nan")
    teacher_seconds: float = 0.0
    fit_seconds: float = 0.0
    top1_agreement: float = float("nan")   # on the fitted windows with >= 2 candidates, after the fit


def distillation_windows(refs: Sequence, count: int) -> list[int]:
    """Indices into `refs` of up to `count` windows labelled Stop, evenly spaced in their order."""
    stop = [i for i, ref in enumerate(refs) if int(ref.response) == LB.RESPONSE_STOP]
    if len(stop) <= count:
        return stop
    keep = np.linspace(0, len(stop) - 1, count).round().astype(int)
    return [stop[i] for i in keep]


def teacher_targets(scores, window: WindowBatch) -> tuple[np.ndarray, np.ndarray]:
    """(delta (N,) float32, candidate (N,) bool) per node slot of a B=1 window's last frame from
    its causal-inference scores (stages/scoring/droid.py WindowScores): the slot's object's
    go_removed - go_baseline, 0 and False where the slot holds no object."""
    objects = window.node_object[0, -1].cpu().numpy()
    slots = last_frame_objects(window.node_object, window.node_valid)[0].cpu().numpy()
    index = {int(k): i for i, k in enumerate(scores.track_ids)}
    delta = np.zeros(len(objects), np.float32)
    cand = np.zeros(len(objects), bool)
    for n in np.flatnonzero(slots):
        i = index.get(int(objects[n]))
        if i is None or not scores.candidate[i]:
            continue
        delta[n] = scores.go_removed[i] - scores.go_baseline
        cand[n] = True
    return delta, cand


def window_teacher(model, scorer, window: WindowBatch, device: str) -> tuple[np.ndarray, np.ndarray]:
    """The training signal of one B=1 window: `teacher_targets` of the scoring code's causal
    inference (`scorer` from stages/scoring/droid.py `intervention_scorer`, no placebos)."""
    with torch.inference_mode():
        scores = scorer.score_window(model, window.to(device), device, placebo=False)
    return teacher_targets(scores, window)


def distil_single_shot(model, windows: Iterable[WindowBatch], settings: DistillSettings, *, device: str,
                       first_global_step: int = 0, progress: Callable[[int], object] | None = None) -> DistillResult:
    """Fit `model.risk_head` in place on the teacher of each B=1 window of `windows` (module note);
    its log rows count global steps on from `first_global_step` (stages 1 and 2)."""
    from stages.scoring.droid import intervention_scorer

    if model.risk_head is None:
        raise ValueError("distil_single_shot: the model has no single-shot risk head (ModelConfig.single_shot)")
    result = DistillResult(log_rows={c: [] for c in TR.TRAIN_LOG_COLUMNS})
    was_training = model.training
    model.eval()
    scorer = intervention_scorer(model, "auto", device, chunk_size=8)
    inputs, targets, masks, objects, valids = [], [], [], [], []
    t0 = time.perf_counter()
    for window in windows:
        window = window.to(device)
        delta, cand = window_teacher(model, scorer, window, device)
        if not cand.any():
            continue
        nodes, attention, ego = model.risk_head_inputs(window)
        inputs.append((nodes.cpu(), attention.cpu(), ego.cpu()))
        targets.append(torch.from_numpy(delta)[None])
        masks.append(torch.from_numpy(cand)[None])
        objects.append(window.node_object.cpu())
        valids.append(window.node_valid.cpu())
    result.teacher_seconds = time.perf_counter() - t0
    result.windows = len(targets)
    if not targets:
        model.train(was_training)
        return result
    nodes, attention, ego = (torch.cat([i[k] for i in inputs]).to(device) for k in range(3))
    teacher, cand = torch.cat(targets).to(device), torch.cat(masks).to(device)
    node_object, node_valid = torch.cat(objects).to(device), torch.cat(valids).to(device)
    result.candidates = int(cand.sum())
    result.tau = max(float(teacher[cand].std(unbiased=False)) if result.candidates > 1 else 0.0, TAU_FLOOR)

    head = model.risk_head
    head.output_scale.fill_(result.tau)
    head.train()
    optimizer = torch.optim.Adam(head.parameters(), lr=settings.lr)
    w = teacher.shape[0]
    t_fit = t1 = time.perf_counter()
    for step in range(1, settings.iters + 1):
        rng = step_rng(settings.seed, STAGE, step)
        rows = torch.from_numpy(np.sort(rng.choice(w, size=min(settings.batch_size, w), replace=False)))
        rows = rows.to(device)
        with torch.enable_grad():
            pred = head(nodes[rows], attention[rows], ego[rows], node_object[rows], node_valid[rows])
            loss = distillation_loss(pred, teacher[rows], cand[rows], result.tau, settings.squared_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
        optimizer.step()
        now = time.perf_counter()
        _log(result.log_rows, step, first_global_step + step, loss.item(), settings.lr, len(rows),
             len(rows) / max(now - t1, 1e-9))
        t1 = now
        if progress:
            progress(1)
    result.fit_seconds = time.perf_counter() - t_fit
    with torch.no_grad():
        pred = head(nodes, attention, ego, node_object, node_valid)
    ranked = cand.sum(dim=1) >= 2
    if bool(ranked.any()):
        neg = torch.finfo(pred.dtype).min
        pick_s = torch.where(cand, pred, torch.full_like(pred, neg)).argmax(dim=1)
        pick_t = torch.where(cand, teacher, torch.full_like(teacher, neg)).argmax(dim=1)
        result.top1_agreement = float((pick_s == pick_t)[ranked].float().mean())
    model.train(was_training)
    return result


def _log(rows: dict[str, list], step: int, global_step: int, loss: float, lr: float, batch: int,
         rate: float) -> None:
    nan = float("nan")
    values = {TR.COL_STEP: step, TR.COL_GLOBAL_STEP: global_step, TR.COL_STAGE: STAGE, TR.COL_LOSS: loss,
              TR.COL_RESPONSE_LOSS: nan, TR.COL_INTENTION_LOSS: nan, TR.COL_FUTURE_LOSS: nan, TR.COL_LR: lr,
              TR.COL_WINDOWS_PER_S: rate, TR.COL_AUGMENTED: 0, TR.COL_BATCH_SIZE: batch, TR.COL_PLACEBO_HOLES: 0,
              TR.COL_DECOY_HOLES: 0}
    for c in TR.TRAIN_LOG_COLUMNS:
        rows[c].append(values[c])
