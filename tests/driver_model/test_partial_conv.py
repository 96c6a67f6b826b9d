"""PartialConv3d against nn.Conv3d, a slow loop reference and the docs/MODEL.md vectors."""
from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from stages.driver_model.partial_conv import PartialConv3d, masked_max_pool3d, max_pool3d, same_pads


def paired(cin, cout, k, stride, padding, bias=True, border="ones", seed=0):
    torch.manual_seed(seed)
    pc = PartialConv3d(cin, cout, k, stride, padding, bias=bias, border=border)
    ref = nn.Conv3d(cin, cout, k, stride, padding, bias=bias)
    with torch.no_grad():
        ref.weight.copy_(pc.weight)
        if bias:
            ref.bias.copy_(pc.bias)
    return pc, ref


@pytest.mark.parametrize("k,stride,padding", [((3, 3, 3), 1, 1), ((7, 7, 7), (2, 2, 2), 3),
                                              ((1, 3, 3), (1, 2, 2), (0, 1, 1)), ((1, 1, 1), 1, 0)])
@pytest.mark.parametrize("border", ["ones", "replicate"])
def test_all_ones_mask_equals_conv3d(k, stride, padding, border):
    pc, ref = paired(3, 5, k, stride, padding, border=border)
    x = torch.randn(2, 3, 6, 17, 16)
    out, new_mask = pc(x, torch.ones(2, 1, 6, 17, 16))
    want = ref(x)
    assert out.shape == want.shape
    assert torch.allclose(out, want, rtol=0, atol=2e-6), (out - want).abs().max()
    assert torch.equal(new_mask, torch.ones_like(new_mask))
    fast, none_mask = pc(x, None)                    # mask None = all ones, the fast path
    assert none_mask is None and torch.allclose(fast, out, rtol=0, atol=2e-6)


def test_same_padding_matches_tf_same():
    pc, ref = paired(2, 3, (7, 7, 7), (2, 2, 2), 0, bias=False)
    pc.padding = "same"
    x = torch.randn(1, 2, 9, 15, 16)
    out, _ = pc(x, torch.ones(1, 1, 9, 15, 16))
    assert out.shape[2:] == (5, 8, 8)                        # ceil(in / stride)
    pads = same_pads(x.shape[2:], (7, 7, 7), (2, 2, 2))
    assert pads == (2, 3, 3, 3, 3, 3)                         # (w lo/hi, h lo/hi, t lo/hi)
    assert torch.allclose(out, ref(F.pad(x, pads)), rtol=0, atol=2e-6)


def test_zeros_border_known_ratios():
    """2D analogue (kernel 1x3x3, pad 0x1x1), all-ones mask: ratio 1 / 1.5 / 2.25."""
    pc = PartialConv3d(1, 1, (1, 3, 3), 1, (0, 1, 1), bias=False, border="zeros")
    with torch.no_grad():
        pc.weight.fill_(1.0)
    x = torch.ones(1, 1, 1, 5, 6)
    out, new_mask = pc(x, torch.ones(1, 1, 1, 5, 6))
    plain = F.conv3d(x, pc.weight, padding=(0, 1, 1))        # 9 inside, 6 edges, 4 corners
    ratio = (out / plain)[0, 0, 0]
    edge = torch.tensor([2.25, 1.5, 1.5, 1.5, 1.5, 2.25])
    inner = torch.tensor([1.5, 1, 1, 1, 1, 1.5])
    want = torch.stack([edge, inner, inner, inner, edge])
    assert torch.allclose(ratio, want, atol=1e-6)
    assert torch.equal(new_mask, torch.ones_like(new_mask))
    none_out, _ = pc(x, None)                        # None is materialised for "zeros"
    assert torch.equal(none_out, out)
    # and with "ones" the same layer is a plain conv: ratio 1 everywhere
    pc.border = "ones"
    out1, _ = pc(x, torch.ones(1, 1, 1, 5, 6))
    assert torch.allclose(out1, plain, atol=1e-6)


