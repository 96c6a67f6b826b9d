"""Does a removed object's hole survive to the layer the graphs read (Mixed_3c)?

For every candidate object (a valid node at the label frame) of the validation
sessions' Test2 windows (the dense set), the object is removed as scoring
removes it (`intervention.remove_tracklet`), the mask is resized to the
config's input size as the model does, and the partial-conv mask is carried
through the I3D backbone to Mixed_3c.  Printed per (input size, temporal
stride, border mode): the share of the object's cells at Mixed_3c (its box at
1/8 of the input size) that are still a hole, per Mixed_3c frame of the window
(first to last) and overall, the share of candidates with more than half of
their cells still a hole at the label frame, and the median candidate width in
Mixed_3c cells.

The mask path of a partial convolution depends only on kernel, stride,
padding and border, not on the weights or the channel count, so the backbone
here is a width-0.05 I3D with random weights: the masks equal those of the
full-width model of the same input size, stride and border.

`--backbone mobilenet_v2` measures the per-frame MobileNetV2 (stages/driver_model/mobilenet.py)
instead, after features blocks 0, 3, 6 (stride 8) and 13 (stride 16, what the `mobile` config's
graphs read), at 160 / 224 / 320 px.

    .venv/bin/python bench/bench_mask_survival.py [--catalog data_catalog.yaml] [--windows 40]
    .venv/bin/python bench/bench_mask_survival.py --backbone mobilenet_v2
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from pipeline.api import Project  # noqa: E402
from schemas import labels as LB  # noqa: E402
from stages.driver_model.i3d import I3DBackbone  # noqa: E402
from stages.driver_model.intervention import remove_tracklet  # noqa: E402
from stages.driver_model.mobilenet import MobileNetV2Backbone, block_strides  # noqa: E402
from stages.driver_model.partial_conv import BORDERS, masked_max_pool3d  # noqa: E402
from stages.driver_model.windows import load_window  # noqa: E402

# (label, input size px, temporal stride before Mixed_3c): tiny's 96 px and larger inputs, and paper's
CONFIGS = [("tiny 96 px, stride 2", 96, 2), ("160 px, stride 2", 160, 2), ("224 px, stride 2", 224, 2),
           ("paper 224 px, stride 1", 224, 1)]


def candidate_windows(project: Project, split: str, limit: int):
    """[(window B=1, [candidate object ids])] of `split`'s test2_dense windows, evenly subsampled."""
    refs = []
    for clip in project.clips():
        labels = project.reader("labels", clip.clip_id).table(LB.WINDOWS_TABLE).to_pandas()
        rows = labels[(labels[LB.COL_SPLIT] == split) & labels[LB.COL_TEST2_DENSE]]
        refs += [(clip.clip_id, int(e)) for e in rows[LB.COL_WINDOW_END_IDX]]
    if limit and len(refs) > limit:
        refs = [refs[i] for i in np.linspace(0, len(refs) - 1, limit).round().astype(int)]
    out = []
    for clip_id, end in refs:
        window = load_window(project.reader("frames", clip_id), project.reader("graphs", clip_id), end)
        last = window.node_object[0, -1][window.node_valid[0, -1]]
        out.append((window, sorted(int(k) for k in last.tolist() if k >= 0)))
    return out


def mask_at_input(window, size: int) -> torch.Tensor:
    """(1, 1, T, S, S) mask resized as DriverModel._inputs does (area, any hole pixel -> hole)."""
    b, t, h, w = window.mask.shape
    m = window.mask.reshape(b * t, 1, h, w).float()
    if size != h:
        m = (F.interpolate(m, size=(size, size), mode="area") >= 1.0 - 1e-4).float()
    return m.reshape(b, 1, t, size, size)


# the backbone's layers up to Mixed_3c with their spatial stride, in forward order (i3d.I3DBackbone.forward)
LAYERS = ("Conv3d_1a_7x7", "MaxPool3d_2a_3x3", "Conv3d_2c_3x3", "MaxPool3d_3a_3x3", "Mixed_3b", "Mixed_3c")
LAYER_STRIDE = {"Conv3d_1a_7x7": 2, "MaxPool3d_2a_3x3": 4, "Conv3d_2c_3x3": 4, "MaxPool3d_3a_3x3": 8,
                "Mixed_3b": 8, "Mixed_3c": 8}


def layer_masks(backbone: I3DBackbone, m: torch.Tensor) -> dict[str, torch.Tensor]:
    """The partial-conv mask (T', H', W') after each layer of LAYERS, for an input mask (1, 1, T, S, S)."""
    x = torch.zeros(1, 3, *m.shape[2:])
    out = {}
    with torch.no_grad():
        x, m = backbone.Conv3d_1a_7x7(x, m)
        out["Conv3d_1a_7x7"] = m
        x, m = masked_max_pool3d(x, m, (1, 3, 3), (1, 2, 2))
        out["MaxPool3d_2a_3x3"] = m
        x, m = backbone.Conv3d_2b_1x1(x, m)
        x, m = backbone.Conv3d_2c_3x3(x, m)
        out["Conv3d_2c_3x3"] = m
        x, m = masked_max_pool3d(x, m, (1, 3, 3), (1, 2, 2))
        out["MaxPool3d_3a_3x3"] = m
        x, m = backbone.Mixed_3b(x, m)
        out["Mixed_3b"] = m
        x, m = backbone.Mixed_3c(x, m)
        out["Mixed_3c"] = m
    return {k: v[0, 0] for k, v in out.items()}


