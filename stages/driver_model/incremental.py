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
both).  Several removals run together: per layer their boxes are grown to one common size
(each still covering its own, inside the map; computing more cells than needed is exact),
so their pieces stack and one call serves every row.  Once the boxes cover more than
`full_above` of a layer's map they are widened to the whole map (a plain full computation
from then on, one batch through the modules).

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

from .i3d import I3D_LAYOUT, TAP_MASKS, I3DBackbone, InceptionBlock, Unit3D
from .partial_conv import masked_max_pool3d, max_pool3d, same_pads

Range = tuple[int, int]
Box = tuple[Range, Range, Range]          # (t, h, w), half-open, in one layer's coordinates



@dataclass
class Dirty:
    """R removals' activations at one layer: row r's values and mask inside `boxes[r]`
    (elsewhere clean, mask 1).  Every row's box has the same size, so the rows stack."""

    x: torch.Tensor      # (R, C, *box size)
    mask: torch.Tensor   # (R, 1, *box size)
    boxes: list[Box]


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


def _reach(boxes: list[Box], kernel, stride, pads, out_size, full_above: float) -> list[Box]:
    """The output boxes the rows' dirty input boxes reach, grown to one common size (computing
    more cells than needed is exact) and widened to the whole map above `full_above`."""
    return _common(
        [_out_box(box, kernel, stride, pads, out_size) for box in boxes], out_size, full_above)


def _common(boxes: list[Box], size, full_above: float) -> list[Box]:
    """Each box grown to the rows' largest extent per axis (kept inside the map, still covering
    the box), or every box the whole map once that extent is above `full_above` of it."""
    extent = [max(hi - lo for lo, hi in (box[a] for box in boxes)) for a in range(3)]
    if extent[0] * extent[1] * extent[2] > full_above * size[0] * size[1] * size[2]:
        return [tuple((0, n) for n in size)] * len(boxes)  # type: ignore[list-item]
    out = []
    for box in boxes:
        grown = []
        for (lo, _), e, n in zip(box, extent, size):
            start = max(0, min(lo, n - e))
            grown.append((start, start + e))
        out.append(tuple(grown))
    return out  # type: ignore[return-value]


