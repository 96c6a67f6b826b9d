"""Scoring latency per window vs number of tracklets: the one-at-a-time loop, batched 1+N,
and the incremental path, side by side in one run.

Prints one row per (config, tracklets, mode): median seconds per window over
`--reps` repetitions (after one warm-up), speed-up over the loop and over the batched
path (the first of `--chunks`, 8), and the peak resident memory above the pre-call level (sampled every 5 ms
from /proc/self/statm, so it includes the 1+N input copies and the activations; for the
incremental path also the clean pass's kept activations).

All paths produce the same numbers (tests/stages/test_score.py,
tests/driver_model/test_incremental.py, tests/driver_model/test_frame_features.py); this
only times them.  Windows are T=20 frames at 224x224; each tracklet is a 30 px box that
does not move (the I3D incremental path's best case: its dirty box is the object's box
over the window, see stages/driver_model/incremental.py), a node in `--present` frames:
every frame (the worst case for the interventions), or 5 (about the mean in the v2
benchmark's test2 windows, where the per-frame backbone's incremental path recomputes only
those frames).

    .venv/bin/python bench/bench_score.py                       # tiny + mobile + paper, CPU
    .venv/bin/python bench/bench_score.py --configs tiny --chunks 1 4 8 21 --threads 2
    .venv/bin/python bench/bench_score.py --device cuda --configs paper
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from schemas.graphs import EGO_TRACK_ID, EMPTY_TRACK_ID  # noqa: E402
from stages.driver_model.batch import WindowBatch  # noqa: E402
from stages.driver_model.config import ModelConfig  # noqa: E402
from stages.driver_model.frame_features import supports_frame_features  # noqa: E402
from stages.driver_model.model import build_model  # noqa: E402
from stages.scoring.droid import (score_window_batched, score_window_incremental,  # noqa: E402
                                  score_window_sequential, supports_incremental)

PAGE = os.sysconf("SC_PAGE_SIZE")


class PeakRSS:
    """Peak RSS (bytes) above the level at entry, sampled in a thread."""

    def __enter__(self):
        self.base = self.peak = self._rss()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    @staticmethod
    def _rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * PAGE

    def _run(self):
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self._rss())

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self._rss())
        self.delta = self.peak - self.base


def make_window(cfg: ModelConfig, n_tracks: int, size: int = 224, seed: int = 0,
                present: int | None = None) -> WindowBatch:
    """A window of random frames with `n_tracks` static 30 px tracklets, each a node in
    `present` consecutive frames (None: every frame), their spans staggered so that some end
    at the label frame."""
    g = torch.Generator().manual_seed(seed)
    t, n = cfg.frames, cfg.top_k + 1
    span = t if present is None else max(1, min(present, t))
    box = torch.zeros(1, t, n, 4)
    box[:, :, 0] = torch.tensor([0.0, 0.0, size, size])
    tid = torch.full((1, t, n), EMPTY_TRACK_ID, dtype=torch.int64)
    tid[:, :, 0] = EGO_TRACK_ID
    valid = torch.zeros(1, t, n, dtype=torch.bool)
    valid[:, :, 0] = True
    for j in range(min(n_tracks, cfg.top_k)):
        xy = (size - 40) * torch.rand(2, generator=g)
        end = t - (3 * j) % (t - span + 1)           # tracklets 0, ... end at the label frame
        frames = slice(end - span, end)
        box[0, frames, 1 + j] = torch.cat([xy, xy + 30])
        tid[0, frames, 1 + j] = 100 + j
        valid[0, frames, 1 + j] = True
    return WindowBatch(
        frames=torch.randint(0, 256, (1, t, size, size, 3), generator=g, dtype=torch.uint8),
        mask=torch.ones(1, t, size, size), node_box=box, node_valid=valid, node_track_id=tid,
        thing_adj=torch.ones(1, t, n, n), stuff_mask=(torch.rand(1, t, cfg.num_stuff, 28, 28, generator=g) < .3).float(),
        stuff_adj=torch.ones(1, t, cfg.num_stuff), intention=torch.tensor([-1]), response=torch.tensor([-1]))


def trace_bytes(model, cfg: ModelConfig, device: str) -> int:
    """Bytes of the activations the incremental path keeps from one window's clean pass."""
    from stages.driver_model.incremental import CleanTrace

    with torch.inference_mode():
        x, _, _ = model.backbone_inputs(make_window(cfg, 1).to(device))
        trace = CleanTrace(model.backbone, x)
    seen = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes()
            for t in list(trace.acts.values()) + list(trace.inputs.values())}
    return sum(seen.values())


