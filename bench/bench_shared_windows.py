"""Overlapping windows: what the no-intervention pass over every window of a clip can share.

Consecutive windows share 19 of their 20 frames.

1. Measured, `mobile` (the per-frame MobileNetV2), on a clip whose objects come and go:
   the no-intervention pass over every window, against independent windows (every window
   computes its 20 frames): with the backbone's clean-frame cache (the batched path: each
   distinct frame's backbone once, the graphs and heads per window), and with the
   per-frame features of the incremental path (stages/driver_model/frame_features.py: each
   distinct frame's backbone and graphs once, only the temporal head per window).  Then
   the interventions of `windows: all` on consecutive windows, placebos included: the
   batched path one row per forward against the incremental path with one cache for the
   clip (a removal changes a frame the same way in every window that holds it).
2. Analysed, the I3D configs (`tiny`, `paper`): which backbone layers of a window equal the
   same layer computed once over the whole clip.  A layer's step j of a window is shareable
   when its temporal receptive field lies inside the window (SAME padding at the window's
   edges makes the edge steps differ from the clip's) and, with a temporal stride, windows
   whose starts differ by a multiple of the layer's frame jump J fall on the same grid, so
   sharing needs J clip-level grids.  Prints per layer the frames per step (J), the
   receptive field in frames, the shareable steps of a 20-frame window, and the share of
   the backbone's multiply-adds in shareable steps (the most a shared-activation pass could
   save, before the J-fold grid cost).

    .venv/bin/python bench/bench_shared_windows.py --frames 80 --threads 2
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from stages.driver_model.batch import WindowBatch  # noqa: E402
from stages.driver_model.config import ModelConfig  # noqa: E402
from stages.driver_model.frame_features import FrameFeatureCache  # noqa: E402
from stages.driver_model.i3d import Unit3D  # noqa: E402
from stages.driver_model.i3d import I3D_LAYOUT  # noqa: E402
from bench_score import make_window  # noqa: E402
from stages.driver_model.model import build_model  # noqa: E402
from stages.driver_model.partial_conv import same_pads  # noqa: E402
from stages.scoring.droid import present_tracklets, score_window_batched, score_window_incremental  # noqa: E402


def clip_windows(cfg: ModelConfig, n_frames: int, size: int = 224, n_tracks: int = 12, seed: int = 0):
    """Every window of a clip of random frames, as B=1 WindowBatches.  The clip's tracklets are
    static 30 px boxes, each a node over a random span of 3 to 20 frames (a real test2 window
    holds an object in about 5 of its 20 frames), so windows slide over objects that come and go."""
    rng = np.random.default_rng(seed)
    clip = make_window(ModelConfig.named("mobile", frames=n_frames), 0, size, seed)   # ego only
    box, tid, valid = clip.node_box.clone(), clip.node_track_id.clone(), clip.node_valid.clone()
    n_slots = cfg.top_k
    for j in range(n_tracks):
        span = int(rng.integers(3, 21))
        start = int(rng.integers(0, n_frames - span + 1))
        free = [s for s in range(1, n_slots + 1) if not valid[0, start:start + span, s].any()]
        if not free:
            continue
        xy = rng.uniform(0, size - 40, 2).astype(np.float32)
        box[0, start:start + span, free[0]] = torch.from_numpy(np.r_[xy, xy + 30])
        tid[0, start:start + span, free[0]] = 100 + j
        valid[0, start:start + span, free[0]] = True
    clip = replace(clip, node_box=box, node_track_id=tid, node_valid=valid)
    return clip.sliding_windows(cfg.frames)


@torch.inference_mode()
def no_intervention_pass(model, windows, chunk: int) -> float:
    t0 = time.perf_counter()
    for start in range(0, len(windows), chunk):
        model(WindowBatch.cat(windows[start:start + chunk]))
    return time.perf_counter() - t0


def cached_pass(cache, windows, chunk: int) -> float:
    t0 = time.perf_counter()
    for start in range(0, len(windows), chunk):
        cache.outputs(WindowBatch.cat(windows[start:start + chunk]))
    return time.perf_counter() - t0


def measure_mobile(n_frames: int, chunk: int, score_windows: int) -> None:
    cfg = ModelConfig.named("mobile")
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    windows = clip_windows(cfg, n_frames)
    backbone = model.backbone
    no_intervention_pass(model, windows[:chunk], chunk)           # warm-up
    default_bytes = backbone.cache_bytes
    backbone.clear_cache()
    backbone.cache_bytes = 0                                      # nothing fits: independent windows
    independent = no_intervention_pass(model, windows, 1)
    backbone.cache_bytes = default_bytes
    n = len(windows)
    print(f"mobile: {n} windows of {cfg.frames} frames over a {n_frames}-frame clip")
    print(f"  no-intervention pass, independent windows, 1 per forward  {independent / n:7.3f} s/window")
    for rows in (1, chunk):
        backbone.clear_cache()
        backbone.cache_hits = backbone.cache_misses = 0
        secs = no_intervention_pass(model, windows, rows)
        print(f"  backbone frame cache (batched path), {rows} per forward       {secs / n:7.3f} s/window  "
              f"{independent / secs:6.2f}x  ({backbone.cache_misses} frames computed, {backbone.cache_hits} reused)")
    for rows in (1, chunk):
        cache = FrameFeatureCache(model)
        secs = cached_pass(cache, windows, rows)
        print(f"  per-frame features (incremental path), {rows} per forward     {secs / n:7.3f} s/window  "
              f"{independent / secs:6.2f}x  ({cache.frames_computed} frames computed, {cache.frames_reused} reused)")
    # interventions on consecutive windows (`windows: all`), placebos included
    scored = windows[:score_windows]
    backbone.clear_cache()
    t0 = time.perf_counter()
    for window in scored:
        score_window_batched(model, window, 1)
    batched = time.perf_counter() - t0
    cache = FrameFeatureCache(model)
    t0 = time.perf_counter()
    for window in scored:
        score_window_incremental(model, window, chunk, frame_cache=cache)
    shared = time.perf_counter() - t0
    rows = sum(1 + len(present_tracklets(w)) for w in scored)
    print(f"  interventions on {len(scored)} consecutive windows ({rows / len(scored):.1f} rows per window: the "
          f"clean pass and one removal per object; each candidate's placebo runs on top, not counted):")
    print(f"    batched, 1 row per forward, backbone frame cache   {batched / len(scored):7.3f} s/window")
    print(f"    incremental, per-frame features over the clip      {shared / len(scored):7.3f} s/window  "
          f"{batched / shared:6.2f}x  ({cache.frames_computed} frames computed, {cache.frames_reused} reused)")


def analyse_i3d(name: str, frames: int) -> None:
    cfg = ModelConfig.named(name, frames=frames)
    torch.manual_seed(0)
    backbone = build_model(cfg).eval().backbone
    size = cfg.input_size
    x = torch.zeros(1, 3, frames, size, size)
    # (first frame, end frame, shareable) of every step of the current layer, window coordinates
    steps = [(f, f + 1, True) for f in range(frames)]
    jump = 1
    total = shared = 0.0
    print(f"{name}: {frames}-frame window at {size} px")
    print(f"  {'layer':14} {'steps':>5} {'J':>3} {'field':>5} {'shareable steps':>16} {'GMACs':>7}")

    def advance(kernel_t: int, stride_t: int, n_in: int):
        pads = same_pads((n_in, 1, 1), (kernel_t, 1, 1), (stride_t, 1, 1))
        lo = pads[4]
        n_out = (n_in + pads[4] + pads[5] - kernel_t) // stride_t + 1
        out = []
        for j in range(n_out):
            idx = range(j * stride_t - lo, j * stride_t - lo + kernel_t)
            inside = [i for i in idx if 0 <= i < n_in]
            ok = len(inside) == kernel_t and all(steps[i][2] for i in inside)
            out.append((steps[inside[0]][0], steps[inside[-1]][1], ok))
        return out

    def macs(unit: Unit3D, out_shape) -> float:
        w = unit.conv3d.weight
        return float(np.prod(out_shape[2:])) * w.numel()

    h = x
    with torch.inference_mode():
        for op in I3D_LAYOUT:
            if op[0] == "tap":
                continue
            n_in = h.shape[2]
            if op[0] == "unit":
                unit = getattr(backbone, op[1])
                k_t, s_t = unit.conv3d.kernel_size[0], unit.conv3d.stride[0]
                h, _ = unit(h, None)
                layer_macs = macs(unit, h.shape)
            elif op[0] == "pool":
                k_t, s_t = op[1][0], op[2][0]
                from stages.driver_model.partial_conv import masked_max_pool3d
                h, _ = masked_max_pool3d(h, None, op[1], op[2])
                layer_macs = 0.0
            else:
                block = getattr(backbone, op[1])
                k_t, s_t = 3, 1                       # the block's widest branch: 3x3x3, stride 1
                out = block(h, None)[0]
                layer_macs = 0.0
                for unit in (block.b0, block.b1a, block.b2a, block.b3b):
                    layer_macs += unit.conv3d.weight.numel() * float(np.prod(h.shape[3:])) * h.shape[2]
                for unit in (block.b1b, block.b2b):
                    layer_macs += unit.conv3d.weight.numel() * float(np.prod(out.shape[3:])) * out.shape[2]
                h = out
            steps = advance(k_t, s_t, n_in)
            jump *= s_t
            ok = [s[2] for s in steps]
            field = max(e - b for b, e, _ in steps)
            total += layer_macs
            shared += layer_macs * sum(ok) / len(ok)
            idx = [j for j, v in enumerate(ok) if v]
            which = f"{sum(ok)} ({idx[0]}..{idx[-1]})" if idx else "0"
            print(f"  {op[1] if op[0] != 'pool' else 'pool ' + 'x'.join(map(str, op[1])):14} {len(steps):>5} "
                  f"{jump:>3} {field:>5} {which:>16} {layer_macs / 1e9:7.3f}")
    print(f"  multiply-adds in shareable steps: {shared / total:.1%} of {total / 1e9:.2f} GMACs "
          f"(a shared pass saves at most {total / max(total - shared, 1):.2f}x, before the J-fold grids)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=80, help="sampled frames in the clip (mobile measurement)")
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--score-windows", type=int, default=12, help="consecutive windows scored with interventions")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-measure", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"threads={torch.get_num_threads()} torch={torch.__version__}")
    if not args.skip_measure:
        measure_mobile(args.frames, args.chunk, args.score_windows)
    for name in ("tiny", "paper"):
        analyse_i3d(name, 20)


if __name__ == "__main__":
    main()