def survival(window, object_id: int, backbone: I3DBackbone, size: int, stride: int):
    """{layer: (T',) share of the object's cells still a hole per frame of that layer (NaN: absent)},
    and its width in Mixed_3c cells at the last frame."""
    removed = remove_tracklet(window, torch.tensor([object_id]))
    masks = layer_masks(backbone, mask_at_input(removed, size))
    shares, width = {}, np.nan
    for layer, m3 in masks.items():
        shares[layer], w = _shares(window, object_id, m3, size, stride, LAYER_STRIDE[layer])
        if layer == "Mixed_3c":
            width = w
    return shares, width


MOBILENET_SIZES = (160, 224, 320)
MOBILENET_BLOCKS = (0, 3, 6, 13)


def mobilenet_survival(window, object_id: int, backbone: MobileNetV2Backbone, size: int):
    """{block: (T,) share of the object's cells still a hole per frame}, its width in model px."""
    removed = remove_tracklet(window, torch.tensor([object_id]))
    m = mask_at_input(removed, size)[0].transpose(0, 1)                 # (T, 1, S, S): frames are independent
    x = torch.zeros(m.shape[0], 3, size, size)
    shares, width = {}, np.nan
    with torch.no_grad():
        for i, layer in enumerate(backbone.features[:max(MOBILENET_BLOCKS) + 1]):
            x, m = layer(x, m)
            if i in MOBILENET_BLOCKS:
                shares[i], w = _shares(window, object_id, m[:, 0], size, 1, block_strides()[i])
                width = w * 8.0
    return shares, width


def main_mobilenet(windows) -> None:
    strides = block_strides()
    for size in MOBILENET_SIZES:
        for border in BORDERS:
            backbone = MobileNetV2Backbone(border=border).eval()
            rows, widths = {b: [] for b in MOBILENET_BLOCKS}, []
            for window, cands in windows:
                for k in cands:
                    s, wdt = mobilenet_survival(window, k, backbone, size)
                    for b in MOBILENET_BLOCKS:
                        rows[b].append(s[b])
                    widths.append(wdt)
            print(f"MobileNetV2 {size} px border={border}: median candidate width {np.nanmedian(widths):.1f} model px")
            for b in MOBILENET_BLOCKS:
                a = np.array(rows[b])
                last = a[:, -1]
                print(f"  features.{b:<2d} (stride {strides[b]:2d}) hole share {np.nanmean(a):.3f}, at the label frame "
                      f"> 50 %: {np.mean(last[np.isfinite(last)] > 0.5):.3f}, any cell still a hole: "
                      f"{np.mean(last[np.isfinite(last)] > 0):.3f}", flush=True)


def _shares(window, object_id: int, m3: torch.Tensor, size: int, stride: int, spatial: int):
    t3, g = m3.shape[0], m3.shape[1]
    scale = size / window.frames.shape[3] / spatial  # model px -> cells of that layer
    node = window.node_object[0] == object_id
    obj = None if window.object_id is None else window.object_id[0] == object_id
    shares, width = np.full(t3, np.nan), np.nan
    for j in range(t3):
        frames = range(j * stride, min((j + 1) * stride, window.frames.shape[1]))
        cells = torch.zeros(g, g, dtype=torch.bool)
        for t in frames:
            boxes = [window.node_box[0, t, n] for n in torch.nonzero(node[t] & window.node_valid[0, t]).flatten()]
            if obj is not None:
                boxes += [window.object_box[0, t, k] for k in torch.nonzero(obj[t]).flatten()]
            for box in boxes:
                x1, y1, x2, y2 = (float(v) * scale for v in box)
                c = [int(np.floor(x1)), int(np.floor(y1)), int(np.ceil(x2)), int(np.ceil(y2))]
                cells[max(c[1], 0):min(c[3], g), max(c[0], 0):min(c[2], g)] = True
                if j == t3 - 1:
                    width = (x2 - x1) * spatial / 8.0
        if cells.any():
            shares[j] = float((m3[j][cells] < 0.5).float().mean())
    return shares, width


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--catalog", default="data_catalog.yaml")
    ap.add_argument("--split", default=LB.SPLIT_VAL, help="the sessions measured (validation: defaults are picked here)")
    ap.add_argument("--windows", type=int, default=40, help="test2_dense windows, evenly spaced (0 = all)")
    ap.add_argument("--backbone", default="i3d", choices=("i3d", "mobilenet_v2"))
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(1)
    windows = candidate_windows(Project.load(args.catalog), args.split, args.windows)
    n_cand = sum(len(c) for _, c in windows)
    print(f"{len(windows)} {args.split} test2_dense windows, {n_cand} candidate objects")
    if args.backbone == "mobilenet_v2":
        return main_mobilenet(windows)
    for label, size, stride in CONFIGS:
        for border in BORDERS:
            backbone = I3DBackbone(width=0.05, temporal_stride=stride, border=border).eval()
            rows, widths = {layer: [] for layer in LAYERS}, []
            for window, cands in windows:
                for k in cands:
                    s, wdt = survival(window, k, backbone, size, stride)
                    for layer in LAYERS:
                        rows[layer].append(s[layer])
                    widths.append(wdt)
            print(f"{label} border={border}: median candidate width {np.nanmedian(widths):.1f} Mixed_3c cells "
                  f"({np.nanmedian(widths) * 8 * 224 / size:.0f} model px)")
            for layer in LAYERS:
                a = np.array(rows[layer])  # (candidates, T')
                last = a[:, -1]
                per_frame = np.nanmean(a, axis=0)
                print(f"  {layer:17s} (stride {LAYER_STRIDE[layer]}) hole share {np.nanmean(a):.3f}, at the label "
                      f"frame > 50 %: {np.mean(last[np.isfinite(last)] > 0.5):.3f}; per frame: "
                      + " ".join(f"{v:.2f}" for v in per_frame), flush=True)


if __name__ == "__main__":
    main()
