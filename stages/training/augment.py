"""Placebo holes for intervention augmentation (`train.params.augment: placebo`).

Paper Algorithm 1 removes one object from every eligible Go window and never
touches a Stop window, so "a hole means Go" is the easiest thing a model can
learn from it.  The placebo mode keeps Algorithm 1 and adds holes that carry
no information about the label:

* every Stop window that Algorithm 1 would have touched were it Go (more than
  one object among its valid nodes) gets, with the same probability
  ``augment_prob``, one placebo hole; so eligible windows get one hole each
  whatever their label;
* every window (Go or Stop, at least one object) gets, with probability
  ``placebo_prob``, a placebo hole (one per window at most), so a hole where
  there is no object is seen with both labels.

A placebo hole is the scoring placebo (stages/scoring/placebo.py): the boxes
of one of the window's own objects (drawn uniformly, as Algorithm 1 draws the
object it removes, so holes have the size and duration distribution of real
removals), translated to a place where they overlap no tracked box in any
frame.  A window where no clear place exists gets no hole.  Only the mask and
the pixels are cut; no node changes (there is no object to drop).

Category-aware counterfactuals (`augment: category`, beyond the paper)
----------------------------------------------------------------------
Placebo holes balance holes, not removals: Algorithm 1 still drops a real object
(its pixels *and* its node) only from Go windows, so "one object fewer means Go"
stays learnable.  The category mode adds real removals to Stop windows whose
outcome the labels already tell, using only the cause label every Stop of HDD
carries (its category, not its object; CAUSE_THING_CLASSES below):

* with probability ``category_prob`` an eligible Stop window loses every object
  of one kind (vehicles or persons):
  - **the cause's kind**: every object whose class can be the cause (all
    vehicles for congestion, crossing or parked vehicle; all persons for a
    crossing pedestrian) is removed and the label becomes Go — nothing of the
    cause's kind is left to stop for;
  - **another kind**: every object of a kind that cannot be the cause (either
    kind when the cause is a sign or a red light) is removed and the label
    stays Stop;
  drawn 50 / 50 where both exist.  Both branches remove whole kinds, so the
  number of holes says nothing about the label.  The TRN decoder's future
  labels of a row whose label changed are masked (unknown), not guessed.
* An object's class is the class of its valid nodes in the window; objects that
  are never a node in the window have no class here and are left in place.

Decoys (``category_decoys``).  The cause's kind is often the big objects ahead (all
vehicles for a congestion), so its removal leaves large holes on the road, and the other
kind's removal small ones: hole size still tells Go from Stop (the +0.12 placebo effect
mid-event in README "Benchmark results").  With decoys, where the cause's kind is present
the draw is 50 / 50 between removing it (label Go) and keeping it while cutting a decoy of
each of its objects (label stays Stop, and another kind is removed where one exists): a
decoy is the scoring placebo of that object (its boxes translated, same image row first,
to where they overlap no tracked box nor an earlier decoy).  Both branches then cut the
same number of holes of the same sizes at the same distances ahead; only whether the
objects are still there tells the label.  A decoy with no clear place is left out.

Counterfactual-supervised removals (`augment: counterfactual`, beyond the paper, SynthHDD only)
-----------------------------------------------------------------------------------------------
Uses synthetic truth no real dataset has: for each Stop window, which of its objects the ego
would not have stopped for were it absent (the labels stage's counterfactual table, matched to
the window's objects: ``WindowBatch.object_causal``).  On top of placebo holes, with probability
``counterfactual_prob`` an eligible Stop window (at least one object of known truth) loses one
object with its pixels and its node: a causal one (label becomes Go) or a non-causal one (label
stays Stop), 50 / 50 where both exist, else whichever exists; then an object of that group
uniformly.  Removing one object is exactly the intervention the ground truth answers (the
re-simulated ego without that object alone), so the label is the world's, not a guess.  The
TRN decoder's future labels of a relabelled row are masked, as for category removals.

Causal objects are mostly the large ones ahead, so a large hole still meant Go (the masking
variant's hole effect by hole size, README "Counterfactual-supervised training").  With
``counterfactual_decoys``, a row with a causal object draws one causal object k and, where there
is one, one non-causal object j, then 50 / 50: remove k (label Go) and cut a decoy of j, or remove
j (label stays Stop, or no removal where there is no j) and cut a decoy of k.  A decoy is a
placebo of that object, placed as the category decoys are.  Both branches then cut a hole the
size of k and, where j exists, one the size of j; only which object is really gone tells the
label.  Rows without a causal object lose a non-causal one, as without decoys.

Which object a removal takes (`train.params.removal_sampling`, beyond the paper)
---------------------------------------------------------------------------------
Algorithm 1 draws the removed object uniformly among a window's objects, so removals follow the
objects' own mix (vehicles outnumber pedestrians 17:1 on HDD, paper section 7.3.3).  The
category-aware intervention the paper proposes draws it with class-aware probabilities
(RemovalSampling): ``balanced`` gives each kind of object present in the window (vehicles,
persons: the kinds of CAUSE_THING_CLASSES) the same chance, then an object of that kind
uniformly; a mapping ``{class: weight}`` (labelspace.THING_CLASSES names; a class not named
weighs 1, 0 = never removed) draws an object with probability proportional to its class's
weight.  Placebo holes copy the object drawn the same way, so holes keep the size distribution
of the removals.  An object's class is the class of its first valid node in the window.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np
import torch

from schemas import hdd_layout as HL
from schemas import labels as LB
from schemas import labelspace as LSP
from stages.driver_model.batch import WindowBatch
from stages.driver_model.intervention import remove_tracklet
from stages.scoring.droid import RowBoxes
from stages.scoring.placebo import placebo_boxes

AUGMENT_MODES = ("paper", "placebo", "category", "counterfactual")

# The Thing classes (labelspace.THING_CLASSES) an object must have to be the cause of a Stop
# with this cause label (hdd_layout.CAUSE_CLASSES); () = the cause is not an object (sign, red
# light), so no object is.  Crossing vehicle covers cyclists (stages/synth/events.py).  Kept
# here, not in schemas/: only this augmentation reads it, and every stage that imports
# hdd_layout would go stale with it.
_VEHICLES = ("car", "bicycle", "motorcycle", "bus", "train", "truck")
CAUSE_THING_CLASSES = {
    "congestion": _VEHICLES,
    "crossing vehicle": _VEHICLES,
    "parked vehicle": _VEHICLES,
    "crossing pedestrian": ("person",),
    "sign": (),
    "red light": (),
}


REMOVAL_SAMPLINGS = ("uniform", "balanced")


@dataclass(frozen=True)
class RemovalSampling:
    """A non-uniform draw of the object an intervention removes (module note); None stands for
    Algorithm 1's uniform draw, whose rng use is left exactly as it was."""

    class_weights: tuple[float, ...] | None = None   # per THING_CLASSES index; None = balanced by kind

    @classmethod
    def from_param(cls, value) -> "RemovalSampling | None":
        """`train.params.removal_sampling` ("uniform", "balanced" or {class: weight}), checked."""
        if value is None or value == "uniform":
            return None
        if value == "balanced":
            return cls()
        if not isinstance(value, Mapping):
            raise ValueError(f"train.params.removal_sampling={value!r}: expected one of {REMOVAL_SAMPLINGS} "
                             f"or a mapping {{class: weight}} over {list(LSP.THING_CLASSES)}")
        unknown = sorted(str(c) for c in value if c not in LSP.THING_INDEX)
        if unknown:
            raise ValueError(f"train.params.removal_sampling: unknown classes {unknown}; "
                             f"the classes are {list(LSP.THING_CLASSES)}")
        weights = [1.0] * len(LSP.THING_CLASSES)
        for name, weight in value.items():
            try:
                weight = float(weight)
            except (TypeError, ValueError):
                weight = float("nan")
            if not (np.isfinite(weight) and weight >= 0):
                raise ValueError(f"train.params.removal_sampling: the weight of {name!r} must be a finite "
                                 f"number >= 0, got {value[name]!r}")
            weights[LSP.THING_INDEX[name]] = weight
        return cls(tuple(weights))

    def probabilities(self, classes: np.ndarray) -> np.ndarray | None:
        """(n,) the chance of each of a window's n objects, from their THING_CLASSES indices
        (-1: unknown, weight 1 / a group of its own); None when every weight is 0."""
        classes = np.asarray(classes, np.int64)
        if self.class_weights is None:
            kinds, _ = _kinds()
            group = np.array([next((i for i, kind in enumerate(kinds) if c in kind), len(kinds) + c + 1)
                              for c in classes], np.int64)
            _, inverse, counts = np.unique(group, return_inverse=True, return_counts=True)
            weights = 1.0 / counts[inverse]
        else:
            table = np.asarray(self.class_weights, np.float64)
            weights = np.where(classes >= 0, table[np.clip(classes, 0, len(table) - 1)], 1.0)
        total = float(weights.sum())
        return weights / total if total > 0 else None


