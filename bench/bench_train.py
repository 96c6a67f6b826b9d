"""Training throughput (windows/s) and peak memory of a model config (`tiny`, `mobile`) on CPU.

Runs the real `train` stage function on fabricated 224x224 frames/graphs
artifacts (content does not matter for speed) and prints, per training stage,
the median windows/s over the steps after warm-up, plus the process's peak
RSS.  Usage:

    .venv/bin/python bench/bench_train.py [--steps 20] [--batch 8] [--threads 2] [--workers 2] [--config mobile]

Fabricated clips of 60 frames: windows overlap as on real data, so `mobile`'s frame cache
hits as it would there.
"""
from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time

import numpy as np
import torch

from pipeline.stage import Clip, StageContext
from schemas import train as TR
from stages import train as train_stage
from stages.training.fixtures import DirArtifact, fabricate_clip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20, help="steps per training stage")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    root = tempfile.mkdtemp(prefix="bench_train_")
    clips, inputs = [], {"frames": {}, "graphs": {}, "labels": {}}
    for i, split in enumerate(["train"] * 3 + ["val"]):
        cid = f"20170606164{i}_000000"
        f, g, l = fabricate_clip(root, cid, n_frames=60, size=224, top_k=20, split=split, seed=i)
        clips.append(Clip(cid, cid[:12], "bench", split, "id"))
        inputs["frames"][cid], inputs["graphs"][cid], inputs["labels"][cid] = f, g, l
    params = train_stage.TrainParams(config=args.config, stage1_iters=args.steps, stage2_iters=args.steps,
                           batch_size=args.batch, num_workers=args.workers, checkpoint_every=10 ** 9,
                           max_val_windows=16)
    out = DirArtifact(f"{root}/store/train/_all/bench")   # DirArtifact: the last 3 parts are the key
    ctx = StageContext(stage="train", fingerprint="bench", params=params, backend=None, device=args.device,
                       inputs=inputs, out=out, scratch=f"{root}/scratch", clips=tuple(clips), show_progress=False)
    t0 = time.perf_counter()
    train_stage.run(ctx)
    wall = time.perf_counter() - t0
    log = out.table(TR.TRAIN_LOG_TABLE).to_pandas()
    res = {"config": args.config, "batch": args.batch, "threads": args.threads, "workers": args.workers,
           "steps_per_stage": args.steps, "wall_s": round(wall, 1)}
    for stage in (1, 2):
        rate = log[log[TR.COL_STAGE] == stage][TR.COL_WINDOWS_PER_S].to_numpy()[2:]  # skip warm-up
        res[f"stage{stage}_windows_per_s"] = round(float(np.median(rate)), 2)
    res["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    if args.device.startswith("cuda"):
        res["peak_cuda_mib"] = round(torch.cuda.max_memory_allocated() / 2 ** 20, 1)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
