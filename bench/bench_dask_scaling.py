"""Dask scaling of the per-clip stages: `run --until graphs` with 1 and then 2 local workers.

Same SynthHDD release for both (generated once into a shared work dir), a fresh
store for each run, `sim` backends.  Prints wall seconds and the speed-up.
Goal (issue 5): >= 1.7x on 2 cores.

    .venv/bin/python bench/bench_dask_scaling.py [--sessions 6] [--duration 20]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pipeline.api import Project  # noqa: E402


def catalog(root: str, store: str, sessions: int, duration: float) -> dict:
    return {"store": os.path.join(root, store), "workdir": os.path.join(root, "work"),
            "sources": {"demo": {"kind": "synth", "sessions": sessions, "seed": 0, "size": [320, 180],
                                 "fps": 10, "duration": duration}},
            "stages": {"frames": {"params": {"perception_size": [320, 180]}}}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--duration", type=float, default=20.0)
    args = ap.parse_args()
    root = tempfile.mkdtemp(prefix="bench-dask-")
    try:
        Project.from_dict(catalog(root, "warm", args.sessions, args.duration), base_dir=root).clips()  # generate once
        times = {}
        for workers in (1, 2):
            project = Project.from_dict(catalog(root, f"store{workers}", args.sessions, args.duration), base_dir=root)
            t = time.perf_counter()
            report = project.run(until="graphs", scheduler="local", workers=workers)
            times[workers] = time.perf_counter() - t
            assert report.ok, report.failures
            print(f"{workers} worker(s): {len(report.executed)} tasks in {times[workers]:.1f} s", flush=True)
        print(f"speed-up 1 -> 2 workers: {times[1] / times[2]:.2f}x (goal >= 1.7x)")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
