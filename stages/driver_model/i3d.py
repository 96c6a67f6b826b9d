"""Inception-v1 I3D (Carreira & Zisserman 2017) with every convolution partial.

Layout and module names follow the public pytorch-i3d `InceptionI3d` state dict
(`rgb_imagenet.pt`): units `Conv3d_1a_7x7`, `Conv3d_2b_1x1`, `Conv3d_2c_3x3`, inception
blocks `Mixed_3b` ... `Mixed_5c` with branches `b0, b1a, b1b, b2a, b2b, b3b`; each unit
holds `conv3d.weight` (no bias) and `bn.{weight,bias,running_mean,running_var}`
(BatchNorm eps 1e-3, momentum 0.01 — `bn_momentum`; a model trained from scratch for a
few hundred steps needs a faster one, or its eval-mode running stats stay near init).  At width 1.0 our backbone's state dict has exactly
these keys, so `load_pytorch_i3d` is a checked copy; the Kinetics `logits.*` keys are
ignored (the model has its own heads).

Masks.  Every unit is PartialConv3d -> BN -> ReLU -> * mask: the last product keeps holes
exactly 0 after BN's shift, so a removed object cannot leak through BN into RoIAlign.  Max
pools pool the mask too.  An inception block's branches see different receptive fields;
its output mask is the union (max) of the branch masks, i.e. the 3x3x3-grown valid region
(the 1x1 branch is 0 on the grown ring, like any partial-conv output).

Shapes for a (B, 3, 20, 224, 224) input in [-1, 1], temporal stride s before Mixed_3c:
Mixed_3c (B, 480w, 20/s, 28, 28); Mixed_5c (B, 1024w, ceil(20/4s), 7, 7).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence, Union

import torch
from torch import nn

from .partial_conv import PartialConv3d, masked_max_pool3d
from .state_dicts import copy_into, expected_shapes, mismatch, read_tensor_dict

# pytorch-i3d InceptionModule widths: [b0, b1a, b1b, b2a, b2b, b3b]
MIXED_WIDTHS: dict[str, tuple[int, ...]] = {
    "Mixed_3b": (64, 96, 128, 16, 32, 32),
    "Mixed_3c": (128, 128, 192, 32, 96, 64),
    "Mixed_4b": (192, 96, 208, 16, 48, 64),
    "Mixed_4c": (160, 112, 224, 24, 64, 64),
    "Mixed_4d": (128, 128, 256, 24, 64, 64),
    "Mixed_4e": (112, 144, 288, 32, 64, 64),
    "Mixed_4f": (256, 160, 320, 32, 128, 128),
    "Mixed_5b": (256, 160, 320, 32, 128, 128),
    "Mixed_5c": (384, 192, 384, 48, 128, 128),
}


class I3DWeightsError(ValueError):
    """A pytorch-i3d weights file that does not fit the backbone."""


def scaled(c: int, width: float) -> int:
    return max(4, int(round(c * width)))


class Unit3D(nn.Module):
    """Partial conv (no bias) -> BatchNorm3d -> ReLU, masked."""

    def __init__(self, cin: int, cout: int, kernel: Sequence[int], stride: Sequence[int] = (1, 1, 1),
                 border: str = "ones", bn_momentum: float = 0.01) -> None:
        super().__init__()
        self.conv3d = PartialConv3d(cin, cout, kernel, stride, padding="same", bias=False, border=border)
        self.bn = nn.BatchNorm3d(cout, eps=1e-3, momentum=bn_momentum)

    def forward(self, x: torch.Tensor, m: Optional[torch.Tensor]) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        x, m = self.conv3d(x, m)
        x = torch.relu(self.bn(x))
        return (x if m is None else x * m), m


class InceptionBlock(nn.Module):
    def __init__(self, cin: int, widths: Sequence[int], border: str, bn_momentum: float = 0.01) -> None:
        super().__init__()
        w0, w1a, w1b, w2a, w2b, w3 = widths
        kw = dict(border=border, bn_momentum=bn_momentum)
        self.b0 = Unit3D(cin, w0, (1, 1, 1), **kw)
        self.b1a = Unit3D(cin, w1a, (1, 1, 1), **kw)
        self.b1b = Unit3D(w1a, w1b, (3, 3, 3), **kw)
        self.b2a = Unit3D(cin, w2a, (1, 1, 1), **kw)
        self.b2b = Unit3D(w2a, w2b, (3, 3, 3), **kw)
        self.b3b = Unit3D(cin, w3, (1, 1, 1), **kw)
        self.out_channels = w0 + w1b + w2b + w3

    def forward(self, x: torch.Tensor, m: Optional[torch.Tensor]) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        y0, m0 = self.b0(x, m)
        y1, m1 = self.b1b(*self.b1a(x, m))
        y2, m2 = self.b2b(*self.b2a(x, m))
        y3, m3 = self.b3b(*masked_max_pool3d(x, m, (3, 3, 3), (1, 1, 1)))
        if m is None:                                  # all-ones fast path stays all ones
            return torch.cat([y0, y1, y2, y3], dim=1), None
        mask = torch.maximum(torch.maximum(m0, m1), torch.maximum(m2, m3))
        return torch.cat([y0, y1, y2, y3], dim=1), mask


# The backbone's ops in order, as data: I3DBackbone.forward runs it and stages/driver_model/incremental.py
# recomputes parts of it.  ("unit", name) | ("pool", kernel, stride) | ("block", name) | ("tap", output).
I3D_LAYOUT: tuple = (
    ("unit", "Conv3d_1a_7x7"), ("pool", (1, 3, 3), (1, 2, 2)), ("unit", "Conv3d_2b_1x1"),
    ("unit", "Conv3d_2c_3x3"), ("pool", (1, 3, 3), (1, 2, 2)), ("block", "Mixed_3b"),
    ("block", "Mixed_3c"), ("tap", "mixed_3c"), ("pool", (3, 3, 3), (2, 2, 2)),
    ("block", "Mixed_4b"), ("block", "Mixed_4c"), ("block", "Mixed_4d"), ("block", "Mixed_4e"),
    ("block", "Mixed_4f"), ("pool", (2, 2, 2), (2, 2, 2)), ("block", "Mixed_5b"),
    ("block", "Mixed_5c"), ("tap", "mixed_5c"),
)
TAP_MASKS = {"mixed_3c": "mask_3c", "mixed_5c": "mask_5c"}


class I3DBackbone(nn.Module):
    """forward(x (B,3,T,H,W) in [-1,1], mask (B,1,T,H,W)) -> dict of features and masks:
    mixed_3c (B,C3,T3,H/8,W/8), mask_3c (B,1,T3,H/8,W/8), mixed_5c (B,C5,T5,H/32,W/32), mask_5c.
    """

    def __init__(self, width: float = 1.0, temporal_stride: int = 2, border: str = "ones",
                 bn_momentum: float = 0.01) -> None:
        super().__init__()
        self.width, self.border = width, border
        c = lambda n: scaled(n, width)  # noqa: E731
        kw = dict(border=border, bn_momentum=bn_momentum)
        self.Conv3d_1a_7x7 = Unit3D(3, c(64), (7, 7, 7), (temporal_stride, 2, 2), **kw)
        self.Conv3d_2b_1x1 = Unit3D(c(64), c(64), (1, 1, 1), **kw)
        self.Conv3d_2c_3x3 = Unit3D(c(64), c(192), (3, 3, 3), **kw)
        cin = c(192)
        for name, widths in MIXED_WIDTHS.items():
            block = InceptionBlock(cin, [c(w) for w in widths], border, bn_momentum)
            self.add_module(name, block)
            cin = block.out_channels
        self.channels_3c = self.Mixed_3c.out_channels
        self.channels_5c = self.Mixed_5c.out_channels

    def forward(self, x: torch.Tensor, mask: torch.Tensor, allow_fast: bool = True) -> dict[str, torch.Tensor]:
        # Fast path: a batch with no hole runs as a plain I3D (exact for "ones"/"replicate"
        # borders); masks are then materialised as ones only at the two outputs.
        # allow_fast=False forces the masked path (its tests compare the two).
        fast = allow_fast and self.border != "zeros" and bool(mask.min() >= 1)
        m: Optional[torch.Tensor] = None if fast else mask
        out: dict[str, torch.Tensor] = {}
        for op in I3D_LAYOUT:
            if op[0] == "tap":
                out[op[1]] = x
                out[TAP_MASKS[op[1]]] = x.new_ones(x.shape[0], 1, *x.shape[2:]) if fast else m
            elif op[0] == "pool":
                x, m = masked_max_pool3d(x, m, op[1], op[2])
            else:
                x, m = getattr(self, op[1])(x, m)
        return out


def load_pytorch_i3d(backbone: I3DBackbone, path: Union[str, Path]) -> list[str]:
    """Copy a pytorch-i3d `rgb_imagenet.pt`-layout state dict from `path` into `backbone`.

    Loads with torch.load(weights_only=True).  Accepts a bare state dict, one wrapped as
    {"state_dict": ...}, and a DataParallel "module." prefix.  Raises I3DWeightsError naming
    the file and the missing / unexpected / mis-shaped keys.  Returns the ignored keys
    (the Kinetics logits).
    """
    path = Path(path)
    state = read_tensor_dict(path, I3DWeightsError, "I3D weights file")
    ignored = sorted(k for k in state if k.startswith("logits."))
    expected = expected_shapes(backbone)
    given = {k: v for k, v in state.items() if not k.startswith("logits.")
             and not k.endswith("num_batches_tracked")}
    problems = mismatch(expected, given)
    if problems:
        hint = ("" if backbone.width == 1.0 else
                f" (the backbone has width {backbone.width}; pretrained weights need width 1.0)")
        raise I3DWeightsError(f"I3D weights file {path} does not match the pytorch-i3d layout: " + problems + hint)
    copy_into(backbone, given)
    return ignored
