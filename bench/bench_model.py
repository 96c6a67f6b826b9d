"""Driver-model benchmark (prints numbers; no asserts).

* `paper` config: forward time at batch 1 on CPU (eval, no grad), clean window and a
  window with holes (the masked partial-conv path), for temporal stride 1 and 2 before
  Mixed_3c (the docs/MODEL.md choice and its cost).
* `tiny` config: forward+backward time per step at batch 8 (train mode), throughput in
  windows/s, and the process's peak RSS (resource.getrusage maxrss).

Wall time and process CPU time are both printed: on a shared machine the wall time is
inflated by other processes, the CPU time much less so.

    .venv/bin/python bench/bench_model.py [--threads 2] [--reps 3] [--skip-paper]
"""
from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.graphs import EGO_TRACK_ID, EMPTY_TRACK_ID  # noqa: E402
from stages.driver_model import ModelConfig, WindowBatch, build_model, remove_tracklet  # noqa: E402


def synthetic_batch(b: int, t: int = 20, k: int = 20, s: int = 8, size: int = 224, seed: int = 0) -> WindowBatch:
    """Random frames, 8 tracklets per window drifting across the frame, random stuff."""
    g = torch.Generator().manual_seed(seed)
    n = k + 1
    box = torch.zeros(b, t, n, 4)
    box[:, :, 0] = torch.tensor([0.0, 0.0, size, size])
    valid = torch.zeros(b, t, n, dtype=torch.bool)
    valid[:, :, :9] = True
    tid = torch.full((b, t, n), EMPTY_TRACK_ID, dtype=torch.int64)
    tid[:, :, 0] = EGO_TRACK_ID
    tid[:, :, 1:9] = torch.arange(8)
    xy = torch.rand(b, 1, 8, 2, generator=g) * (size - 60) + torch.linspace(0, 20, t)[None, :, None, None]
    box[:, :, 1:9, :2] = xy.clamp(0, size - 50)
    box[:, :, 1:9, 2:] = box[:, :, 1:9, :2] + 40
    return WindowBatch(
        frames=torch.randint(0, 256, (b, t, size, size, 3), generator=g, dtype=torch.uint8),
        mask=torch.ones(b, t, size, size), node_box=box, node_valid=valid, node_track_id=tid,
        thing_adj=(torch.rand(b, t, n, n, generator=g) < 0.5).float(),
        stuff_mask=(torch.rand(b, t, s, 28, 28, generator=g) < 0.3).float(),
        stuff_adj=(torch.rand(b, t, s, generator=g) < 0.5).float(),
        intention=torch.randint(0, 12, (b,), generator=g), response=torch.randint(0, 2, (b,), generator=g))


def timed(fn, reps: int) -> tuple[float, float]:
    fn()                                                   # warm-up (allocator, mkldnn)
    wall, cpu = [], []
    for _ in range(reps):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--skip-paper", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {args.threads} threads, best of {args.reps}")

    if not args.skip_paper:
        for stride in (1, 2):
            cfg = ModelConfig.paper(temporal_stride_before_mixed3c=stride)
            model = build_model(cfg).eval()
            clean = synthetic_batch(1)
            holed = remove_tracklet(clean, torch.tensor([3]))
            for name, batch in (("clean", clean), ("holes", holed)):
                with torch.no_grad():
                    wall, cpu = timed(lambda: model(batch), args.reps)
                print(f"paper  stride {stride}  forward B=1 {name:5s}: {wall:6.2f} s wall  {cpu:6.2f} s cpu")
            del model

    cfg = ModelConfig.tiny()
    model = build_model(cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    clean = synthetic_batch(8, seed=1)
    holed = remove_tracklet(clean, torch.tensor([1, -1, 2, -1, 3, -1, 4, -1]))   # augmentation-like

    def step(batch: WindowBatch) -> None:
        opt.zero_grad(set_to_none=True)
        out = model(batch)
        loss = (torch.nn.functional.cross_entropy(out.response_logits, batch.response)
                + torch.nn.functional.cross_entropy(out.intention_logits, batch.intention))
        loss.backward()
        opt.step()

    def stage1(batch: WindowBatch) -> None:
        opt.zero_grad(set_to_none=True)
        torch.nn.functional.cross_entropy(model.forward_backbone_intention(batch), batch.intention).backward()
        opt.step()

    for name, fn in (("stage-1 clean", lambda: stage1(clean)), ("stage-2 clean", lambda: step(clean)),
                     ("stage-2 holes", lambda: step(holed))):
        wall, cpu = timed(fn, args.reps)
        print(f"tiny   fwd+bwd+adam B=8 {name}: {wall:6.2f} s wall  {cpu:6.2f} s cpu  "
              f"-> {8 / wall:5.2f} windows/s")
    n_params = sum(p.numel() for p in model.parameters())
    print(f"tiny   parameters {n_params / 1e6:.2f} M")
    print(f"peak RSS (maxrss) {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
