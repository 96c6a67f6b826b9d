"""Exact incremental re-inference of the partial-conv I3D backbone for one removal.

Removing an object changes the backbone's input only inside a box (its holes, after the
resize to model size).  A convolution or pool output differs from the clean pass only
where its window meets a changed input, and BatchNorm (eval mode), ReLU and the mask
product are pointwise.  So, layer by layer, we keep a *dirty box* (a half-open range per
time / height / width axis) and the removal's activation inside it; each layer is
recomputed only on the output box its dirty input can reach, from an input region made of
the clean activation (kept from one clean pass, `CleanTrace`) with the dirty box pasted
in.  Outside the box the removal's activation *is* the clean one, and its mask is 1.

Why a box per window and not per frame: one 3D convolution call per layer keeps CPU
overhead low; a moving object's box over the window is larger than its per-frame boxes, so
this is below the per-cell bound of bench/bench_incremental_bound.py (the bench prints
both).  Once a box covers more than `full_above` of a layer's map it is widened to the
whole map (a plain full computation from then on).

Padding.  An input region is padded exactly as the full layer pads the full map, and only
on the sides where the region reaches past the map's edge (x with zeros, the mask by the
layer's `border`: "replicate" repeats the map's edge, which the region then contains), so
every recomputed cell sees the inputs the full pass gives it.  With a clean pass on the
fast path (no mask) the ratio of an all-valid window is k / (k + 1e-8), exactly 1 in
float32, so clean cells equal the full masked pass bit for bit in the formula; what remains
is the summation order of a smaller convolution (tests/driver_model/test_incremental.py
holds the results to the project's 1e-5 tolerance on probabilities).

This is the I3D backbone's path (i3d.py).  The per-frame MobileNetV2 has its own
(frame_features.py: each distinct frame once, across the windows of a clip); crops within
a frame would add at most 1.7x there (the bound bench's "vs holed frames" column).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .i3d import I3DBackbone, InceptionBlock, Unit3D
from .partial_conv import masked_max_pool3d, max_pool3d, same_pads

Range = tuple[int, int]
Box = tuple[Range, Range, Range]          # (t, h, w), half-open, in one layer's coordinates

# I3DBackbone.forward as data (the test checks both give the same features):
# ("unit", name) | ("pool", kernel, stride) | ("block", name); "tap" marks a returned output.
I3D_LAYOUT: tuple = (
    ("unit", "Conv3d_1a_7x7"), ("pool", (1, 3, 3), (1, 2, 2)), ("unit", "Conv3d_2b_1x1"),
    ("unit", "Conv3d_2c_3x3"), ("pool", (1, 3, 3), (1, 2, 2)), ("block", "Mixed_3b"),
    ("block", "Mixed_3c"), ("tap", "mixed_3c"), ("pool", (3, 3, 3), (2, 2, 2)),
    ("block", "Mixed_4b"), ("block", "Mixed_4c"), ("block", "Mixed_4d"), ("block", "Mixed_4e"),
    ("block", "Mixed_4f"), ("pool", (2, 2, 2), (2, 2, 2)), ("block", "Mixed_5b"),
    ("block", "Mixed_5c"), ("tap", "mixed_5c"),
)
TAP_MASKS = {"mixed_3c": "mask_3c", "mixed_5c": "mask_5c"}


@dataclass
class Dirty:
    """A removal's activation at one layer: its values and mask inside `box` (elsewhere clean, mask 1)."""

    x: torch.Tensor      # (1, C, *box sizes)
    mask: torch.Tensor   # (1, 1, *box sizes)
    box: Box

    @property
    def empty(self) -> bool:
        return any(hi <= lo for lo, hi in self.box)


