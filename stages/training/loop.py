"""The two-stage optimisation of the driver model (paper section 6.1, docs/MODEL.md).

Stage 1 fits the backbone on intention (cross-entropy on the intention logits
that `DriverModel.forward_backbone_intention` computes from Mixed_5c; GCN and
TRN are not involved).  Stage 2 fits the whole model on the response, plus
the intention loss for the variants whose head reads the intention
(`ModelConfig.joint_intention`), with intervention augmentation: every Go
window with more than one tracklet loses one tracklet chosen at random
(paper Algorithm 1), through `intervention.remove_tracklet`, the same
function scoring uses; `augment: placebo` adds holes where there is no object,
in Stop windows too (augment.py), so that a hole alone predicts nothing.  With the TRN head the decoder is supervised as in TRN:
the forecast of step t, j is scored against the response label of frame t + j
(`future_cross_entropy`, weight `future_loss_weight`; labels past the clip's
end or before its first window are masked).

Both stages optimise `model.parameters()` with Adam (defaults β = (0.9,
0.999), ε = 1e-8, as the paper): in stage 1 the graph/head parameters get no
gradient, and Adam leaves parameters without a gradient untouched, so this
equals optimising the backbone alone.  Stage 2 fine-tunes everything ("we
finetune the network", paper).

Reproducibility: see schedule.py.  On CPU, deterministic algorithms are
switched on for the duration of training.  A checkpoint (model, optimizer,
AMP scaler, torch RNG state, stage, step, log so far) is written atomically to
the scratch directory every `checkpoint_every` steps and at the end of stage
1; a new run with the same fingerprint resumes from it and produces the same
weights as an uninterrupted run.

Mixed precision (cuda only): bfloat16 autocast when the GPU supports it (no
loss scaling needed), else float16 with a GradScaler.  Losses are computed in
float32.
"""
from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from schemas import labels as LB
from schemas import train as TR
from stages.driver_model.batch import WindowBatch
from stages.driver_model.windows import WindowDataset, collate
from stages.training.schedule import StepBatchSampler, step_rng, torch_seed

CHECKPOINT_NAME = "train_state.pt"
log = logging.getLogger("stages.train")


@dataclass(frozen=True)
class LoopSettings:
    """What the loop needs from the stage params, resolved (no Nones)."""

    stage1_iters: int
    stage1_lr: float
    stage2_iters: int
    stage2_lr: float
    batch_size: int
    seed: int = 0
    augment: bool = True
    augment_prob: float = 1.0
    placebo: bool = False             # also placebo holes (augment.py), Stop windows included
    placebo_prob: float = 0.25
    category: bool = False            # also category-aware removals in Stop windows (augment.py)
    category_prob: float = 0.5
    category_decoys: bool = False     # the cause's kind kept beside decoys of it (augment.py)
    counterfactual: bool = False      # also removals in Stop windows labelled by SynthHDD truth (augment.py)
    counterfactual_prob: float = 0.5
    counterfactual_decoys: bool = False  # the removal's other branch cuts a decoy of the same object (augment.py)
    removal_sampling: Any = None      # augment.RemovalSampling; None = Algorithm 1's uniform draw
    intention_loss_weight: float = 1.0
    future_loss_weight: float = 1.0   # TRN decoder forecasts vs the labels of frames t+1..t+dec
    response_class_weights: tuple[float, float] | None = None  # (go, stop); None = plain CE
    num_workers: int = 0
    checkpoint_every: int = 50
    amp: bool = True
    fingerprint: str = ""


@dataclass
class LoopResult:
    log_rows: dict[str, list] = field(default_factory=dict)
    resumed_from: tuple[int, int] | None = None  # (stage, step) of the checkpoint used
    steps: dict[str, int] = field(default_factory=dict)


# -- losses and augmentation ---------------------------------------------------------

def masked_cross_entropy(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None):
    """Mean CE over rows with target >= 0 (0 with a graph when none is labelled)."""
    logits = logits.float()
    keep = target >= 0
    if not bool(keep.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits[keep], target[keep], weight=weight)


