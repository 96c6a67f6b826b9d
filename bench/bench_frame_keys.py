"""What the per-frame caches' content keys cost: `FrameFeatureCache._keys` and the frozen
MobileNetV2's clean-frame keys, against the blake2b keys they replaced, side by side in one run.

Prints process CPU time on one thread (not wall time, so a busy machine disturbs it less):
- hash throughput of blake2b (the old digest) and sha256 (the new) on 350 KB buffers (one
  cell's frame and mask at 224 px);
- `_keys` of a prediction chunk (8 consecutive windows of one clip, the score stage's
  `chunk_size`) and of an intervention batch (1 + 7 removal rows), new and old, median CPU ms;
- a prediction chunk end to end through the score stage's scorer (`intervention_scorer`,
  auto path: keys, backbone for the one new frame per window, graphs, TRN head), seconds per
  window with the new keys and with the old ones patched in, alternating `--rounds` times,
  and the ratio of the medians.

The keys are content digests, so both give the same reuse (tests/driver_model/
test_frame_features.py); only the time differs.  Random weights, `mobile` at 160 px, 224 px
frames, T = 20.

    .venv/bin/python bench/bench_frame_keys.py
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import statistics
import sys
import time
from dataclasses import replace

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.bench_score import make_window  # noqa: E402
from stages.driver_model.batch import WindowBatch  # noqa: E402
from stages.driver_model.config import ModelConfig  # noqa: E402
from stages.driver_model.frame_features import FRAME_INPUTS, FrameFeatureCache  # noqa: E402
from stages.driver_model.model import build_model  # noqa: E402
from stages.scoring.droid import _intervention_rows, intervention_scorer  # noqa: E402

SHA256_KEYS = FrameFeatureCache._keys   # the code under measurement, restored after the baseline is patched in
PER_FRAME = ("frames", "mask", "node_box", "node_valid", "node_track_id", "thing_adj", "stuff_mask", "stuff_adj")


def blake2b_keys(self, batch: WindowBatch, box_scale: float) -> list[list[bytes]]:
    """The keys before sha256 (the baseline): blake2b of every input, a cell equal to row 0's
    (compared in one vectorised pass) taking row 0's digest."""
    arrays = [getattr(batch, name).detach().cpu() for name in FRAME_INPUTS]
    tag = f"{batch.frames.shape[2:]}/{box_scale!r}/{self.model.intention_fc.weight.dtype}".encode()
    b, t = batch.frames.shape[:2]
    as_row0 = torch.ones(max(b - 1, 0), t, dtype=torch.bool)
    for a in arrays:
        equal = a[1:] == a[:1]
        as_row0 &= equal.reshape(max(b - 1, 0), t, math.prod(equal.shape[2:])).all(-1)
    keys: list[list[bytes]] = []
    for i in range(b):
        row = []
        for j in range(t):
            if i and as_row0[i - 1, j]:
                row.append(keys[0][j])
                continue
            h = hashlib.blake2b(tag, digest_size=16)
            for a in arrays:
                piece = a[i, j]
                h.update(str(piece.dtype).encode())
                h.update(piece.contiguous().numpy().tobytes())
            row.append(h.digest())
        keys.append(row)
    return keys


def consecutive_windows(cfg: ModelConfig, n: int) -> list[WindowBatch]:
    """n windows ending at consecutive frames of one clip (each shares T - 1 frames with the next)."""
    clip = make_window(replace(cfg, frames=cfg.frames + n), 7, size=224, seed=1, present=8)
    return [WindowBatch(**{k: (v[:, s:s + cfg.frames].clone() if k in PER_FRAME else v) for k, v in vars(clip).items()})
            for s in range(n)]


def median_ms(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return 1e3 * statistics.median(times)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--chunks", type=int, default=6, help="prediction chunks of 8 windows timed end to end")
    ap.add_argument("--rounds", type=int, default=3, help="alternating end-to-end runs of each")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_grad_enabled(False)

    buf = np.random.default_rng(0).integers(0, 256, 350_000, dtype=np.uint8)
    for name, make in (("blake2b", lambda: hashlib.blake2b(digest_size=16)), ("sha256", hashlib.sha256)):
        ms = median_ms(lambda: [make().update(buf) for _ in range(20)], args.reps) / 20
        print(f"hash {name:8s}: {buf.nbytes / ms / 1e3:7.0f} MB/s")

    cfg = ModelConfig.mobile(variant="droid")
    model = build_model(cfg).eval()
    cache = FrameFeatureCache(model)
    box_scale = cfg.input_size / 224
    chunk = WindowBatch.cat(consecutive_windows(cfg, 8))
    removals = _intervention_rows(make_window(cfg, 7, size=224, seed=2, present=8), False, 0)[0]
    for label, batch in (("prediction chunk (8 windows)", chunk), (f"intervention batch ({removals.batch_size} rows)", removals)):
        new = median_ms(lambda: cache._keys(batch, box_scale), args.reps)
        old = median_ms(lambda: blake2b_keys(cache, batch, box_scale), args.reps)
        print(f"_keys, {label:30s}: sha256 {new:6.1f} ms, blake2b (old) {old:6.1f} ms, old / new {old / new:4.2f}x")

    windows = consecutive_windows(cfg, 8 * args.chunks + 1)
    per_window: dict[str, list[float]] = {"sha256": [], "blake2b (old)": []}
    for _ in range(args.rounds):
        for label, keys in (("sha256", SHA256_KEYS), ("blake2b (old)", blake2b_keys)):
            FrameFeatureCache._keys = keys
            try:
                scorer = intervention_scorer(model, "auto", "cpu", 8)
                scorer.predict(model, windows[:1], "cpu")          # the clip's first window: every frame new
                t0 = time.process_time()
                for s in range(1, len(windows), 8):
                    scorer.predict(model, windows[s:s + 8], "cpu")
                per_window[label].append((time.process_time() - t0) / (len(windows) - 1))
            finally:
                FrameFeatureCache._keys = SHA256_KEYS
    for label, values in per_window.items():
        print(f"predictions through the scorer, keys {label:14s}: "
              f"{1e3 * statistics.median(values):6.1f} CPU ms per window (median of {len(values)})")
    ratio = statistics.median(per_window["blake2b (old)"]) / statistics.median(per_window["sha256"])
    print(f"predictions, old / new: {ratio:4.2f}x")

if __name__ == "__main__":
    main()
