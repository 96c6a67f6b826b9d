"""Throughput of the `tracks` stage core (detect + embed + Deep SORT), frames per second.

    .venv/bin/python bench/bench_tracks.py [--frames-sim 300] [--frames-tv 4] [--threads 2]

`sim`: the sim detector over SynthHDD ground truth when ``stages.synth`` can
generate a session, otherwise over a procedural truth of 12 moving objects
(said in the output), at 640x360, hist embedder.  `torchvision`: a randomly
initialised ``maskrcnn_resnet50_fpn`` (resnet50 FPN, weights saved to a temp
file and loaded through the real loader) on 640x360 frames on the CPU, at
torchvision's default resize (min_size 800) and at native size (min_size 360).
Random weights give few boxes above threshold, so tracking cost is not
represented there; the detector dominates anyway.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from stages.perception import detection as det  # noqa: E402
from stages.perception.deepsort.embedders import EmbedderParams, build_embedder  # noqa: E402
from stages.perception.deepsort.tracker import TrackerParams  # noqa: E402
from stages.tracks import track_clip  # noqa: E402

W, H = 640, 360


class MovingTruth:
    """12 objects drifting across the frame (SessionTruth ``boxes`` contract, source px = 640x360)."""

    def __init__(self, n=12, seed=0):
        rng = np.random.default_rng(seed)
        self.x0, self.vx = rng.uniform(0, W, n), rng.normal(0, 6, n)
        self.h = rng.uniform(20, 120, n)
        self.n = n

    def boxes(self, f):
        import pandas as pd

        cx = (self.x0 + self.vx * f) % W
        h = self.h
        return pd.DataFrame({"instance_id": np.arange(self.n), "class": "car", "x1": cx - h * 0.7,
                             "y1": 200 - h / 2, "x2": cx + h * 0.7, "y2": 200 + h / 2, "visible_fraction": 0.9,
                             "truncation": 0.0, "depth_m": 3000 / h, "x": 0.0, "y": 0.0, "z": 3000 / h})


def synth_truth(tmp):
    """SessionTruth of a generated 100 s SynthHDD session (30 fps, 640x360), or None if unavailable."""
    try:
        from stages.synth import SynthParams, generate  # type: ignore
        from stages.synth.truth import SessionTruth

        generate(tmp, SynthParams(sessions=1, size=(W, H), fps=30, duration=100, workers=1))
        gt_dirs = sorted(dp for dp, _, files in os.walk(tmp) if "camera.json" in files)
        return SessionTruth.load(gt_dirs[0])
    except Exception as exc:  # noqa: BLE001 - the bench falls back and says so
        print(f"  (SynthHDD unavailable: {type(exc).__name__}: {str(exc)[:80]}; using procedural truth)")
        return None


def render(truth, frames, rng):
    """(F, H, W, 3) uint8: noise background with each truth box painted its own colour."""
    colours = rng.integers(0, 256, (10_000, 3))
    images = rng.integers(60, 120, (len(frames), H, W, 3), dtype=np.uint8)
    for img, f in zip(images, frames):
        if hasattr(truth, "image"):  # SynthHDD renders its own frames
            img[:] = truth.image(int(f), (W, H))
            continue
        gt = truth.boxes(int(f))
        sx, sy = W / truth_size(truth)[0], H / truth_size(truth)[1]
        for iid, x1, y1, x2, y2 in gt[["instance_id", "x1", "y1", "x2", "y2"]].itertuples(index=False):
            x1, x2 = (np.clip([x1 * sx, x2 * sx], 0, W)).astype(int)
            y1, y2 = (np.clip([y1 * sy, y2 * sy], 0, H)).astype(int)
            img[y1:y2, x1:x2] = colours[int(iid) % len(colours)]
    return images


def truth_size(truth):
    cam = getattr(truth, "camera", None)
    return (cam["width"], cam["height"]) if isinstance(cam, dict) else (W, H)


def bench(name, detector, images, source_frames, embedder="hist", **emb):
    e = build_embedder(EmbedderParams(kind=embedder, **emb))
    t0 = time.perf_counter()
    dets, tracks = track_clip(detector, e, images, source_frames, TrackerParams(), batch_size=4)
    dt = time.perf_counter() - t0
    n = len(source_frames)
    print(f"{name:48s} {n:5d} frames {dt:8.2f} s {n / dt:9.2f} frames/s  "
          f"({dets.num_rows} detections, {len(set(tracks.column('track_id').to_pylist()))} tracks)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames-sim", type=int, default=300)
    ap.add_argument("--frames-tv", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} cpus")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        truth = synth_truth(tmp)
        kind = "synth" if truth is not None else "procedural"
        truth = truth or MovingTruth()
        frames = np.arange(args.frames_sim) * 10  # source frames at 3 fps of a 30 fps video
        images = render(truth, frames, rng)
        sim = det.SimDetector(truth, "bench_000000", truth_size(truth), (W, H), det.SimDetectorParams())
        bench(f"sim ({kind} truth) + hist + Deep SORT", sim, images, frames)

        images = images[: args.frames_tv]
        path = os.path.join(tmp, "maskrcnn_r50.pt")
        t0 = time.perf_counter()
        torch.save(det.build_maskrcnn(det.TorchvisionDetectorParams()).state_dict(), path)
        print(f"  random maskrcnn_resnet50_fpn saved in {time.perf_counter() - t0:.1f} s "
              f"({os.path.getsize(path) / 2**20:.0f} MiB)")
        for min_size in (800, 360):
            p = det.TorchvisionDetectorParams(weights=path, min_size=min_size, batch_size=2)
            tv = det.TorchvisionDetector(p, "cpu", score_threshold=0.05)
            bench(f"torchvision r50 min_size={min_size} + hist (cpu)", tv, images, np.arange(len(images)))


if __name__ == "__main__":
    main()