def future_cross_entropy(future_logits: torch.Tensor, future_response: torch.Tensor,
                         weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean CE of the TRN decoder's forecasts (B, T, dec, C) against the labels of the frames
    they forecast (B, T, dec), over the known labels (-1: past the clip's end or unlabelled)."""
    return masked_cross_entropy(future_logits.reshape(-1, future_logits.shape[-1]),
                                future_response.reshape(-1).to(future_logits.device), weight)


def choose_interventions(batch: WindowBatch, rng: np.random.Generator, prob: float = 1.0,
                         sampling=None) -> torch.Tensor:
    """Track id to remove per row (B,) int64, -1 = none (paper Algorithm 1).

    A row qualifies when its response is Go and more than one distinct
    tracklet appears among its valid Thing nodes (ego and empty slots excluded).
    The draw order is fixed (rows in order, one uniform then one choice per
    qualifying row) so the choice is a function of the step's rng alone.  The
    choice is uniform (Algorithm 1) unless ``sampling`` (augment.RemovalSampling,
    `train.params.removal_sampling`) weighs the objects by class.
    """
    from stages.training.augment import draw_object, object_classes, require_node_classes

    B = batch.batch_size
    chosen = torch.full((B,), -1, dtype=torch.int64)
    node_class = require_node_classes(batch, sampling)
    for b in range(B):
        if int(batch.response[b]) != LB.RESPONSE_GO:
            continue
        ids = batch.node_object[b][batch.node_valid[b] & (batch.node_object[b] >= 0)]
        tracks = torch.unique(ids)  # sorted
        if tracks.numel() <= 1:
            continue
        if rng.random() >= prob:
            continue
        objects = tracks.detach().cpu().numpy()
        classes = None if node_class is None else object_classes(
            batch.node_object[b].detach().cpu().numpy(), batch.node_valid[b].detach().cpu().numpy(),
            node_class[b], objects)
        k = draw_object(objects, classes, rng, sampling)
        if k is not None:
            chosen[b] = int(k)
    return chosen


# -- checkpoints ------------------------------------------------------------------------

def _ckpt_path(scratch: str) -> str:
    return os.path.join(scratch, CHECKPOINT_NAME)


def save_state(scratch: str, *, model, optimizer, scaler, stage: int, step: int, log_rows, fingerprint: str):
    """Atomic write of the resumable training state (loadable with weights_only=True)."""
    os.makedirs(scratch, exist_ok=True)
    state = {
        "fingerprint": fingerprint,
        "stage": stage,
        "step": step,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scaler": scaler.state_dict() if scaler is not None else {},
        "torch_rng": torch.get_rng_state(),
        "log": log_rows,
    }
    tmp = _ckpt_path(scratch) + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, _ckpt_path(scratch))


def load_state(scratch: str, fingerprint: str) -> dict | None:
    """The checkpoint in `scratch` if it belongs to this fingerprint, else None."""
    path = _ckpt_path(scratch)
    if not os.path.exists(path):
        return None
    state = torch.load(path, map_location="cpu", weights_only=True)
    if state.get("fingerprint") != fingerprint:
        log.warning("ignoring checkpoint %s: it belongs to fingerprint %s, not %s",
                    path, str(state.get("fingerprint"))[:12], fingerprint[:12])
        return None
    return state


# -- the loop -----------------------------------------------------------------------------

@contextlib.contextmanager
def _deterministic(enabled: bool):
    before = torch.are_deterministic_algorithms_enabled()
    before_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    if enabled:
        torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before, warn_only=before_warn)


def _amp(device: str, enabled: bool):
    """(autocast context factory, GradScaler or None) for the device."""
    if not (enabled and device.startswith("cuda")):
        return contextlib.nullcontext, None
    if torch.cuda.is_bf16_supported():
        return (lambda: torch.autocast("cuda", dtype=torch.bfloat16)), None
    return (lambda: torch.autocast("cuda", dtype=torch.float16)), torch.amp.GradScaler("cuda")


def _workers(requested: int) -> int:
    # a daemonic process (e.g. a Dask worker) may not fork DataLoader workers
    if requested and multiprocessing.current_process().daemon:
        log.warning("running inside a daemonic process: DataLoader workers disabled (num_workers=0)")
        return 0
    return requested