def _out_range(lo: int, hi: int, kernel: int, stride: int, pad_lo: int, n_out: int) -> Range:
    """Outputs whose window [o*stride - pad_lo, ... + kernel) meets the input range [lo, hi)."""
    if hi <= lo:
        return (0, 0)
    first = max(0, (lo + pad_lo - kernel) // stride + 1)
    last = min(n_out, -(-(hi + pad_lo) // stride))
    return (first, max(first, last))


def _out_box(box: Box, kernel, stride, pads, out_size) -> Box:
    pad_lo = (pads[4], pads[2], pads[0])     # F.pad order is (w, h, t)
    return tuple(_out_range(lo, hi, k, s, p, n)
                 for (lo, hi), k, s, p, n in zip(box, kernel, stride, pad_lo, out_size))  # type: ignore[return-value]


def _reach(box: Box, kernel, stride, pads, out_size, full_above: float) -> Box:
    """The output box a dirty input box reaches, widened to the whole map above `full_above`."""
    return _widen(_out_box(box, kernel, stride, pads, out_size), out_size, full_above)


def _widen(box: Box, size, full_above: float) -> Box:
    vol = 1
    for lo, hi in box:
        vol *= max(hi - lo, 0)
    if vol > full_above * size[0] * size[1] * size[2]:
        return tuple((0, n) for n in size)  # type: ignore[return-value]
    return box


def _gather(clean: torch.Tensor, dirty: Dirty, out_box: Box, kernel, stride, pads,
            border: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The removal's input over the receptive region of `out_box`, padded like the full layer
    pads the full map: (x (1, C, ...), mask (1, 1, ...))."""
    size = clean.shape[2:]
    pad_lo = (pads[4], pads[2], pads[0])
    region = [((o0 * s) - p, (o1 - 1) * s - p + k) for (o0, o1), k, s, p in zip(out_box, kernel, stride, pad_lo)]
    inner = [(max(a, 0), min(b, n)) for (a, b), n in zip(region, size)]
    sl = tuple(slice(a, b) for a, b in inner)
    x = clean[(slice(None), slice(None)) + sl].clone()
    m = x.new_ones((1, 1) + tuple(b - a for a, b in inner))
    # paste the dirty box (its part inside the region) over the clean values
    dst, src = [], []
    for (a, b), (d0, d1) in zip(inner, dirty.box):
        lo, hi = max(a, d0), min(b, d1)
        if hi <= lo:
            break
        dst.append(slice(lo - a, hi - a))
        src.append(slice(lo - d0, hi - d0))
    else:
        x[(slice(None), slice(None)) + tuple(dst)] = dirty.x[(slice(None), slice(None)) + tuple(src)]
        m[(slice(None), slice(None)) + tuple(dst)] = dirty.mask[(slice(None), slice(None)) + tuple(src)]
    # pad only where the region reaches past the map (F.pad order: w, h, t)
    extra = []
    for (a, b), n in zip(reversed(region), reversed(list(size))):
        extra += [max(-a, 0), max(b - n, 0)]
    if any(extra):
        x = F.pad(x, extra)
        if border == "replicate":
            m = F.pad(m, extra, mode="replicate")
        else:
            m = F.pad(m, extra, value=1.0 if border == "ones" else 0.0)
    return x, m


def _unit(unit: Unit3D, clean_in: torch.Tensor, clean_out: torch.Tensor, dirty: Dirty,
          out_box: Box | None, full_above: float) -> Dirty:
    conv = unit.conv3d
    pads = conv.pads_for(clean_in.shape[2:])
    if out_box is None:
        out_box = _reach(dirty.box, conv.kernel_size, conv.stride, pads, clean_out.shape[2:], full_above)
    xp, mp = _gather(clean_in, dirty, out_box, conv.kernel_size, conv.stride, pads, conv.border)
    y, nm = conv.forward_padded(xp, mp)
    return Dirty(torch.relu(unit.bn(y)) * nm, nm, out_box)


def _pool(kernel, stride, clean_in: torch.Tensor, clean_out: torch.Tensor, dirty: Dirty,
          out_box: Box | None, full_above: float) -> Dirty:
    pads = same_pads(clean_in.shape[2:], kernel, stride)
    if out_box is None:
        out_box = _reach(dirty.box, kernel, stride, pads, clean_out.shape[2:], full_above)
    # masked_max_pool3d pads features and mask with zeros
    xp, mp = _gather(clean_in, dirty, out_box, kernel, stride, pads, "zeros")
    return Dirty(max_pool3d(xp, kernel, stride), max_pool3d(mp, kernel, stride), out_box)


def _run_full(backbone: I3DBackbone, op: tuple, h: torch.Tensor, m) -> tuple[torch.Tensor, torch.Tensor]:
    """One unit, pool or block op of I3D_LAYOUT on whole maps, through the backbone's modules."""
    if op[0] == "pool":
        return masked_max_pool3d(h, m, op[1], op[2])
    return getattr(backbone, op[1])(h, m)


class CleanTrace:
    """One clean pass of an I3D backbone for a (1, 3, T, S, S) window, every intermediate kept."""

    def __init__(self, backbone: I3DBackbone, x: torch.Tensor) -> None:
        if x.shape[0] != 1:
            raise ValueError(f"CleanTrace takes one window (1, 3, T, S, S), got {tuple(x.shape)}")
        self.backbone, self.x = backbone, x
        # border "zeros" renormalises the map's edges even with no hole: the clean pass
        # must carry the mask then (its value stays 1 everywhere, see the module note)
        m = x.new_ones(1, 1, *x.shape[2:]) if backbone.border == "zeros" else None
        self.acts: dict[str, torch.Tensor] = {}   # op key -> clean output
        self.inputs: dict[str, torch.Tensor] = {}
        h = x
        for i, op in enumerate(I3D_LAYOUT):
            key = f"{i}"
            if op[0] == "tap":
                continue
            self.inputs[key] = h
            if op[0] == "block":    # its branches' intermediates are kept too
                h = self._block(getattr(backbone, op[1]), h, m, key)
            else:
                h, _ = _run_full(backbone, op, h, m)
            self.acts[key] = h
            if m is not None:
                m = h.new_ones(1, 1, *h.shape[2:])
        self.features = self._features()

    def _block(self, block: InceptionBlock, x: torch.Tensor, m, key: str) -> torch.Tensor:
        a1, m1 = block.b1a(x, m)
        a2, m2 = block.b2a(x, m)
        p3, m3 = masked_max_pool3d(x, m, (3, 3, 3), (1, 1, 1))
        self.acts[key + ".b1a"], self.acts[key + ".b2a"], self.acts[key + ".pool"] = a1, a2, p3
        y0, _ = block.b0(x, m)
        y1, _ = block.b1b(a1, m1)
        y2, _ = block.b2b(a2, m2)
        y3, _ = block.b3b(p3, m3)
        out = torch.cat([y0, y1, y2, y3], dim=1)
        for name, y in (("b0", y0), ("b1b", y1), ("b2b", y2), ("b3b", y3)):
            self.acts[f"{key}.{name}"] = y
        return out

    def _features(self) -> dict[str, torch.Tensor]:
        feats = {}
        for i, op in enumerate(I3D_LAYOUT):
            if op[0] == "tap":
                x = self.acts[f"{i - 1}"]
                feats[op[1]], feats[TAP_MASKS[op[1]]] = x, x.new_ones(1, 1, *x.shape[2:])
        return feats

    def removal(self, x: torch.Tensor, mask: torch.Tensor, full_above: float = 0.5) -> dict[str, torch.Tensor]:
        """The backbone's features for this window with one removal: x (1, 3, T, S, S), mask
        (1, 1, T, S, S) — equal to ``backbone(x, mask)`` within float tolerance."""
        return self.removals(x, mask, full_above)

    def removals(self, x: torch.Tensor, mask: torch.Tensor, full_above: float = 0.5) -> dict[str, torch.Tensor]:
        """Features of R removals of this window, x (R, 3, T, S, S), mask (R, 1, T, S, S): each
        row incrementally while its dirty box is smaller than the map; from the layer where a
        row's box covers the whole map, the rows that got there run the rest of the backbone
        together as one batch through the modules themselves (full computation anyway, and one
        batched call per layer costs far less than one per row)."""
        if x.shape[1:] != self.x.shape[1:] or mask.shape != (x.shape[0], 1) + tuple(self.x.shape[2:]):
            raise ValueError(f"removal input {tuple(x.shape)} / mask {tuple(mask.shape)} does not fit the "
                             f"clean window {tuple(self.x.shape)}")
        rows = [self._until_full(x[r:r + 1], mask[r:r + 1], full_above) for r in range(x.shape[0])]
        feats: list[dict[str, torch.Tensor]] = [row[0] for row in rows]
        by_start: dict[int, list[int]] = {}
        for r, (_, start, _, _) in enumerate(rows):
            if start < len(I3D_LAYOUT):
                by_start.setdefault(start, []).append(r)
        for start, members in by_start.items():
            h = torch.cat([rows[r][2] for r in members])
            m = torch.cat([rows[r][3] for r in members])
            for op in I3D_LAYOUT[start:]:
                if op[0] == "tap":
                    for j, r in enumerate(members):
                        feats[r][op[1]], feats[r][TAP_MASKS[op[1]]] = h[j:j + 1], m[j:j + 1]
                else:
                    h, m = _run_full(self.backbone, op, h, m)
        return {key: torch.cat([f[key] for f in feats]) for key in self.features}

    def _until_full(self, x: torch.Tensor, mask: torch.Tensor, full_above: float):
        """One removal, op by op, while its dirty box is smaller than the map -> (the features
        reached so far, index of the next op, the full activation and mask after the last op
        run: what the batched rest starts from)."""
        changed = (mask[0, 0] < 1) | (x[0] != self.x[0]).any(dim=0)      # (T, S, S)
        if not bool(changed.any()):
            return dict(self.features), len(I3D_LAYOUT), None, None
        box = tuple((int(idx.min()), int(idx.max()) + 1) for idx in torch.nonzero(changed, as_tuple=True))
        sl = (slice(None), slice(None)) + tuple(slice(lo, hi) for lo, hi in box)
        dirty = Dirty(x[sl], mask[sl].to(x.dtype), box)  # type: ignore[arg-type]
        feats: dict[str, torch.Tensor] = {}
        bb = self.backbone
        for i, op in enumerate(I3D_LAYOUT):
            key = f"{i}"
            if op[0] == "tap":
                feats[op[1]], feats[TAP_MASKS[op[1]]] = self._pasted(f"{i - 1}", dirty)
                continue
            clean_in, clean_out = self.inputs[key], self.acts[key]
            if op[0] == "unit":
                dirty = _unit(getattr(bb, op[1]), clean_in, clean_out, dirty, None, full_above)
            elif op[0] == "pool":
                dirty = _pool(op[1], op[2], clean_in, clean_out, dirty, None, full_above)
            else:
                dirty = self._block_removal(getattr(bb, op[1]), key, clean_in, dirty, full_above)
            if all(lo == 0 and hi == n for (lo, hi), n in zip(dirty.box, clean_out.shape[2:])):
                return feats, i + 1, dirty.x, dirty.mask
        return feats, len(I3D_LAYOUT), None, None

    def _pasted(self, key: str, dirty: Dirty) -> tuple[torch.Tensor, torch.Tensor]:
        """(activation, mask) of op `key` with the dirty box pasted over the clean pass."""
        x = self.acts[key]
        mask = x.new_ones(1, 1, *x.shape[2:])
        if not dirty.empty:
            x = x.clone()
            sl = (slice(None), slice(None)) + tuple(slice(lo, hi) for lo, hi in dirty.box)
            x[sl] = dirty.x
            mask[sl] = dirty.mask
        return x, mask

    def _block_removal(self, block: InceptionBlock, key: str, clean_in: torch.Tensor, dirty: Dirty,
                       full_above: float) -> Dirty:
        acts = self.acts
        size = acts[key].shape[2:]
        # every branch over the block's output box: the 3x3x3 (stride 1, SAME) growth of the input box
        box = _reach(dirty.box, (3, 3, 3), (1, 1, 1), same_pads(size, (3, 3, 3), (1, 1, 1)), size, full_above)
        y0 = _unit(block.b0, clean_in, acts[key + ".b0"], dirty, box, full_above)
        a1 = _unit(block.b1a, clean_in, acts[key + ".b1a"], dirty, None, full_above)
        y1 = _unit(block.b1b, acts[key + ".b1a"], acts[key + ".b1b"], a1, box, full_above)
        a2 = _unit(block.b2a, clean_in, acts[key + ".b2a"], dirty, None, full_above)
        y2 = _unit(block.b2b, acts[key + ".b2a"], acts[key + ".b2b"], a2, box, full_above)
        p3 = _pool((3, 3, 3), (1, 1, 1), clean_in, acts[key + ".pool"], dirty, None, full_above)
        y3 = _unit(block.b3b, acts[key + ".pool"], acts[key + ".b3b"], p3, box, full_above)
        mask = torch.maximum(torch.maximum(y0.mask, y1.mask), torch.maximum(y2.mask, y3.mask))
        return Dirty(torch.cat([y0.x, y1.x, y2.x, y3.x], dim=1), mask, box)