def timed(fn, reps: int, device: str, model=None):
    """Median seconds of `fn` over `reps` calls and the peak memory.  `model`'s per-process
    frame cache (MobileNetV2) is emptied before each call, so every path scores the window
    cold instead of finding its frames from the previous repetition."""
    times, peak = [], 0
    for _ in range(reps):
        if hasattr(getattr(model, "backbone", None), "clear_cache"):
            model.backbone.clear_cache()
        with PeakRSS() as mem:
            if device == "cuda":
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
            t0 = time.perf_counter()
            fn()
            if device == "cuda":
                torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        peak = max(peak, torch.cuda.max_memory_allocated() if device == "cuda" else mem.delta)
    return statistics.median(times), peak


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["tiny", "mobile", "paper"])
    ap.add_argument("--tracklets", nargs="+", type=int, default=[1, 5, 10, 20])
    ap.add_argument("--chunks", nargs="+", type=int, default=[8, 1], help="batched rows per forward (the "
                    "'vs batch' column compares with the first)")
    ap.add_argument("--incremental-chunk", type=int, default=1, help="the incremental path's rows per "
                    "forward (1: what the score stage's intervention_path auto uses)")
    ap.add_argument("--present", nargs="+", type=int, default=[20, 5], help="frames each tracklet is a node "
                    "in (20: every frame, the worst case; 5: about the mean of the v2 benchmark's test2 windows)")
    ap.add_argument("--reps", type=int, default=3, help="repetitions for tiny")
    ap.add_argument("--paper-reps", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"device={args.device} threads={torch.get_num_threads()} torch={torch.__version__}")
    print(f"{'config':6} {'N':>3} {'pres':>4} {'mode':11} {'s/window':>9} {'s/interv':>9} {'vs loop':>8} "
          f"{'vs batch':>8} {'peak MiB':>9}")
    for name in args.configs:
        cfg = ModelConfig.named(name)
        torch.manual_seed(0)
        model = build_model(cfg).eval().to(args.device)
        reps = args.reps if name != "paper" else args.paper_reps
        incremental = supports_incremental(model)
        chunk = args.incremental_chunk
        # one warm-up per config and batch shape (allocator, cudnn autotune), not per measurement
        warm = make_window(cfg, max(args.tracklets))
        score_window_batched(model, warm, max(args.chunks), args.device)
        score_window_sequential(model, make_window(cfg, 1), args.device)
        if incremental:
            score_window_incremental(model, make_window(cfg, 1), chunk, args.device)
            if supports_frame_features(model):
                print(f"{name:6}     incremental: per-frame backbone, each distinct frame of a window once "
                      "(stages/driver_model/frame_features.py; a fresh cache per window here)", flush=True)
            else:
                print(f"{name:6}     incremental: the clean pass keeps "
                      f"{trace_bytes(model, cfg, args.device) / 2**20:.0f} MiB of activations per window", flush=True)
        for present in args.present:
            for n in args.tracklets:
                window = make_window(cfg, n, present=present)
                loop_s, loop_mem = timed(lambda: score_window_sequential(model, window, args.device), reps,
                                         args.device, model)
                rows = [("loop", loop_s, loop_mem)]
                for c in args.chunks:
                    s, mem = timed(lambda: score_window_batched(model, window, c, args.device), reps, args.device,
                                   model)
                    rows.append((f"batch{c}", s, mem))
                batch_s = rows[1][1]
                if incremental:
                    s, mem = timed(lambda: score_window_incremental(model, window, chunk, args.device), reps,
                                   args.device, model)
                    rows.append(("incremental", s, mem))
                for mode, s, mem in rows:
                    print(f"{name:6} {n:>3} {present:>4} {mode:11} {s:9.3f} {s / (n + 1):9.3f} {loop_s / s:8.2f} "
                          f"{batch_s / s:8.2f} {mem / 2**20:9.0f}", flush=True)


if __name__ == "__main__":
    main()