def _new_log() -> dict[str, list]:
    return {c: [] for c in TR.TRAIN_LOG_COLUMNS}


def _global_step(settings: LoopSettings, stage: int, step: int) -> int:
    """The step counted across both stages (stage 2 continues after stage 1's iterations)."""
    return step + (settings.stage1_iters if stage == 2 else 0)


def _checkpoint_due(step: int, iters: int, every: int) -> bool:
    """Whether a checkpoint is written after `step`: every `every` steps and at the stage's last."""
    return step % every == 0 or step == iters


@dataclass(frozen=True)
class StepContext:
    """What every step of a run shares: its settings, device, mixed precision and response weights."""

    settings: LoopSettings
    device: str
    autocast: Callable[[], Any] = contextlib.nullcontext
    scaler: Any = None                           # GradScaler (float16 AMP), else None
    response_weight: torch.Tensor | None = None  # class weights of the response CE; None = plain CE
    joint_intention: bool = True                 # stage 2 also fits the intention (ModelConfig)

    @classmethod
    def build(cls, config, settings: LoopSettings, device: str) -> "StepContext":
        """The context of a run of `settings` on `device` for a model of `config`."""
        autocast, scaler = _amp(device, settings.amp)
        weight = (torch.tensor(settings.response_class_weights, dtype=torch.float32, device=device)
                  if settings.response_class_weights is not None else None)
        return cls(settings, device, autocast, scaler, weight, bool(getattr(config, "joint_intention", True)))


def _resume(model, scratch: str, settings: LoopSettings, result: LoopResult,
            progress: Callable[[int], Any] | None) -> tuple[dict | None, int, int]:
    """Load this fingerprint's checkpoint into `model` and `result`: (state or None, stage, step)."""
    state = load_state(scratch, settings.fingerprint)
    if state is None:
        return None, 1, 0
    model.load_state_dict(state["model"])
    stage, step = int(state["stage"]), int(state["step"])  # not a column: checkpoint keys
    result.log_rows = {c: list(state["log"].get(c, [])) for c in TR.TRAIN_LOG_COLUMNS}
    result.resumed_from = (stage, step)
    log.info("resuming training from stage %d step %d", stage, step)
    if progress:
        progress(_global_step(settings, stage, step))
    return state, stage, step


def _stage_optimizer(model, lr: float, state: dict | None, scaler) -> torch.optim.Optimizer:
    """Adam over all parameters for one stage; with `state`, its optimizer, scaler and torch RNG restored."""
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        if scaler is not None and state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        torch.set_rng_state(state["torch_rng"])
    return optimizer


def augment_batch(batch: WindowBatch, settings: LoopSettings, stage: int,
                  step: int) -> tuple[WindowBatch, int, int, int]:
    """Intervention augmentation of a step's batch: (batch, augmented rows, holed rows, decoy rows)."""
    rng = step_rng(settings.seed, stage, step)
    track_ids = choose_interventions(batch, rng, settings.augment_prob, settings.removal_sampling)
    holes, n_holes, n_decoys = None, 0, 0
    if settings.placebo:  # chosen on the batch before any removal (augment.py)
        from stages.training.augment import choose_placebo_holes
        holes, n_holes = choose_placebo_holes(batch, rng, settings.augment_prob, settings.placebo_prob,
                                              settings.removal_sampling)
    removals, decoy_of = None, []
    if settings.category:  # also chosen on the untouched batch
        from stages.training.augment import choose_category_interventions
        removals, new_response, decoy_of = choose_category_interventions(
            batch, rng, settings.category_prob, decoys=settings.category_decoys)
    if settings.counterfactual:  # chosen on the untouched batch, like the category removals
        from stages.training.augment import choose_counterfactual_interventions
        removals, new_response, decoy_of = choose_counterfactual_interventions(
            batch, rng, settings.counterfactual_prob, decoys=settings.counterfactual_decoys)
    if any(decoy_of):
        from stages.training.augment import decoy_holes
        decoys, n_decoys = decoy_holes(batch, decoy_of, rng)
        placebo = torch.full(decoys.shape[:2] + (1, 4), float("nan")) if holes is None else holes[:, :, None]
        holes = torch.cat([placebo, decoys], dim=2)          # (B, T, 1 + J, 4)
        n_holes = int(torch.isfinite(holes).all(-1).any(-1).any(-1).sum())
    n_aug = int((track_ids >= 0).sum())
    if n_aug:
        from stages.driver_model.intervention import remove_tracklet
        batch = remove_tracklet(batch, track_ids)
    if removals is not None and any(removals):
        from stages.training.augment import apply_category_interventions
        batch = apply_category_interventions(batch, removals, new_response)
        n_aug += sum(1 for r in removals if r)
    if n_holes:
        from stages.driver_model.intervention import remove_boxes
        batch = remove_boxes(batch, holes)
    return batch, n_aug, n_holes, n_decoys