def draw_object(objects: np.ndarray, classes: np.ndarray | None, rng: np.random.Generator,
                sampling: RemovalSampling | None):
    """One of ``objects`` (a window's distinct object ids) drawn as ``sampling`` says, or None
    when its weights leave none; uniform (Algorithm 1: one ``rng.integers``) without sampling."""
    if sampling is None:
        return objects[int(rng.integers(len(objects)))]
    p = sampling.probabilities(classes)
    return None if p is None else objects[int(rng.choice(len(objects), p=p))]


def object_classes(node_object: np.ndarray, node_valid: np.ndarray, node_class: np.ndarray | None,
                   objects: np.ndarray) -> np.ndarray | None:
    """(n,) THING_CLASSES index of each object of one row (its first valid node's; -1 none);
    None without node classes."""
    if node_class is None:
        return None
    valid = node_valid & (node_object >= 0)
    ids, first = np.unique(node_object[valid], return_index=True)
    cls_of = dict(zip(ids.tolist(), node_class[valid][first].tolist()))
    return np.array([cls_of.get(int(k), -1) for k in objects], np.int64)


def require_node_classes(batch: WindowBatch, sampling: RemovalSampling | None) -> np.ndarray | None:
    """The batch's (B, T, N) node classes as numpy where ``sampling`` needs them."""
    if sampling is None:
        return None
    if batch.node_class is None:
        raise ValueError("train.params.removal_sampling: a class-aware draw needs the windows' node classes "
                         "(a graphs artifact with node_class)")
    return batch.node_class.detach().cpu().numpy()


