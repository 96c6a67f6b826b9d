"""The analytic speed-up bound of exact incremental intervention scoring, per backbone config.

Removing object k changes the backbone's input only inside k's boxes.  An activation can
differ from the no-intervention pass only where its receptive field meets that region, so
an exact incremental pass must recompute, per conv layer, the output cells whose window
(kernel, stride, padding, in time and space) covers a dirty input cell; everything else
can be copied from the cached clean pass.  The bound is

    full backbone MACs / MACs of the dirty output cells, summed over every conv layer,

for the real Test2 windows of a catalog (each candidate removed as scoring removes it:
every box of the object in every frame, stages/driver_model/intervention.py).

How the dirty region is found: a partial convolution's new mask is 1 where *any* input
under its window is 1.  Feeding the backbone the dirty indicator as its mask (1 = dirty,
mask padding 0, i.e. `border: zeros`) therefore propagates exactly the dirty region through
every conv and masked pool, with the network's own strides, paddings and branch unions
(stages/driver_model/partial_conv.py, i3d.py, mobilenet.py).  Forward hooks read each
conv's output mask.  Geometry does not depend on channel widths, so `paper` runs the
propagation at width 1/8 and the MACs use the width-1.0 layer shapes (same module names).

For the I3D configs the multiply-adds that the incremental path (stages/driver_model/
incremental.py) actually runs on the same removals are printed too: it recomputes a box per
layer (the object's boxes over the whole window, dilated), not the exact dirty cells, and
finishes the backbone in full from the layer where the box covers the map.  Its ratio
against the bound is the share of the bound the path can reach before any overhead.

For `mobile` (per frame) a second ratio is printed: against the frames that contain a
hole, which is what the current batched path already computes (frames without one come
from the clean-frame cache).  The heads after the backbone (RoIAlign, graphs, LSTM / TRN)
run in full in both passes and are not counted.

    .venv/bin/python bench/bench_incremental_bound.py                    # demo catalog, 3 configs
    .venv/bin/python bench/bench_incremental_bound.py --catalog bench_catalog_v2.yaml --max-windows 40
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from pipeline.api import Project  # noqa: E402
from schemas import labels as LB  # noqa: E402
from stages.driver_model.config import ModelConfig  # noqa: E402
from stages.driver_model.intervention import remove_tracklet  # noqa: E402
from stages.driver_model.model import build_model  # noqa: E402
from stages.driver_model.partial_conv import PartialConv2d, PartialConv3d  # noqa: E402
from stages.driver_model.windows import load_window  # noqa: E402
from stages.evaluate import load_label_tables  # noqa: E402

CONVS = (PartialConv2d, PartialConv3d)


def conv_macs_per_cell(module) -> float:
    k = np.prod(module.weight.shape[2:])
    return float(k * module.weight.shape[1] * module.out_channels)   # weight: (O, I/groups, k...)


def dirty_windows(project: Project, set_name: str, max_windows: int):
    """(window id, dirty (1, T, 224, 224) float) for every candidate of the first test Test2 windows."""
    labels, frames, graphs = project.readers("labels"), project.readers("frames"), project.readers("graphs")
    windows, _ = load_label_tables(labels, labels.keys())
    rows = windows[(windows[LB.TEST2_SETS[set_name]]) & (windows[LB.COL_SPLIT] == LB.SPLIT_TEST1)]
    rows = rows.sort_values([LB.COL_CLIP_ID, LB.COL_WINDOW_END_IDX]).head(max_windows)
    for _, r in rows.iterrows():
        cid, end = r[LB.COL_CLIP_ID], int(r[LB.COL_WINDOW_END_IDX])
        window = load_window(frames[cid], graphs[cid], end)
        last = window.node_valid[0, -1] & (window.node_object[0, -1] >= 0)
        for k in torch.unique(window.node_object[0, -1][last]).tolist():
            removed = remove_tracklet(window, torch.tensor([k]))
            yield f"{cid}@{end}#{k}", 1.0 - removed.mask


class DirtyCounter:
    """Hooks every partial conv of a backbone; sums full and dirty MACs of the last forward."""

    def __init__(self, backbone, macs_per_cell: dict[str, float], keep_masks: bool = False) -> None:
        self.macs_per_cell = macs_per_cell
        self.full = self.dirty = 0.0
        self.per_layer: dict[str, list[float]] = {}
        self.masks: dict[str, torch.Tensor] | None = {} if keep_masks else None   # last forward's, per conv
        for name, module in backbone.named_modules():
            if isinstance(module, CONVS):
                module.register_forward_hook(self._hook(name))

    def _hook(self, name: str):
        def hook(module, inputs, output):
            _, new_mask = output
            cells = float(new_mask[:, 0].numel())   # mask (N, 1, ...): one entry per output cell
            dirty = float((new_mask > 0).sum())
            per = self.macs_per_cell[name]
            self.full += cells * per
            self.dirty += dirty * per
            acc = self.per_layer.setdefault(name, [0.0, 0.0])
            acc[0] += cells * per
            acc[1] += dirty * per
            if self.masks is not None:
                self.masks[name] = new_mask > 0
        return hook


def bound_for_config(name: str, samples) -> dict:
    real = build_model(ModelConfig.named(name, border="zeros"))
    geometry_overrides = {"border": "zeros"}
    if real.config.backbone == "i3d" and real.config.width >= 0.5:
        geometry_overrides["width"] = real.config.width / 8   # same strides and paddings, 64x fewer MACs
    model = build_model(ModelConfig.named(name, **geometry_overrides)).eval()
    macs = {n: conv_macs_per_cell(m) for n, m in real.backbone.named_modules() if isinstance(m, CONVS)}
    counter = DirtyCounter(model.backbone, macs)
    s = model.config.input_size
    full = dirty = holed_full = 0.0
    t0 = time.perf_counter()
    for _, dirty_mask in samples:
        m = dirty_mask
        if m.shape[-1] != s:   # a target pixel is a hole if any source pixel under it is
            m = (F.interpolate(m, size=(s, s), mode="area") > 0).to(torch.float32)
        x = torch.zeros(1, 3, m.shape[1], s, s)
        counter.full = counter.dirty = 0.0
        with torch.no_grad():
            if model.config.backbone == "mobilenet_v2":
                frames = x.permute(0, 2, 1, 3, 4).reshape(-1, 3, s, s)
                model.backbone.forward_frames(frames, m.reshape(-1, 1, s, s))
                holed = float((m.reshape(m.shape[1], -1).amax(dim=1) > 0).float().mean())
                holed_full += counter.full * holed
            else:
                model.backbone(x, m[:, None], allow_fast=False)
        full += counter.full
        dirty += counter.dirty
    return {"config": name, "samples": len(samples), "full_gmacs": full / max(len(samples), 1) / 1e9,
            "dirty_gmacs": dirty / max(len(samples), 1) / 1e9, "bound": full / max(dirty, 1.0),
            # per-frame backbones only: a 3D backbone has no frame it can skip
            "bound_vs_holed_frames": (holed_full / max(dirty, 1.0)) if holed_full else None,
            "per_layer": counter.per_layer, "wall_s": time.perf_counter() - t0}


def incremental_macs(name: str, samples) -> tuple[float, float]:
    """(full, incremental path) backbone MACs per removal, mean, for an I3D config."""
    from stages.driver_model.incremental import CleanTrace

    real = build_model(ModelConfig.named(name))
    overrides = {"width": real.config.width / 8} if real.config.width >= 0.5 else {}
    model = build_model(ModelConfig.named(name, **overrides)).eval()
    macs = {n: conv_macs_per_cell(m) for n, m in real.backbone.named_modules() if isinstance(m, CONVS)}
    names = {id(m): n for n, m in model.backbone.named_modules() if isinstance(m, CONVS)}
    counted = {"full": 0.0, "run": 0.0}

    def count_call(module, inputs, output):          # a whole layer (clean pass, batched rest)
        counted["run"] += float(output[0][:, 0].numel()) * macs[names[id(module)]]
        counted["full"] += float(output[0][0, 0].numel()) * macs[names[id(module)]]

    plain = PartialConv3d.forward_padded

    def count_padded(module, xp, mp):                # a layer's box
        out = plain(module, xp, mp)
        counted["run"] += float(out[0][:, 0].numel()) * macs[names[id(module)]]
        return out

    hooks = [m.register_forward_hook(count_call) for m in model.backbone.modules() if isinstance(m, PartialConv3d)]
    PartialConv3d.forward_padded = count_padded
    s = model.config.input_size
    full = run = 0.0
    try:
        with torch.no_grad():
            for _, dirty_mask in samples:
                m = dirty_mask
                if m.shape[-1] != s:
                    m = (F.interpolate(m, size=(s, s), mode="area") > 0).to(torch.float32)
                x = torch.zeros(1, 3, m.shape[1], s, s)
                trace = CleanTrace(model.backbone, x)
                full += counted["full"]
                counted["full"] = counted["run"] = 0.0
                trace.removals(x, 1.0 - m[:, None])
                run += counted["run"]
                counted["full"] = counted["run"] = 0.0
    finally:
        PartialConv3d.forward_padded = plain
        for h in hooks:
            h.remove()
    n = max(len(samples), 1)
    return full / n, run / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--catalog", default="data_catalog.yaml")
    ap.add_argument("--configs", nargs="+", default=["tiny", "mobile", "paper"])
    ap.add_argument("--set", default="test2", choices=sorted(LB.TEST2_SETS))
    ap.add_argument("--max-windows", type=int, default=20)
    ap.add_argument("--per-layer", action="store_true", help="also print each layer's dirty share")
    args = ap.parse_args()
    torch.manual_seed(0)
    project = Project.load(args.catalog)
    samples = list(dirty_windows(project, args.set, args.max_windows))
    area = np.array([float(d.mean()) for _, d in samples])
    print(f"{args.catalog}: {len(samples)} removals (candidates of {args.max_windows} or fewer test {args.set} "
          f"windows); removed share of the window's pixels: median {np.median(area):.4f}, max {area.max():.4f}")
    print(f"{'config':8s} {'full GMACs':>11s} {'dirty GMACs':>12s} {'bound':>7s} {'vs holed frames':>16s} "
          f"{'incremental GMACs':>18s} {'incremental':>11s} {'of bound':>8s}")
    for name in args.configs:
        r = bound_for_config(name, samples)
        vs_holed = "—" if r["bound_vs_holed_frames"] is None else f"{r['bound_vs_holed_frames']:.2f}x"
        inc = "—".rjust(18) + "—".rjust(12) + "—".rjust(9)
        if ModelConfig.named(name).backbone == "i3d":
            inc_full, inc_run = incremental_macs(name, samples)
            speedup = inc_full / max(inc_run, 1.0)
            inc = f"{inc_run / 1e9:18.3f} {speedup:10.2f}x {speedup / r['bound']:8.0%}"
        print(f"{r['config']:8s} {r['full_gmacs']:11.3f} {r['dirty_gmacs']:12.3f} {r['bound']:6.2f}x "
              f"{vs_holed:>16s} {inc}   (backbone MACs per removal, mean; {r['wall_s']:.0f} s)",
              flush=True)
        if args.per_layer:
            for layer, (f_macs, d_macs) in r["per_layer"].items():
                print(f"    {layer:40s} {f_macs / 1e9 / len(samples):8.4f} GMACs  dirty {d_macs / max(f_macs, 1):.3f}")


if __name__ == "__main__":
    main()