def _losses(model, batch: WindowBatch, stage: int, ctx: StepContext):
    """Forward pass and the stage's objective: (loss, response, intention, future loss), NaN where unused."""
    s = ctx.settings
    future_loss = torch.tensor(float("nan"))
    with ctx.autocast():
        if stage == 1:
            intention_loss = masked_cross_entropy(model.forward_backbone_intention(batch), batch.intention)
            return intention_loss, torch.tensor(float("nan")), intention_loss, future_loss
        out = model(batch)
        response_loss = masked_cross_entropy(out.response_logits, batch.response, ctx.response_weight)
        loss = response_loss
        if ctx.joint_intention and s.intention_loss_weight:
            intention_loss = masked_cross_entropy(out.intention_logits, batch.intention)
            loss = loss + s.intention_loss_weight * intention_loss
        else:
            intention_loss = torch.tensor(float("nan"))
        if s.future_loss_weight and out.future_logits is not None and batch.future_response is not None:
            future_loss = future_cross_entropy(out.future_logits, batch.future_response, ctx.response_weight)
            loss = loss + s.future_loss_weight * future_loss
    return loss, response_loss, intention_loss, future_loss


def _optimise(loss: torch.Tensor, optimizer, scaler) -> None:
    """Backward pass and one optimizer step, through the GradScaler when float16 AMP has one."""
    if scaler is None:
        loss.backward()
        optimizer.step()
        return
    scaler.scale(loss).backward()
    scaler.step(optimizer)
    scaler.update()


def train_step(model, optimizer, batch: WindowBatch, ctx: StepContext, *, stage: int, step: int, lr: float,
               t0: float) -> tuple[dict[str, Any], float]:
    """Optimise on `batch` as 1-based `step` of `stage`, begun at `t0`: (its log row, when it ended)."""
    s = ctx.settings
    torch.manual_seed(torch_seed(s.seed, stage, step))
    n_aug = n_holes = n_decoys = 0
    if stage == 2 and s.augment:
        batch, n_aug, n_holes, n_decoys = augment_batch(batch, s, stage, step)
    batch = batch.to(ctx.device, non_blocking=True)
    optimizer.zero_grad(set_to_none=True)
    loss, response_loss, intention_loss, future_loss = _losses(model, batch, stage, ctx)
    if not torch.isfinite(loss.detach()):
        raise FloatingPointError(f"training stage {stage} step {step}: loss is {loss.item()}")
    _optimise(loss, optimizer, ctx.scaler)
    now = time.perf_counter()
    row = {TR.COL_STEP: step, TR.COL_GLOBAL_STEP: _global_step(s, stage, step), TR.COL_STAGE: stage,
           TR.COL_LOSS: loss.item(), TR.COL_RESPONSE_LOSS: response_loss.item(),
           TR.COL_INTENTION_LOSS: intention_loss.item(), TR.COL_FUTURE_LOSS: future_loss.item(), TR.COL_LR: lr,
           TR.COL_WINDOWS_PER_S: batch.batch_size / max(now - t0, 1e-9), TR.COL_AUGMENTED: n_aug,
           TR.COL_BATCH_SIZE: batch.batch_size, TR.COL_PLACEBO_HOLES: n_holes, TR.COL_DECOY_HOLES: n_decoys}
    return row, now


