"""Benchmark: `frames` decode + sample + resize vs a bare OpenCV read loop; peak memory.

Usage: .venv/bin/python bench/bench_frames.py [--minutes 10] [--fps 10] [--size 1280x720]
                                               [--speed-minutes 2] [--speed-fps 30] [--repeat 3]

Generates synthetic H.264 videos with PyAV/libx264 (cheap moving content):
a throughput video at HDD's 30 fps (2 min by default; at 3 fps sampling one
source frame in ten is converted, as on HDD) and a memory video of 10 min at
1280x720 (10 fps by default only to keep generation short).  Throughput, in
one run over the same file:

  opencv   cv2.VideoCapture.read() of every frame (decode + BGR conversion)
  pyav     a bare PyAV decode loop (no conversion), for reference
  frames   the real stage (stages.frames.run) on one clip spanning the whole
           video: decode every frame, convert+resize the 3 fps samples to
           640x360 and 224x224, write Zarr chunks and the index

and prints source frames/s and the frames/opencv ratio (goal >= 0.7).  Peak
memory: the stage runs again in a fresh subprocess and reports its peak RSS (VmHWM),
next to the maxrss of a subprocess that only imports the same modules.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from fractions import Fraction

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def make_video(path: str, seconds: float, fps: int, width: int, height: int) -> None:
    import av

    n = int(seconds * fps)
    yy, xx = np.mgrid[0:height, 0:width]
    base = ((xx + yy) % 256).astype(np.uint8)
    with av.open(path, "w") as out:
        s = out.add_stream("libx264", rate=Fraction(fps))
        s.width, s.height, s.pix_fmt = width, height, "yuv420p"
        s.options = {"preset": "ultrafast", "g": str(2 * fps)}
        for i in range(n):
            img = np.empty((height, width, 3), np.uint8)
            shifted = np.roll(base, 4 * i, axis=1)
            img[..., 0], img[..., 1], img[..., 2] = shifted, base, (i % 256)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def bare_opencv(path: str) -> tuple[int, float]:
    import cv2

    cap = cv2.VideoCapture(path)
    t = time.perf_counter()
    n = 0
    while True:
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    cap.release()
    return n, time.perf_counter() - t


def bare_pyav(path: str) -> tuple[int, float]:
    import av

    t = time.perf_counter()
    n = 0
    with av.open(path) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for _ in c.decode(s):
            n += 1
    return n, time.perf_counter() - t


def list_clip(path: str, work: str):
    from pipeline.fingerprint import FileIdentity
    from pipeline.source import SourceEnv
    from stages.sources.videos import VideosParams, VideosSource

    env = SourceEnv(name="bench", workdir=os.path.join(work, "wd"), file_identity=FileIdentity(), cache={},
                    catalog_dir=work)
    folder = os.path.dirname(path)
    clips = VideosSource(VideosParams(path=folder, clip_seconds=3600.0), env).clips()
    assert len(clips) == 1
    return clips[0]


def frames_stage(path: str, work: str) -> tuple[int, float, dict]:
    import stages.frames as frames_module
    from pipeline.executor import run_stage_once

    clip = list_clip(path, work)
    out = tempfile.mkdtemp(dir=work)
    t = time.perf_counter()
    summary, _ = run_stage_once(frames_module.STAGE, clip, frames_module.FramesParams(), out)
    dt = time.perf_counter() - t
    return int(clip.meta.n_frames), dt, summary


def child(mode: str, path: str, work: str) -> None:
    import pipeline.executor  # noqa: F401  same imports in both modes
    import stages.frames  # noqa: F401
    if mode == "run":
        frames_stage(path, work)
    # VmHWM (peak RSS of this process image); ru_maxrss would include the parent's
    # high-water mark, which Linux carries across fork + exec
    with open("/proc/self/status") as fh:
        hwm = next(int(line.split()[1]) for line in fh if line.startswith("VmHWM:"))
    print(json.dumps({"maxrss_mb": hwm / 1024}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--fps", type=int, default=10)
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--speed-minutes", type=float, default=2.0)
    ap.add_argument("--speed-fps", type=int, default=30)
    ap.add_argument("--alt-codec", action="store_true",
                    help="also time the stage with a uint8-friendly Zarr codec (what-if for the store)")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(*args.child)
    w, h = (int(x) for x in args.size.split("x"))
    work = tempfile.mkdtemp(prefix="bench_frames_")
    paths = {}
    for kind, minutes, fps in (("speed", args.speed_minutes, args.speed_fps), ("memory", args.minutes, args.fps)):
        vdir = os.path.join(work, kind)
        os.makedirs(vdir)
        paths[kind] = path = os.path.join(vdir, "drive.mp4")
        t = time.perf_counter()
        make_video(path, minutes * 60, fps, w, h)
        print(f"{kind} video: {minutes:g} min, {w}x{h}, {fps} fps, H.264 ultrafast, "
              f"{os.path.getsize(path) / 1e6:.1f} MB (generated in {time.perf_counter() - t:.0f} s)")
    print(f"cpu cores visible: {os.cpu_count()}")
    path = paths["speed"]
    warm = os.path.join(work, "warm")
    os.makedirs(warm)
    make_video(os.path.join(warm, "w.mp4"), 8, 30, w, h)
    frames_stage(os.path.join(warm, "w.mp4"), work)  # imports, codec and Zarr setup out of the timings
    bare_opencv(path)  # warm the page cache
    import pipeline.store as store

    store_codec = store.zarr_compressor

    def frames_alt_codec(p, wk):
        """The same stage with a uint8-friendly codec (zstd level 1, no bit shuffle)."""
        from zarr.codecs import BloscCodec

        store.zarr_compressor = lambda: BloscCodec(cname="zstd", clevel=1, shuffle="noshuffle")
        try:
            return frames_stage(p, wk)
        finally:
            store.zarr_compressor = store_codec

    loops = [("opencv", bare_opencv), ("pyav", bare_pyav), ("frames", frames_stage)]
    if args.alt_codec:
        loops.append(("frames*", frames_alt_codec))
    best = {}
    for _ in range(args.repeat):  # interleaved, best of N: the machine may be shared
        for name, fn in loops:
            res = fn(path, work) if name.startswith("frames") else fn(path)
            if name not in best or res[1] < best[name][1]:
                best[name] = res
    print(f"best of {args.repeat}; load average {os.getloadavg()[0]:.1f}")
    print(f"{'loop':<8} {'frames':>7} {'seconds':>8} {'src frames/s':>13}")
    for name, _ in loops:
        n, dt = best[name][0], best[name][1]
        print(f"{name:<8} {n:>7} {dt:>8.2f} {n / dt:>13.1f}")
    cv_speed = best["opencv"][0] / best["opencv"][1]
    summary = best["frames"][2]
    print(f"frames / bare opencv speed ratio: {best['frames'][0] / best['frames'][1] / cv_speed:.2f}x "
          f"(goal >= 0.7x); sampled frames written: {summary['frames']}")
    if args.alt_codec:
        print(f"frames* (Zarr Blosc zstd clevel 1 noshuffle instead of the store's zstd 3 bitshuffle): "
              f"{best['frames*'][0] / best['frames*'][1] / cv_speed:.2f}x")
    rss = {}
    for mode in ("imports", "run"):
        res = subprocess.run([sys.executable, __file__, "--child", mode, paths["memory"], work],
                             capture_output=True, text=True, check=True)
        rss[mode] = json.loads(res.stdout.strip().splitlines()[-1])["maxrss_mb"]
    n_mem = int(args.minutes * 60 * 3)
    held = n_mem * (640 * 360 + 224 * 224) * 3 / 1e6
    print(f"peak RSS (VmHWM) on the {args.minutes:g}-min video as one clip ({n_mem} sampled frames): "
          f"frames stage {rss['run']:.0f} MB; imports alone {rss['imports']:.0f} MB; holding the sampled "
          f"frames in RAM would need {held:.0f} MB more")


if __name__ == "__main__":
    main()
