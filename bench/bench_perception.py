"""Throughput of the `segmentation`, `depth`, `unproject` and `graphs` stages (frames/s).

    .venv/bin/python bench/bench_perception.py [--sessions 2] [--duration 20] [--size 640x360]
                                               [--no-hf] [--no-dask]

1. Generates a small SynthHDD set (cached under bench/out/), runs the pipeline
   through `graphs` with the `sim` backends (scheduler sync, one process) and
   reports, per stage, sampled frames / stage seconds from the manifests.
2. Reruns depth with `ground-plane` and with relative `sim` depth (only depth
   and its downstream stages are stale).
3. For reference, segmentation and depth with tiny random `hf` models
   (SegFormer, DPT) built into a temporary directory: their cost is the
   `transformers` plumbing, not a real model's FLOPs.
4. Dask scaling: the whole plan up to `graphs` on a fresh store with a
   LocalCluster of 1 and of 2 workers; prints the wall times and the speed-up.

Prints numbers only; nothing here asserts on time.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STAGES = ("frames", "tracks", "segmentation", "depth", "unproject", "graphs")


def catalog(root: Path, store: str, args, depth=None, segmentation=None) -> dict:
    w, h = args.size
    return {
        "store": str(root / store),
        "workdir": str(root / "work"),
        "sources": {"demo": {"kind": "synth", "sessions": args.sessions, "seed": 0, "size": [w, h],
                             "fps": 10, "duration": args.duration}},
        "stages": {
            "frames": {"params": {"fps": 3, "perception_size": [w, h]}},
            "tracks": {"backend": "sim"},
            "segmentation": segmentation or {"backend": "sim"},
            "depth": depth or {"backend": "sim"},
            "unproject": {},
            "graphs": {},
        },
    }


def stage_rates(project, report, stages=STAGES) -> dict[str, tuple[int, float]]:
    """stage -> (frames, seconds) summed over the clips executed in this run."""
    out: dict[str, list] = {}
    executed = {(r["stage"], r["clip_id"]) for r in report.executed}
    for stage, clip_id in sorted(executed):
        if stage not in stages:
            continue
        reader = project.reader(stage, clip_id)
        seconds = float(reader.manifest.get("timings", {}).get("seconds", 0.0))
        frames = project.reader("frames", clip_id).table("index").num_rows
        acc = out.setdefault(stage, [0, 0.0])
        acc[0] += frames
        acc[1] += seconds
    return {s: (int(v[0]), float(v[1])) for s, v in out.items()}


def show(title: str, rates: dict) -> None:
    print(f"\n{title}")
    print(f"  {'stage':<14}{'frames':>8}{'seconds':>10}{'frames/s':>12}")
    for stage in STAGES:
        if stage in rates:
            n, s = rates[stage]
            print(f"  {stage:<14}{n:>8}{s:>10.2f}{(n / s if s else float('inf')):>12.1f}")


def tiny_models(path: Path) -> tuple[str, str]:
    import torch
    from transformers import (DPTConfig, DPTForDepthEstimation, DPTImageProcessor, SegformerConfig,
                              SegformerForSemanticSegmentation, SegformerImageProcessor)

    torch.manual_seed(0)
    names = ["road", "sidewalk", "sky", "car", "person", "Lane Marking - General"]
    seg_dir, depth_dir = path / "segformer", path / "dpt"
    SegformerForSemanticSegmentation(SegformerConfig(
        num_encoder_blocks=2, depths=[1, 1], sr_ratios=[2, 1], hidden_sizes=[8, 16], patch_sizes=[7, 3],
        strides=[4, 2], num_attention_heads=[1, 1], mlp_ratios=[2, 2], decoder_hidden_size=16,
        num_labels=len(names), id2label=dict(enumerate(names)),
        label2id={n: i for i, n in enumerate(names)})).save_pretrained(seg_dir)
    SegformerImageProcessor(size={"height": 128, "width": 128}).save_pretrained(seg_dir)
    DPTForDepthEstimation(DPTConfig(
        hidden_size=16, num_hidden_layers=4, num_attention_heads=2, intermediate_size=32, image_size=64,
        patch_size=8, backbone_out_indices=[0, 1, 2, 3], neck_hidden_sizes=[8, 8, 8, 8], fusion_hidden_size=8,
        reassemble_factors=[4, 2, 1, 0.5])).save_pretrained(depth_dir)
    DPTImageProcessor(size={"height": 64, "width": 64}).save_pretrained(depth_dir)
    return str(seg_dir), str(depth_dir)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--no-hf", action="store_true")
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "perception"))
    args = ap.parse_args()
    args.size = tuple(int(x) for x in args.size.lower().split("x"))
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from pipeline.api import Project

    for store in ("store_sync", "store_dask1", "store_dask2"):  # fresh stores: every stage runs
        shutil.rmtree(root / store, ignore_errors=True)
    t0 = time.time()
    project = Project.from_dict(catalog(root, "store_sync", args), base_dir=str(root))
    clips = project.clips()
    print(f"SynthHDD: {args.sessions} sessions x {args.duration:.0f} s at {args.size[0]}x{args.size[1]}, "
          f"{len(clips)} clips (listing/generation {time.time() - t0:.1f} s)")
    report = project.run(until="graphs", scheduler="sync")
    assert report.ok, report.failures
    show("sim backends, scheduler sync (1 process)", stage_rates(project, report))
    for clip in clips[:1]:
        print("  graphs summary:", project.reader("graphs", clip.clip_id).manifest.get("summary"))

    for label, depth in (("ground-plane depth", {"backend": "ground-plane"}),
                         ("sim relative depth", {"backend": "sim", "params": {"relative": True}})):
        p2 = Project.from_dict(catalog(root, "store_sync", args, depth=depth), base_dir=str(root))
        r2 = p2.run(until="graphs", scheduler="sync")
        assert r2.ok, r2.failures
        show(label, stage_rates(p2, r2, ("depth", "unproject", "graphs")))
        print("  graphs summary:", p2.reader("graphs", clips[0].clip_id).manifest.get("summary"))

    if not args.no_hf:
        import torch

        torch.set_num_threads(1)
        with tempfile.TemporaryDirectory() as tmp:
            seg_dir, depth_dir = tiny_models(Path(tmp))
            p3 = Project.from_dict(catalog(root, "store_sync", args,
                                           segmentation={"backend": "hf", "params": {"model_dir": seg_dir}},
                                           depth={"backend": "hf", "params": {"model_dir": depth_dir,
                                                                               "calibrate": False}}),
                                   base_dir=str(root))
            r3 = p3.run(until="unproject", scheduler="sync")
            assert r3.ok, r3.failures
            show("hf tiny random models (SegFormer / DPT), CPU, 1 thread", stage_rates(p3, r3, ("segmentation", "depth")))

    if not args.no_dask:
        walls = {}
        for workers in (1, 2):
            store = f"store_dask{workers}"
            p4 = Project.from_dict(catalog(root, store, args), base_dir=str(root))
            p4.clips()
            t = time.time()
            r4 = p4.run(until="graphs", scheduler="local", workers=workers)
            walls[workers] = time.time() - t
            assert r4.ok, r4.failures
            print(f"\nDask LocalCluster, {workers} worker(s): frames..graphs for {len(clips)} clips in "
                  f"{walls[workers]:.1f} s")
        print(f"speed-up 1 -> 2 workers: {walls[1] / walls[2]:.2f}x")


if __name__ == "__main__":
    main()
