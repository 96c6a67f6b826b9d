"""Jobs side by side on one machine: threads per job against throughput (why DROID_THREADS exists).

Runs P processes at once, each training torchvision's MobileNetV2 (the `mobile` config's
backbone alone, not the whole driver model: forward + backward + SGD step, batch 8 at 128 px)
for a fixed time with T torch threads, and prints each process's steps per second and their
sum.  On this project's 2-core machine, two processes with 2 threads each (what two jobs that
each size their threads by the machine's cores do) against two with 1 thread each (what
DROID_THREADS=1 gives them) is the comparison that matters; one process alone is the baseline.

    .venv/bin/python bench/bench_threads.py --seconds 40
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pipeline.stage import usable_cpus  # noqa: E402


def _worker(threads: int, seconds: float) -> None:
    import torch
    import torchvision

    torch.manual_seed(0)
    torch.set_num_threads(threads)
    model = torchvision.models.mobilenet_v2(num_classes=10)
    opt = torch.optim.SGD(model.parameters(), lr=0.01)
    x = torch.randn(8, 3, 128, 128)
    y = torch.randint(0, 10, (8,))
    started, steps = time.perf_counter(), 0
    while time.perf_counter() - started < seconds:
        opt.zero_grad()
        torch.nn.functional.cross_entropy(model(x), y).backward()
        opt.step()
        steps += 1
    print(f"{steps / (time.perf_counter() - started):.3f}")


def _side_by_side(threads: list[int], seconds: float) -> list[float]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", str(t), "--seconds", str(seconds)],
                              stdout=subprocess.PIPE, text=True, env=env) for t in threads]
    rates = []
    for proc in procs:
        out, _ = proc.communicate()
        if proc.returncode:
            raise SystemExit(f"a worker process failed (exit {proc.returncode})")
        rates.append(float(out.strip()))
    return rates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0, help="training time of each process")
    ap.add_argument("--worker", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args.worker, args.seconds)
        return
    print(f"usable CPUs {usable_cpus()}; MobileNetV2 train steps per second (batch 8, 128 px), {args.seconds:.0f} s each")
    cases = [("1 process, 2 threads (baseline)", [2]), ("1 process, 1 thread", [1]),
             ("2 processes, 2 threads each", [2, 2]), ("2 processes, 1 thread each", [1, 1]),
             ("2 processes, 2 + 1 threads", [2, 1])]
    baseline = None
    for label, threads in cases:
        rates = _side_by_side(threads, args.seconds)
        total = sum(rates)
        baseline = baseline or total
        each = ", ".join(f"{r:.2f}" for r in rates)
        print(f"{label:34s} per process [{each}]  sum {total:.2f}  ({total / baseline:.2f}x the baseline's sum)")


if __name__ == "__main__":
    main()