def augment_mode(value) -> str | None:
    """`train.params.augment` as a mode: True / "paper" -> "paper", "placebo", False / "none" -> None."""
    if value is True or value == "paper":
        return "paper"
    if value is False or value in (None, "none"):
        return None
    if value in AUGMENT_MODES:
        return value
    raise ValueError(f"train.params.augment={value!r}: expected true, false or one of {list(AUGMENT_MODES)}")


def choose_placebo_holes(batch: WindowBatch, rng: np.random.Generator, stop_prob: float,
                         any_prob: float, sampling: RemovalSampling | None = None) -> tuple[torch.Tensor, int]:
    """(B, T, 4) float32 hole boxes (model px, NaN = none) and the number of rows with a hole.

    Draw order is fixed per row (two uniforms, then the object and the placement) so the
    holes are a function of the step's rng and the batch alone.  The object copied is drawn
    as removals draw theirs (``sampling``; module note).
    """
    B, T = batch.node_valid.shape[:2]
    holes = np.full((B, T, 4), np.nan, np.float32)
    h, w = batch.frames.shape[2:4]
    rows = RowBoxes(batch)
    node_class = require_node_classes(batch, sampling)
    made = 0
    for b in range(B):
        objects = np.unique(rows.node_object[b][rows.thing_nodes(b)])
        u_stop, u_any = rng.random(), rng.random()
        is_stop = int(batch.response[b]) == LB.RESPONSE_STOP
        if not ((is_stop and len(objects) > 1 and u_stop < stop_prob) or (len(objects) and u_any < any_prob)):
            continue
        classes = None if node_class is None else object_classes(
            rows.node_object[b], rows.node_valid[b], node_class[b], objects)
        k = draw_object(objects, classes, rng, sampling)
        if k is None:
            continue
        k = int(k)
        others, ok = rows.tracked(b)
        placebo = placebo_boxes(rows.own(b, k), others, ok, w, h, rng)
        if placebo is None or not placebo.clear:
            continue  # never cut over an object
        holes[b] = placebo.boxes
        made += 1
    return torch.from_numpy(holes), made


