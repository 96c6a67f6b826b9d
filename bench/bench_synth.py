"""SynthHDD benchmark: render frames/s at 640x360 on one core, and demo-set generation time.

    .venv/bin/python bench/bench_synth.py            # render speed + demo generation
    .venv/bin/python bench/bench_synth.py --render   # render speed only

Threads are pinned to one (OMP / OpenCV / x264) for the per-core number; the demo
generation uses the generator's default worker processes (2 on this machine).
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)


def bench_render(n: int = 200) -> dict:
    from stages.synth import SynthParams, session_infos
    from stages.synth import scenarios as SCN
    from stages.synth import world as W
    from stages.synth.camera import intrinsics
    from stages.synth.render import Photometric
    from stages.synth.scene import Camera, Scene
    from stages.synth.session import appearance_table, frame_tables

    p = SynthParams(sessions=1, size=(640, 360), fps=10.0, duration=40.0)
    info = session_infos(p)[0]
    plan = SCN.build_session(seed=info.seed, session_index=0, duration=41.0, world_seed=info.seed % 100000)
    ego, agents = frame_tables(plan, p.fps, 400, np.random.default_rng(0), math.radians(p.pitch_deg), 1.0)
    cam = Camera(intrinsics(640, 360, 80.0), 640, 360, 1.45, math.radians(1.5), 10.0, 80.0, 1.0)
    W.ground_tile(0)
    scene = Scene(cam, plan.world, 0, plan.lighting, ego, agents, appearance_table(plan))
    photo = Photometric((640, 360), 0)
    frames = np.linspace(0, 399, n).astype(int)
    scene.render(0)
    t0, c0 = time.perf_counter(), time.process_time()
    for f in frames:
        photo.apply(scene.render(int(f))["image"], 1.0)
    colour = n / (time.perf_counter() - t0)
    colour_cpu = n / (time.process_time() - c0)  # CPU time: what one free core would take
    t0 = time.perf_counter()
    for f in frames[::4]:
        scene.render(int(f), truth=True, colour=False)
    truth = len(frames[::4]) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for f in frames[::4]:
        scene.boxes(int(f))
    boxes = len(frames[::4]) / (time.perf_counter() - t0)
    return {"render_colour_fps": round(colour, 1), "render_colour_fps_cpu_time": round(colour_cpu, 1),
            "render_truth_fps": round(truth, 1),
            "boxes_per_s": round(boxes, 1)}


def bench_demo() -> dict:
    from stages.synth import SynthParams, generate
    from stages.synth.stats import format_table, table1

    tmp = tempfile.mkdtemp(prefix="synth_demo_")
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        s = generate(os.path.join(tmp, "demo"), SynthParams(sessions=24, seed=0, size=(640, 360), fps=10.0,
                                                            duration=40.0))
        secs = time.perf_counter() - t0
        print(format_table(table1(os.path.join(tmp, "demo"))))
        return {"demo_seconds": round(secs, 1), "frames": s["frames"], "risk_boxes": s["risk_boxes"]}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--render", action="store_true", help="render speed only")
    args = ap.parse_args()
    print("load average:", os.getloadavg())
    print(bench_render())
    if not args.render:
        print(bench_demo())
