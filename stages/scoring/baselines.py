"""Baselines that share the `risk_scores` table with DROID's causal inference.

- Correlation (paper §6.4 "Correlation vs. Causation"): the object sending the
  highest attention weight to ego in the Ego-Thing graph.  The model exposes
  ``ego_attention (T', N)`` = G(ego, j) of the last Ego-Thing GCN layer for the
  un-intervened window, at the graphs' rate; `tracklet_attention` averages it
  over the steps where a tracklet is a valid node.
- Correlation at the last frame (the paper's definition) and ``correlation_mean``
  (the window mean described above, kept as its own method).
- Proximity rules that need no model: ``nearest`` (smallest 3D distance to ego;
  on RiskBench a 10 m range rule beats BCP), ``largest_box`` (box area) and
  ``hole_volume`` (area x frames removed: what a "bigger hole means Go" model
  would rank by).
- Random (paper §6.3): uniform over the window's candidates.  The draw is
  seeded by sha256 of (clip id, window end frame) — never Python's ``hash()``,
  which is salted per process — so re-scoring a clip reproduces it.
"""
from __future__ import annotations

import hashlib

import numpy as np


def tracklet_attention(ego_attention: np.ndarray, node_track_id: np.ndarray, node_valid: np.ndarray,
                       track_ids: np.ndarray) -> np.ndarray:
    """Mean ego attention of each tracklet over the frames where it is a valid node.

    ego_attention (T, N) float, node_track_id (T, N) int64, node_valid (T, N) bool,
    track_ids (K,) -> (K,) float32 (0 for a tracklet never valid).
    """
    out = np.zeros(len(track_ids), dtype=np.float32)
    for i, tid in enumerate(track_ids):
        present = (node_track_id == tid) & node_valid
        if present.any():
            out[i] = float(ego_attention[present].mean())
    return out


def window_seed(clip_id: str, window_end_frame: int) -> int:
    """A stable 64-bit seed for one window."""
    digest = hashlib.sha256(f"{clip_id}/{int(window_end_frame)}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def random_scores(clip_id: str, window_end_frame: int, n: int) -> np.ndarray:
    """``(n,)`` uniform [0, 1) scores; the argmax over any subset (the candidates) is a
    uniform pick from it."""
    return np.random.default_rng(window_seed(clip_id, window_end_frame)).random(n).astype(np.float32)


def box_area(boxes: np.ndarray) -> np.ndarray:
    """(n, 4) xyxy -> (n,) float32 area (0 for degenerate boxes)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    return (np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)).astype(np.float32)


def tie_keys(track_ids: np.ndarray, seed: int) -> np.ndarray:
    """(n,) uniform keys, one per track id, a function of the seed and the set of ids only (not
    their order); a stream apart from `random_scores`' for the same window seed."""
    ids = np.asarray(track_ids)
    keys = np.empty(len(ids), np.float64)
    keys[np.argsort(ids, kind="stable")] = np.random.default_rng([seed, 1]).random(len(ids))
    return keys


def ranks(scores: np.ndarray, track_ids: np.ndarray, candidate: np.ndarray | None = None, *,
          tie_seed: int) -> np.ndarray:
    """1-based rank by descending score -> ``(n,)`` int32.

    With ``candidate`` (n,) bool, every candidate ranks before every other tracklet, so
    rank 1 is a candidate whenever the window has one.  NaN scores rank last.  Ties are
    broken by a draw seeded with ``tie_seed`` (the window's seed when scoring); it is required
    so that no caller falls back to an id order.  Why a draw: a score with many exact ties (the ego attention is 0
    for every node without a spatial edge to the ego) would otherwise pick the lowest id,
    and ids are not neutral: trackers number objects in order of appearance, and on the
    v2 benchmark the lowest-id candidate is the cause in 56 % of multi-candidate Test2
    frames against 37 % by chance.
    """
    s = np.nan_to_num(np.asarray(scores, dtype=np.float64), nan=-np.inf)
    cand = np.ones(len(s), bool) if candidate is None else np.asarray(candidate, bool)
    order = np.lexsort((tie_keys(track_ids, tie_seed), -s, ~cand))
    rank = np.empty(len(order), dtype=np.int32)
    rank[order] = np.arange(1, len(order) + 1, dtype=np.int32)
    return rank