def _kinds() -> tuple[list[set[int]], dict[int, int | None]]:
    """The kinds of object (sets of THING_CLASSES indices) and, per CAUSE_CLASSES index, the
    kind that can be that cause (None: no object can)."""
    kinds: list[set[int]] = []
    cause_kind: dict[int, int | None] = {}
    for cause, classes in CAUSE_THING_CLASSES.items():
        idx = {LSP.THING_INDEX[c] for c in classes}
        if idx and idx not in kinds:
            kinds.append(idx)
        cause_kind[HL.CAUSE_CLASSES.index(cause)] = kinds.index(idx) if idx else None
    return kinds, cause_kind


def choose_category_interventions(batch: WindowBatch, rng: np.random.Generator, prob: float,
                                  decoys: bool = False) -> tuple[list[list[int]], torch.Tensor, list[list[int]]]:
    """Per row, the objects to remove (a list, empty = none), the row's new response (B,) and,
    with ``decoys``, the objects to cut a decoy of (kept in place; empty lists without).

    See the module note.  Needs ``batch.node_class`` and ``batch.cause``; rows whose cause is
    unknown or not in CAUSE_THING_CLASSES are left alone.  Draw order is fixed per row (one
    uniform, then the branch, then which other kind) so the choice is a function of the rng alone.
    """
    if batch.node_class is None or batch.cause is None:
        raise ValueError("augment: category needs the windows' node classes and cause labels "
                         "(a graphs artifact with node_class and a windows table with a cause column)")
    B = batch.batch_size
    response = batch.response.clone()
    removals: list[list[int]] = [[] for _ in range(B)]
    decoy_of: list[list[int]] = [[] for _ in range(B)]
    kinds, cause_kind = _kinds()
    node_object = batch.node_object.detach().cpu().numpy()
    node_valid = batch.node_valid.detach().cpu().numpy()
    node_class = batch.node_class.detach().cpu().numpy()
    for b in range(B):
        cause = int(batch.cause[b])
        if int(batch.response[b]) != LB.RESPONSE_STOP or cause not in cause_kind:
            continue
        if rng.random() >= prob:
            continue
        objects = np.unique(node_object[b][node_valid[b] & (node_object[b] >= 0)])
        classes = object_classes(node_object[b], node_valid[b], node_class[b], objects)
        of_kind = [objects[np.isin(classes, sorted(kind))] for kind in kinds]
        causal = cause_kind[cause]
        others = [i for i in range(len(kinds)) if i != causal and len(of_kind[i])]
        has_causal = causal is not None and len(of_kind[causal]) > 0
        if decoys and has_causal:
            if rng.random() < 0.5:
                removals[b], response[b] = [int(k) for k in of_kind[causal]], LB.RESPONSE_GO
                continue
            decoy_of[b] = [int(k) for k in of_kind[causal]]
            if others:
                removals[b] = [int(k) for k in of_kind[others[int(rng.integers(len(others)))]]]
        elif has_causal and (not others or rng.random() < 0.5):
            removals[b] = [int(k) for k in of_kind[causal]]
            response[b] = LB.RESPONSE_GO
        elif others:
            removals[b] = [int(k) for k in of_kind[others[int(rng.integers(len(others)))]]]
    return removals, response, decoy_of


