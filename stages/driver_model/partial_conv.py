"""3D partial convolution (Liu et al. 2018) with a one-channel mask (docs/MODEL.md).

For input X (B, C, T, H, W) and mask M (B, 1, T, H, W), 1 = keep:

    raw   = conv(M, ones kernel)                      # valid inputs under each window
    ratio = k_volume / (raw + 1e-8) * clamp(raw, 0, 1)
    out   = (conv(X * M) - b) * ratio + b,  then * clamp(raw, 0, 1)
    new M = clamp(raw, 0, 1)

We compute conv(X * M) without the bias and add b after the rescale, which is the same
formula and keeps an all-ones mask bit-compatible with `nn.Conv3d` (no `- b + b`).

`border` says how the *mask* is padded (X is always zero-padded, like nn.Conv3d):

* "ones"  — the padding counts as valid, so an all-ones mask gives ratio 1 everywhere and
  the layer equals `nn.Conv3d`; pretrained I3D weights keep their numerics.
* "zeros" — NVIDIA's partial-conv padding: border windows are renormalised (3x3, pad 1:
  ratio 1 inside, 1.5 on edges, 2.25 in corners).
* "replicate" — (our addition) the mask is edge-replicated: an all-ones mask is still a
  plain conv, and a hole touching the frame border (or the first/last frame in time)
  stays a hole.  With "ones" the padding counts as valid, so such holes are eaten from
  the border inwards layer by layer: for 20 frames, by Mixed_3c the first and last ~6
  frames have no hole left in the mask (their hole features are still computed from
  zeroed inputs, but they are no longer excluded).  "ones" stays the default (docs/MODEL.md).

In both modes a window that sees no valid input outputs exactly 0, bias included.  The
ratio is recomputed on every call (a 1-channel conv, cheap next to the C-channel one), so
there is no cached state to go stale when the mask or the input shape changes.

`padding` accepts an int / 3-tuple (symmetric, like nn.Conv3d) or "same" (TensorFlow
SAME: out = ceil(in / stride), extra pad at the end), which is what the public pytorch-i3d
Unit3D computes from the input shape; the I3D backbone uses "same" so that loaded weights
see exactly the padding they were trained with.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import nn

_Triple = Union[int, Sequence[int]]
BORDERS = ("ones", "zeros", "replicate")


def _triple(v: _Triple, name: str) -> tuple[int, int, int]:
    if isinstance(v, int):
        return (v, v, v)
    t = tuple(int(x) for x in v)
    if len(t) != 3:
        raise ValueError(f"PartialConv3d {name} must be an int or 3 ints, got {v!r}")
    return t  # type: ignore[return-value]


def same_pads(size: Sequence[int], kernel: Sequence[int], stride: Sequence[int]) -> tuple[int, ...]:
    """F.pad tuple (w_lo, w_hi, h_lo, h_hi, t_lo, t_hi) for TF SAME on (T, H, W) `size`."""
    pads: list[int] = []
    for s, k, st in zip(size, kernel, stride):
        total = max(k - st, 0) if s % st == 0 else max(k - s % st, 0)
        pads.append(total)
    out: list[int] = []
    for total in reversed(pads):  # F.pad lists the last dim first
        out += [total // 2, total - total // 2]
    return tuple(out)


class PartialConv3d(nn.Module):
    """`nn.Conv3d`'s signature plus a mask: forward(x, mask) -> (out, new_mask)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: _Triple,
                 stride: _Triple = 1, padding: Union[_Triple, str] = 0, bias: bool = True,
                 border: str = "ones") -> None:
        super().__init__()
        if border not in BORDERS:
            raise ValueError(f"PartialConv3d border must be one of {BORDERS}, got {border!r}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size = _triple(kernel_size, "kernel_size")
        self.stride = _triple(stride, "stride")
        if isinstance(padding, str):
            if padding != "same":
                raise ValueError(f"PartialConv3d padding must be ints or 'same', got {padding!r}")
            self.padding: Union[str, tuple[int, int, int]] = "same"
        else:
            self.padding = _triple(padding, "padding")
        self.border = border
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, *self.kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        # one-channel all-ones kernel; a buffer so .to(device/dtype) moves it, not saved
        self.register_buffer("_ones", torch.ones(1, 1, *self.kernel_size), persistent=False)
        self.k_volume = float(math.prod(self.kernel_size))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Conv3d's default init, so a fresh layer behaves like a fresh conv
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.in_channels * self.k_volume
            bound = 1 / math.sqrt(fan_in) if fan_in > 0 else 0
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, padding={self.padding}, bias={self.bias is not None}, "
                f"border={self.border!r}")

    def _pads(self, x: torch.Tensor) -> tuple[int, ...]:
        return self.pads_for(x.shape[2:])

    def pads_for(self, size: Sequence[int]) -> tuple[int, ...]:
        """F.pad tuple (w_lo, w_hi, h_lo, h_hi, t_lo, t_hi) this layer applies to a (T, H, W) input."""
        if self.padding == "same":
            return same_pads(size, self.kernel_size, self.stride)
        pt, ph, pw = self.padding  # type: ignore[misc]
        return (pw, pw, ph, ph, pt, pt)

    def forward_padded(self, xp: torch.Tensor, mp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward`'s formula on a piece of input already padded the way `forward` pads it
        (x with zeros, the mask by `border`), with no further padding: what the incremental
        intervention (incremental.py) runs on the crop a removal can change.  A piece whose
        padded mask is all ones is a plain conv (ratio k / (k + 1e-8) is exactly 1 in float32),
        which is most pieces: a small hole is filled after a layer or two."""
        if bool(mp.min() >= 1):
            out = F.conv3d(xp, self.weight, self.bias, stride=self.stride)
            return out, out.new_ones(out.shape[0], 1, *out.shape[2:])
        with torch.no_grad(), torch.autocast(xp.device.type, enabled=False):
            raw = F.conv3d(mp.float(), self._ones.float(), stride=self.stride)
            new_mask = raw.clamp(0, 1)
            ratio = self.k_volume / (raw + 1e-8) * new_mask
        out = F.conv3d(xp * mp.to(xp.dtype), self.weight, None, stride=self.stride)
        out = out * ratio.to(out.dtype)
        new_mask = new_mask.to(out.dtype)
        if self.bias is not None:
            out = (out + self.bias.view(1, -1, 1, 1, 1).to(out.dtype)) * new_mask
        return out, new_mask

    def forward(self, x: torch.Tensor, mask: Optional[torch.Tensor]
                ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """x (B,C,T,H,W), mask (B,1,T,H,W) -> out (B,O,T',H',W'), new mask (B,1,T',H',W').

        mask=None means "all ones" and is the fast path: with border "ones"/"replicate" the
        ratio is then exactly 1 (k/(k+1e-8) rounds to 1 in float32), so this is a plain
        conv and the returned mask is None too.  With border "zeros" an all-ones mask is
        materialised, because its border ratios are not 1.
        """
        if mask is None and self.border == "zeros":
            mask = x.new_ones(x.shape[0], 1, *x.shape[2:])
        if mask is not None and (mask.dim() != 5 or mask.shape[1] != 1 or mask.shape[0] != x.shape[0]
                                 or mask.shape[2:] != x.shape[2:]):
            raise ValueError(f"PartialConv3d expects x (B,C,T,H,W) and mask (B,1,T,H,W), "
                             f"got {tuple(x.shape)} and {tuple(mask.shape)}")
        if x.dim() != 5:
            raise ValueError(f"PartialConv3d expects x (B,C,T,H,W), got {tuple(x.shape)}")
        pads = self._pads(x)
        symmetric = all(pads[i] == pads[i + 1] for i in (0, 2, 4))
        conv_pad = (pads[4], pads[2], pads[0]) if symmetric else 0

        def conv(inp: torch.Tensor, bias: Optional[torch.Tensor]) -> torch.Tensor:
            if not symmetric:                                          # TF SAME, odd total pad
                inp = F.pad(inp, pads)
            return F.conv3d(inp, self.weight, bias, stride=self.stride, padding=conv_pad)

        if mask is None:
            return conv(x, self.bias), None
        # The mask arithmetic runs in float32 outside autocast: in float16 the 1e-8 of the
        # ratio underflows to 0 and an empty window would give inf * 0 = NaN.
        with torch.no_grad(), torch.autocast(x.device.type, enabled=False):
            m32 = mask.float()
            if self.border == "replicate":
                mp = F.pad(m32, pads, mode="replicate") if any(pads) else m32
            else:
                mp = F.pad(m32, pads, value=1.0 if self.border == "ones" else 0.0)
            raw = F.conv3d(mp, self._ones.float(), stride=self.stride)    # (B,1,T',H',W')
            new_mask = raw.clamp(0, 1)
            ratio = self.k_volume / (raw + 1e-8) * new_mask               # 0 where no valid input
        out = conv(x * mask.to(x.dtype), None)                            # x zero-padded
        out = out * ratio.to(out.dtype)
        new_mask = new_mask.to(out.dtype)
        if self.bias is not None:
            out = (out + self.bias.view(1, -1, 1, 1, 1).to(out.dtype)) * new_mask
        return out, new_mask


def masked_max_pool3d(x: torch.Tensor, mask: Optional[torch.Tensor], kernel_size: _Triple,
                      stride: _Triple) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """TF-SAME max pool of features and mask (the mask grows like the valid region);
    mask None (all ones) stays None.

    Features are zero-padded like pytorch-i3d's MaxPool3dSamePadding (inputs are
    post-ReLU, >= 0, and holes are exactly 0, so zeros never win over a valid value).
    """
    k, s = _triple(kernel_size, "kernel_size"), _triple(stride, "stride")
    pads = same_pads(x.shape[2:], k, s)
    out = max_pool3d(F.pad(x, pads) if any(pads) else x, k, s)
    if mask is None:
        return out, None
    new_mask = max_pool3d(F.pad(mask.to(x.dtype), pads) if any(pads) else mask.to(x.dtype), k, s)
    return out, new_mask


def max_pool3d(x: torch.Tensor, kernel: Sequence[int], stride: Sequence[int]) -> torch.Tensor:
    """F.max_pool3d(x, kernel, stride) without padding.  Where no gradient is needed it runs as
    one strided maximum per axis and tap: the same values (a maximum is exact), several times
    faster on CPU than the 3D kernel, whose index bookkeeping was the largest single cost of
    a scoring forward.  With a gradient, F.max_pool3d: `torch.maximum` splits the gradient of
    tied inputs (common after ReLU), the pooling kernel gives it to one."""
    if torch.is_grad_enabled() and x.requires_grad:
        return F.max_pool3d(x, kernel, stride)
    for dim, k, s in zip((2, 3, 4), kernel, stride):
        n_out = (x.shape[dim] - k) // s + 1
        taps = [x.narrow(dim, j, (n_out - 1) * s + 1) for j in range(k)]
        if s > 1:
            taps = [t[(slice(None),) * dim + (slice(None, None, s),)] for t in taps]
        out = taps[0]
        for t in taps[1:]:
            out = torch.maximum(out, t)
        x = out
    return x


class PartialConv2d(nn.Module):
    """`nn.Conv2d` (symmetric int padding, `groups`) plus a one-channel mask:
    forward(x (N,C,H,W), mask (N,1,H,W) or None) -> (out, new_mask).

    The same formula and `border` modes as PartialConv3d; the ratio does not depend on
    `groups` (the mask has one channel shared by every group), so depthwise convs work
    unchanged.  mask None = all ones, the plain-conv fast path (except border "zeros").
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 padding: int = 0, groups: int = 1, bias: bool = True, border: str = "ones") -> None:
        super().__init__()
        if border not in BORDERS:
            raise ValueError(f"PartialConv2d border must be one of {BORDERS}, got {border!r}")
        self.in_channels, self.out_channels, self.groups = in_channels, out_channels, groups
        self.kernel_size, self.stride, self.padding, self.border = int(kernel_size), int(stride), int(padding), border
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, self.kernel_size, self.kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.register_buffer("_ones", torch.ones(1, 1, self.kernel_size, self.kernel_size), persistent=False)
        self.k_area = float(self.kernel_size ** 2)
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            bound = 1 / math.sqrt(self.weight[0].numel())
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, groups={self.groups}, bias={self.bias is not None}, border={self.border!r}")

    def _conv(self, x: torch.Tensor, bias: Optional[torch.Tensor]) -> torch.Tensor:
        return F.conv2d(x, self.weight, bias, self.stride, self.padding, 1, self.groups)

    def forward(self, x: torch.Tensor, mask: Optional[torch.Tensor]
                ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        if x.dim() != 4:
            raise ValueError(f"PartialConv2d expects x (N,C,H,W), got {tuple(x.shape)}")
        if mask is None and self.border == "zeros":
            mask = x.new_ones(x.shape[0], 1, *x.shape[2:])
        if mask is None:
            return self._conv(x, self.bias), None
        if mask.dim() != 4 or mask.shape[1] != 1 or mask.shape[0] != x.shape[0] or mask.shape[2:] != x.shape[2:]:
            raise ValueError(f"PartialConv2d expects x (N,C,H,W) and mask (N,1,H,W), "
                             f"got {tuple(x.shape)} and {tuple(mask.shape)}")
        p = self.padding
        with torch.no_grad(), torch.autocast(x.device.type, enabled=False):   # see PartialConv3d
            m32 = mask.float()
            if p and self.border == "replicate":
                mp = F.pad(m32, (p, p, p, p), mode="replicate")
            elif p:
                mp = F.pad(m32, (p, p, p, p), value=1.0 if self.border == "ones" else 0.0)
            else:
                mp = m32
            raw = F.conv2d(mp, self._ones.float(), stride=self.stride)
            new_mask = raw.clamp(0, 1)
            ratio = self.k_area / (raw + 1e-8) * new_mask
        out = self._conv(x * mask.to(x.dtype), None) * ratio.to(x.dtype)
        new_mask = new_mask.to(out.dtype)
        if self.bias is not None:
            out = (out + self.bias.view(1, -1, 1, 1).to(out.dtype)) * new_mask
        return out, new_mask