def slow_reference(pc: PartialConv3d, x, mask):
    """Loop over output voxels, applying the docs/MODEL.md formula literally."""
    pt, ph, pw = pc.padding
    kt, kh, kw = pc.kernel_size
    st, sh, sw = pc.stride
    xp = F.pad(x, (pw, pw, ph, ph, pt, pt))
    if pc.border == "replicate":     # clamp indices into the mask = edge replication
        ti = torch.arange(-pt, mask.shape[2] + pt).clamp(0, mask.shape[2] - 1)
        hi = torch.arange(-ph, mask.shape[3] + ph).clamp(0, mask.shape[3] - 1)
        wi = torch.arange(-pw, mask.shape[4] + pw).clamp(0, mask.shape[4] - 1)
        mp = mask[:, :, ti][:, :, :, hi][..., wi]
    else:
        mp = F.pad(mask, (pw, pw, ph, ph, pt, pt), value=1.0 if pc.border == "ones" else 0.0)
    b, c, t, h, w = xp.shape
    ot, oh, ow = (t - kt) // st + 1, (h - kh) // sh + 1, (w - kw) // sw + 1
    out = torch.zeros(b, pc.out_channels, ot, oh, ow, dtype=torch.float64)
    new = torch.zeros(b, 1, ot, oh, ow, dtype=torch.float64)
    wgt = pc.weight.detach().double()
    bias = pc.bias.detach().double()
    for i, j, l in itertools.product(range(ot), range(oh), range(ow)):
        xs = xp[:, :, i * st:i * st + kt, j * sh:j * sh + kh, l * sw:l * sw + kw].double()
        ms = mp[:, :, i * st:i * st + kt, j * sh:j * sh + kh, l * sw:l * sw + kw].double()
        raw = ms.sum(dim=(1, 2, 3, 4))                                   # (B,)
        upd = raw.clamp(0, 1)
        ratio = kt * kh * kw / (raw + 1e-8) * upd
        conv = torch.einsum("bcxyz,ocxyz->bo", xs * ms, wgt) + bias       # conv(X*M) with bias
        out[:, :, i, j, l] = ((conv - bias) * ratio[:, None] + bias) * upd[:, None]
        new[:, 0, i, j, l] = upd
    return out.float(), new.float()


@pytest.mark.parametrize("border", ["ones", "zeros", "replicate"])
def test_random_mask_matches_slow_reference(border):
    pc, _ = paired(2, 3, (3, 3, 3), (1, 2, 2), 1, border=border, seed=3)
    x = torch.randn(2, 2, 4, 7, 6)
    mask = (torch.rand(2, 1, 4, 7, 6) < 0.6).float()
    mask[0, :, :, 1:6, 1:5] = 0                                         # a big hole
    out, new = pc(x, mask)
    want, want_new = slow_reference(pc, x, mask)
    assert torch.allclose(out, want, atol=1e-5)
    assert torch.equal(new, want_new)


@pytest.mark.parametrize("border", ["ones", "zeros"])
def test_window_inside_hole_outputs_zero_even_with_bias(border):
    pc, _ = paired(2, 4, (3, 3, 3), 1, 1, bias=True, border=border)
    with torch.no_grad():
        pc.bias.fill_(5.0)
    x = torch.randn(1, 2, 7, 9, 9)
    mask = torch.ones(1, 1, 7, 9, 9)
    mask[..., 1:6, 2:7, 2:7] = 0          # hole of 5x5x5: its 3x3x3 core sees no valid voxel
    out, new = pc(x, mask)
    core = (slice(None), slice(None), slice(2, 5), slice(3, 6), slice(3, 6))
    assert torch.equal(out[core], torch.zeros_like(out[core]))
    assert torch.equal(new[core], torch.zeros_like(new[core]))
    # the rim of the hole sees valid voxels: updated mask 1 there, bias present
    assert new[0, 0, 1, 2, 2] == 1 and (out[0, :, 0, 0, 0] != 0).all()


def test_replicate_keeps_a_border_hole():
    mask = torch.ones(1, 1, 1, 6, 6)
    mask[..., :, :3] = 0                              # hole touching the left border
    for border, want_col0 in (("ones", 1.0), ("zeros", 0.0), ("replicate", 0.0)):
        pc = PartialConv3d(1, 1, (1, 3, 3), 1, (0, 1, 1), border=border)
        _, new = pc(torch.randn(1, 1, 1, 6, 6), mask)
        assert new[..., 0].eq(want_col0).all(), border


def test_mask_update_grows_valid_region():
    pc = PartialConv3d(1, 1, (3, 3, 3), 1, 1, border="zeros")
    mask = torch.zeros(1, 1, 5, 5, 5)
    mask[0, 0, 2, 2, 2] = 1
    _, new = pc(torch.randn(1, 1, 5, 5, 5), mask)
    want = torch.zeros(1, 1, 5, 5, 5)
    want[0, 0, 1:4, 1:4, 1:4] = 1
    assert torch.equal(new, want)