def choose_counterfactual_interventions(batch: WindowBatch, rng: np.random.Generator, prob: float,
                                        decoys: bool = False
                                        ) -> tuple[list[list[int]], torch.Tensor, list[list[int]]]:
    """Per row, the object to remove (a list of at most one; empty = none), the row's new
    response (B,) and, with ``decoys``, the objects to cut a decoy of (kept in place; empty lists
    without), from the rows' counterfactual truth (module note).  Needs ``batch.object_causal``;
    Go rows and rows without known truth are left alone.  Draw order is fixed per row: one
    uniform, then without decoys the group where there are two and the object; with decoys, where
    a causal object exists, the causal object, the non-causal one where one exists, the branch."""
    if batch.object_causal is None or batch.object_id is None:
        raise ValueError("augment: counterfactual needs the windows' counterfactual truth (SynthHDD labels "
                         "with a counterfactual table, and graphs with object arrays)")
    response = batch.response.clone()
    removals: list[list[int]] = [[] for _ in range(batch.batch_size)]
    decoy_of: list[list[int]] = [[] for _ in range(batch.batch_size)]
    object_id = batch.object_id.detach().cpu().numpy()
    causal = batch.object_causal.detach().cpu().numpy()
    for b in range(batch.batch_size):
        if int(batch.response[b]) != LB.RESPONSE_STOP:
            continue
        known = (object_id[b] >= 0) & (causal[b] >= 0)
        causal_ids, other_ids = [np.unique(object_id[b][known & (causal[b] == c)]) for c in (1, 0)]
        groups = [g for g in (causal_ids, other_ids) if len(g)]
        if not groups or rng.random() >= prob:
            continue
        if decoys and len(causal_ids):
            k = int(causal_ids[int(rng.integers(len(causal_ids)))])
            j = [int(other_ids[int(rng.integers(len(other_ids)))])] if len(other_ids) else []
            if rng.random() < 0.5:
                removals[b], decoy_of[b], response[b] = [k], j, LB.RESPONSE_GO
            else:
                removals[b], decoy_of[b] = j, [k]   # the label stays Stop
            continue
        pick = groups[int(rng.integers(len(groups)))] if len(groups) > 1 else groups[0]
        k = int(pick[int(rng.integers(len(pick)))])
        removals[b] = [k]
        was_causal = bool((causal[b][object_id[b] == k] == 1).any())
        response[b] = LB.RESPONSE_GO if was_causal else LB.RESPONSE_STOP
    return removals, response, decoy_of


def decoy_holes(batch: WindowBatch, decoy_of: list[list[int]], rng: np.random.Generator
                ) -> tuple[torch.Tensor, int]:
    """(B, T, J, 4) float32 decoy boxes (model px, NaN = none; J = the most decoys of a row, 0
    without any) and the number cut: each a placebo of one object (module note), placed in
    ``decoy_of`` order where it overlaps no tracked box and no earlier decoy of its row."""
    B, T = batch.node_valid.shape[:2]
    width = max((len(d) for d in decoy_of), default=0)
    holes = np.full((B, T, width, 4), np.nan, np.float32)
    if not width:
        return torch.from_numpy(holes), 0
    h, w = batch.frames.shape[2:4]
    rows = RowBoxes(batch)
    made = 0
    for b, ids in enumerate(decoy_of):
        if not ids:
            continue
        others, ok = rows.tracked(b)
        for j, k in enumerate(ids):
            placebo = placebo_boxes(rows.own(b, k), others, ok, w, h, rng)
            if placebo is None or not placebo.clear:
                continue
            holes[b, :, j] = placebo.boxes
            others = np.concatenate([others, np.nan_to_num(placebo.boxes)[:, None]], axis=1)
            ok = np.concatenate([ok, np.isfinite(placebo.boxes).all(-1)[:, None]], axis=1)
            made += 1
    return torch.from_numpy(holes), made


def apply_category_interventions(batch: WindowBatch, removals: list[list[int]],
                                 response: torch.Tensor) -> WindowBatch:
    """Remove each row's objects (stages/driver_model/intervention.py) and set its response;
    the future labels of a row whose response changed become unknown (-1)."""
    width = max((len(r) for r in removals), default=0)
    if width:
        ids = torch.tensor([r + [-1] * (width - len(r)) for r in removals], dtype=torch.int64)
        batch = remove_tracklet(batch, ids)
    future = batch.future_response
    changed = response != batch.response
    if future is not None and bool(changed.any()):
        future = future.clone()
        future[changed] = -1
    return replace(batch, response=response, future_response=future)