def _gather(clean: torch.Tensor, dirty: Dirty, out_boxes: list[Box], kernel, stride, pads,
            border: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Every row's input over the receptive region of its out box, padded like the full layer
    pads the full map, stacked: (x (R, C, ...), mask (R, 1, ...))."""
    parts = [_gather_row(clean, dirty.x[r:r + 1], dirty.mask[r:r + 1], dirty.boxes[r], out_box, kernel, stride,
                         pads, border) for r, out_box in enumerate(out_boxes)]
    if len(parts) == 1:
        return parts[0]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def _gather_row(clean: torch.Tensor, dirty_x: torch.Tensor, dirty_mask: torch.Tensor, dirty_box: Box,
                out_box: Box, kernel, stride, pads, border: str) -> tuple[torch.Tensor, torch.Tensor]:
    """One row of `_gather`: (x (1, C, ...), mask (1, 1, ...))."""
    size = clean.shape[2:]
    pad_lo = (pads[4], pads[2], pads[0])
    region = [((o0 * s) - p, (o1 - 1) * s - p + k) for (o0, o1), k, s, p in zip(out_box, kernel, stride, pad_lo)]
    inner = [(max(a, 0), min(b, n)) for (a, b), n in zip(region, size)]
    sl = tuple(slice(a, b) for a, b in inner)
    x = clean[(slice(None), slice(None)) + sl].clone()
    m = x.new_ones((1, 1) + tuple(b - a for a, b in inner))
    # paste the dirty box (its part inside the region) over the clean values
    dst, src = [], []
    for (a, b), (d0, d1) in zip(inner, dirty_box):
        lo, hi = max(a, d0), min(b, d1)
        if hi <= lo:
            break
        dst.append(slice(lo - a, hi - a))
        src.append(slice(lo - d0, hi - d0))
    else:
        x[(slice(None), slice(None)) + tuple(dst)] = dirty_x[(slice(None), slice(None)) + tuple(src)]
        m[(slice(None), slice(None)) + tuple(dst)] = dirty_mask[(slice(None), slice(None)) + tuple(src)]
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
          out_boxes: list[Box] | None, full_above: float) -> Dirty:
    conv = unit.conv3d
    pads = conv.pads_for(clean_in.shape[2:])
    if out_boxes is None:
        out_boxes = _reach(dirty.boxes, conv.kernel_size, conv.stride, pads, clean_out.shape[2:], full_above)
    xp, mp = _gather(clean_in, dirty, out_boxes, conv.kernel_size, conv.stride, pads, conv.border)
    y, nm = conv.forward_padded(xp, mp)
    return Dirty(torch.relu(unit.bn(y)) * nm, nm, out_boxes)


def _pool(kernel, stride, clean_in: torch.Tensor, clean_out: torch.Tensor, dirty: Dirty,
          out_boxes: list[Box] | None, full_above: float) -> Dirty:
    pads = same_pads(clean_in.shape[2:], kernel, stride)
    if out_boxes is None:
        out_boxes = _reach(dirty.boxes, kernel, stride, pads, clean_out.shape[2:], full_above)
    # masked_max_pool3d pads features and mask with zeros
    xp, mp = _gather(clean_in, dirty, out_boxes, kernel, stride, pads, "zeros")
    return Dirty(max_pool3d(xp, kernel, stride), max_pool3d(mp, kernel, stride), out_boxes)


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
        """Features of R removals of this window, x (R, 3, T, S, S), mask (R, 1, T, S, S).  The
        rows that change anything run together op by op, each recomputed on its own box; per
        layer the boxes are grown to one size, so one convolution call serves every row.  From
        the layer where the boxes cover the map, the rows finish the backbone as one batch
        through the modules themselves (a full computation anyway)."""
        if x.shape[1:] != self.x.shape[1:] or mask.shape != (x.shape[0], 1) + tuple(self.x.shape[2:]):
            raise ValueError(f"removal input {tuple(x.shape)} / mask {tuple(mask.shape)} does not fit the "
                             f"clean window {tuple(self.x.shape)}")
        rows = x.shape[0]
        changed = (mask[:, 0] < 1) | (x != self.x).any(dim=1)                # (R, T, S, S)
        moved = [r for r in range(rows) if bool(changed[r].any())]
        if not moved:
            return {key: v.expand(rows, *v.shape[1:]) for key, v in self.features.items()}
        boxes = [tuple((int(i.min()), int(i.max()) + 1) for i in torch.nonzero(changed[r], as_tuple=True))
                 for r in moved]
        boxes = _common(boxes, self.x.shape[2:], full_above)
        cut = [(slice(r, r + 1), slice(None)) + tuple(slice(lo, hi) for lo, hi in box) for r, box in zip(moved, boxes)]
        dirty = Dirty(torch.cat([x[sl] for sl in cut]), torch.cat([mask[sl] for sl in cut]).to(x.dtype),
                      boxes)  # type: ignore[arg-type]
        computed = self._moved_features(dirty, full_above)
        if len(moved) == rows:                  # the usual case: no copy of the clean features
            return computed
        out = {}
        for key, clean in self.features.items():
            out[key] = clean.expand(rows, *clean.shape[1:]).clone()
            out[key][moved] = computed[key]
        return out

    def _moved_features(self, dirty: Dirty, full_above: float) -> dict[str, torch.Tensor]:
        """The features of the rows of `dirty` (the removals' inputs inside their boxes)."""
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
            # one common box size: the first row's box covers the map when every row's does
            if all(lo == 0 and hi == n for (lo, hi), n in zip(dirty.boxes[0], clean_out.shape[2:])):
                h, m = dirty.x, dirty.mask
                for rest in I3D_LAYOUT[i + 1:]:
                    if rest[0] == "tap":
                        feats[rest[1]], feats[TAP_MASKS[rest[1]]] = h, m
                    else:
                        h, m = _run_full(bb, rest, h, m)
                break
        return feats

    def _pasted(self, key: str, dirty: Dirty) -> tuple[torch.Tensor, torch.Tensor]:
        """(activation, mask) of op `key` for every row of `dirty`, its box pasted over the clean pass."""
        clean = self.acts[key]
        rows = dirty.x.shape[0]
        x = clean.expand(rows, *clean.shape[1:]).clone()
        mask = clean.new_ones(rows, 1, *clean.shape[2:])
        for r, box in enumerate(dirty.boxes):
            sl = (slice(r, r + 1), slice(None)) + tuple(slice(lo, hi) for lo, hi in box)
            x[sl] = dirty.x[r:r + 1]
            mask[sl] = dirty.mask[r:r + 1]
        return x, mask

    def _block_removal(self, block: InceptionBlock, key: str, clean_in: torch.Tensor, dirty: Dirty,
                       full_above: float) -> Dirty:
        acts = self.acts
        size = acts[key].shape[2:]
        # every branch over the block's output boxes: the 3x3x3 (stride 1, SAME) growth of the input boxes
        boxes = _reach(dirty.boxes, (3, 3, 3), (1, 1, 1), same_pads(size, (3, 3, 3), (1, 1, 1)), size, full_above)
        y0 = _unit(block.b0, clean_in, acts[key + ".b0"], dirty, boxes, full_above)
        a1 = _unit(block.b1a, clean_in, acts[key + ".b1a"], dirty, None, full_above)
        y1 = _unit(block.b1b, acts[key + ".b1a"], acts[key + ".b1b"], a1, boxes, full_above)
        a2 = _unit(block.b2a, clean_in, acts[key + ".b2a"], dirty, None, full_above)
        y2 = _unit(block.b2b, acts[key + ".b2a"], acts[key + ".b2b"], a2, boxes, full_above)
        p3 = _pool((3, 3, 3), (1, 1, 1), clean_in, acts[key + ".pool"], dirty, None, full_above)
        y3 = _unit(block.b3b, acts[key + ".pool"], acts[key + ".b3b"], p3, boxes, full_above)
        mask = torch.maximum(torch.maximum(y0.mask, y1.mask), torch.maximum(y2.mask, y3.mask))
        return Dirty(torch.cat([y0.x, y1.x, y2.x, y3.x], dim=1), mask, boxes)