def test_gradients_flow_and_holes_get_none():
    pc, _ = paired(2, 3, (3, 3, 3), 1, 1)
    x = torch.randn(1, 2, 5, 8, 8, requires_grad=True)
    mask = torch.ones(1, 1, 5, 8, 8)
    mask[..., 3:7, 3:7] = 0
    out, _ = pc(x, mask)
    out.square().sum().backward()
    assert pc.weight.grad is not None and pc.weight.grad.abs().sum() > 0
    assert pc.bias.grad.abs().sum() > 0
    assert x.grad[..., :3, :3].abs().sum() > 0
    assert torch.equal(x.grad[..., 3:7, 3:7], torch.zeros_like(x.grad[..., 3:7, 3:7]))


def test_no_stale_ratio_between_calls():
    pc, _ = paired(2, 3, (3, 3, 3), 1, 1, border="zeros")
    x = torch.randn(1, 2, 4, 8, 8)
    m1 = torch.ones(1, 1, 4, 8, 8)
    m2 = m1.clone()
    m2[..., 2:5, 2:5] = 0
    a, _ = pc(x, m1)
    b, _ = pc(x, m2)
    assert not torch.allclose(a, b)
    # a different shape after that, then the first call again: identical to a fresh run
    pc(torch.randn(2, 2, 3, 5, 7), torch.ones(2, 1, 3, 5, 7))
    a2, _ = pc(x, m1)
    assert torch.equal(a, a2)


def test_masked_max_pool_pools_the_mask():
    x = torch.rand(1, 2, 4, 8, 8)
    m = torch.zeros(1, 1, 4, 8, 8)
    m[..., 0, 0] = 1
    y, ym = masked_max_pool3d(x * m, m, (1, 3, 3), (1, 2, 2))
    assert y.shape == (1, 2, 4, 4, 4) and ym.shape == (1, 1, 4, 4, 4)
    assert ym[..., 0, 0].eq(1).all() and ym.sum() == 4


@pytest.mark.parametrize("kernel,stride", [((3, 3, 3), (1, 1, 1)), ((1, 3, 3), (1, 2, 2)), ((3, 3, 3), (2, 2, 2)),
                                           ((2, 2, 2), (2, 2, 2))])
def test_max_pool_without_gradient_gives_the_pooling_kernels_values(kernel, stride):
    g = torch.Generator().manual_seed(3)
    x = torch.relu(torch.randn(2, 5, 7, 9, 11, generator=g))      # many tied zeros, like after ReLU
    x[0, 1, 2, 3, 4] = float("nan")
    with torch.no_grad():
        got = max_pool3d(x, kernel, stride)
    want = F.max_pool3d(x, kernel, stride)
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True)
    # with a gradient the pooling kernel runs: all of a window's gradient goes to one input
    xg = x.nan_to_num(0.0).requires_grad_(True)
    max_pool3d(xg, kernel, stride).sum().backward()
    ref = xg.detach().clone().requires_grad_(True)
    F.max_pool3d(ref, kernel, stride).sum().backward()
    torch.testing.assert_close(xg.grad, ref.grad, rtol=0, atol=0)


def test_bad_arguments_are_clear():
    with pytest.raises(ValueError, match="border"):
        PartialConv3d(1, 1, 3, border="reflect")
    pc = PartialConv3d(1, 1, 3)
    with pytest.raises(ValueError, match="mask"):
        pc(torch.randn(1, 1, 4, 4, 4), torch.ones(1, 2, 4, 4, 4))


def test_half_precision_hole_is_zero_not_nan():
    """float16 (as under CUDA autocast): an empty window must give 0, not inf * 0."""
    pc, _ = paired(2, 3, (3, 3, 3), 1, 1, bias=True, border="zeros")
    x = torch.randn(1, 2, 5, 8, 8)
    mask = torch.ones(1, 1, 5, 8, 8)
    mask[..., 1:4, 2:7, 2:7] = 0
    want, want_mask = pc(x, mask)
    half = pc.to(torch.float16)
    out, new = half(x.half(), mask.half())
    assert out.dtype == torch.float16 and torch.isfinite(out).all()
    assert torch.equal(out[..., 2, 3:6, 3:6].float(), torch.zeros(1, 3, 3, 3))
    assert torch.equal(new.float(), want_mask)
    assert torch.allclose(out.float(), want, atol=0.02, rtol=0.01)