def _run_stage(model, dataset: WindowDataset, optimizer, ctx: StepContext, result: LoopResult, *, stage: int,
               iters: int, lr: float, first: int, scratch: str, workers: int,
               progress: Callable[[int], Any] | None) -> int:
    """Steps first+1 .. iters of `stage`, logged into `result` and checkpointed: the last step done."""
    s = ctx.settings
    sampler = StepBatchSampler(len(dataset), s.batch_size, s.seed, stage, first, iters)
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, num_workers=workers,
                        pin_memory=ctx.device.startswith("cuda"))
    model.train()
    step = first
    t0 = time.perf_counter()
    for batch in loader:
        step += 1  # 1-based step that this batch completes
        row, t0 = train_step(model, optimizer, batch, ctx, stage=stage, step=step, lr=lr, t0=t0)
        for c in TR.TRAIN_LOG_COLUMNS:
            result.log_rows[c].append(row[c])
        if progress:
            progress(1)
        if _checkpoint_due(step, iters, s.checkpoint_every):
            save_state(scratch, model=model, optimizer=optimizer, scaler=ctx.scaler, stage=stage, step=step,
                       log_rows=result.log_rows, fingerprint=s.fingerprint)
    return step


def run_training(model, config, dataset: WindowDataset, settings: LoopSettings, *, device: str,
                 scratch: str, progress: Callable[[int], Any] | None = None) -> LoopResult:
    """Train `model` in place through both stages; see module doc.

    `progress(n)` is called with the number of steps done after each step.
    """
    result = LoopResult(log_rows=_new_log())
    state, start_stage, start_step = _resume(model, scratch, settings, result, progress)
    model.to(device)
    ctx = StepContext.build(config, settings, device)
    workers = _workers(settings.num_workers)
    stages = ((1, settings.stage1_iters, settings.stage1_lr), (2, settings.stage2_iters, settings.stage2_lr))
    with _deterministic(not device.startswith("cuda")):
        for stage, iters, lr in stages:
            if stage < start_stage:
                continue
            resumed = stage == start_stage  # only the stage resumed into continues; the next starts fresh
            first = start_step if resumed else 0
            # restored even when no step is left, so that the torch RNG is the checkpoint's
            optimizer = _stage_optimizer(model, lr, state if resumed else None, ctx.scaler)
            if first >= iters:
                continue
            result.steps[f"stage{stage}"] = _run_stage(
                model, dataset, optimizer, ctx, result, stage=stage, iters=iters, lr=lr, first=first,
                scratch=scratch, workers=workers, progress=progress)
    return result


@dataclass(frozen=True)
class Predictions:
    """Softmax outputs over a dataset in order, and its labels (-1 unlabelled)."""

    response: np.ndarray         # (n, 2) float
    intention: np.ndarray        # (n, C) float
    response_label: np.ndarray   # (n,) int64
    intention_label: np.ndarray  # (n,) int64


@torch.no_grad()
def predict(model, dataset: WindowDataset, *, device: str, batch_size: int, num_workers: int = 0,
            amp: bool = True) -> Predictions:
    """Softmax outputs over `dataset` in order: response (n, 2), intention (n, C), labels."""
    model.eval()
    autocast, _ = _amp(device, amp)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate,
                        num_workers=_workers(num_workers))
    resp, intent, y_r, y_i = [], [], [], []
    for batch in loader:
        gpu_batch = batch.to(device, non_blocking=True)
        with autocast():
            out = model(gpu_batch)
        resp.append(torch.softmax(out.response_logits.float(), dim=1).cpu())
        intent.append(torch.softmax(out.intention_logits.float(), dim=1).cpu())
        y_r.append(batch.response)
        y_i.append(batch.intention)
    if not resp:
        return Predictions(np.zeros((0, 2)), np.zeros((0, 12)), np.zeros(0, np.int64), np.zeros(0, np.int64))
    return Predictions(torch.cat(resp).numpy(), torch.cat(intent).numpy(), torch.cat(y_r).numpy(),
                       torch.cat(y_i).numpy())


def response_counts(refs: Sequence) -> tuple[int, int]:
    """(go, stop) counts of labelled windows."""
    r = np.array([ref.response for ref in refs], dtype=np.int64)
    return int((r == LB.RESPONSE_GO).sum()), int((r == LB.RESPONSE_STOP).sum())
