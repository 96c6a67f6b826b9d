"""Partial-conv I3D: shapes on both configs, plain-conv numerics with an all-ones mask,
holes stay holes, and the pytorch-i3d state-dict loader."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from stages.driver_model.i3d import I3DBackbone, I3DWeightsError, load_pytorch_i3d
from stages.driver_model.partial_conv import same_pads

# The public pytorch-i3d InceptionI3d layout, written out independently of i3d.py:
# (unit name, in channels, out channels, kernel) and inception blocks (name, in, widths).
PUBLIC_UNITS = [("Conv3d_1a_7x7", 3, 64, 7), ("Conv3d_2b_1x1", 64, 64, 1), ("Conv3d_2c_3x3", 64, 192, 3)]
PUBLIC_MIXED = [("Mixed_3b", 192, (64, 96, 128, 16, 32, 32)), ("Mixed_3c", 256, (128, 128, 192, 32, 96, 64)),
                ("Mixed_4b", 480, (192, 96, 208, 16, 48, 64)), ("Mixed_4c", 512, (160, 112, 224, 24, 64, 64)),
                ("Mixed_4d", 512, (128, 128, 256, 24, 64, 64)), ("Mixed_4e", 512, (112, 144, 288, 32, 64, 64)),
                ("Mixed_4f", 528, (256, 160, 320, 32, 128, 128)), ("Mixed_5b", 832, (256, 160, 320, 32, 128, 128)),
                ("Mixed_5c", 832, (384, 192, 384, 48, 128, 128))]


def public_state_dict(seed=0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}

    def unit(prefix, cin, cout, k):
        sd[f"{prefix}.conv3d.weight"] = torch.randn(cout, cin, k, k, k, generator=g) * 0.05
        sd[f"{prefix}.bn.weight"] = 1 + 0.1 * torch.randn(cout, generator=g)
        sd[f"{prefix}.bn.bias"] = 0.1 * torch.randn(cout, generator=g)
        sd[f"{prefix}.bn.running_mean"] = 0.1 * torch.randn(cout, generator=g)
        sd[f"{prefix}.bn.running_var"] = 1 + torch.rand(cout, generator=g)
        sd[f"{prefix}.bn.num_batches_tracked"] = torch.tensor(1000)

    for name, cin, cout, k in PUBLIC_UNITS:
        unit(name, cin, cout, k)
    for name, cin, (w0, w1a, w1b, w2a, w2b, w3) in PUBLIC_MIXED:
        unit(f"{name}.b0", cin, w0, 1)
        unit(f"{name}.b1a", cin, w1a, 1)
        unit(f"{name}.b1b", w1a, w1b, 3)
        unit(f"{name}.b2a", cin, w2a, 1)
        unit(f"{name}.b2b", w2a, w2b, 3)
        unit(f"{name}.b3b", cin, w3, 1)
    sd["logits.conv3d.weight"] = torch.randn(400, 1024, 1, 1, 1, generator=g)
    sd["logits.conv3d.bias"] = torch.randn(400, generator=g)
    return sd


def expected_shapes(t, size, stride):
    c = lambda n, s: math.ceil(n / s)  # noqa: E731  TF SAME
    t3, s3 = c(t, stride), c(c(c(size, 2), 2), 2)
    t5, s5 = c(c(t3, 2), 2), c(c(s3, 2), 2)
    return (t3, s3, s3), (t5, s5, s5)


@pytest.mark.parametrize("width,size,t,stride", [(1.0, 224, 4, 1), (0.25, 112, 20, 1), (0.25, 112, 20, 2)])
def test_feature_shapes(width, size, t, stride):
    net = I3DBackbone(width, stride).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 3, t, size, size), torch.ones(1, 1, t, size, size))
    (t3, h3, w3), (t5, h5, w5) = expected_shapes(t, size, stride)
    assert out["mixed_3c"].shape == (1, net.channels_3c, t3, h3, w3)
    assert out["mask_3c"].shape == (1, 1, t3, h3, w3)
    assert out["mixed_5c"].shape == (1, net.channels_5c, t5, h5, w5)
    assert out["mask_5c"].shape == (1, 1, t5, h5, w5)
    if width == 1.0:
        assert (net.channels_3c, net.channels_5c) == (480, 1024)
        assert (h3, w3) == (28, 28)                 # the paper's 28x28 stuff-mask grid


def plain_i3d(net: I3DBackbone, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Slow reference: the same weights through F.conv3d with TF SAME padding, no masks."""
    def unit(u, x):
        k, s = u.conv3d.kernel_size, u.conv3d.stride
        y = F.conv3d(F.pad(x, same_pads(x.shape[2:], k, s)), u.conv3d.weight, stride=s)
        return torch.relu(F.batch_norm(y, u.bn.running_mean, u.bn.running_var, u.bn.weight, u.bn.bias,
                                       False, 0.0, u.bn.eps))

    def pool(x, k, s):
        return F.max_pool3d(F.pad(x, same_pads(x.shape[2:], k, s)), k, s)

    def mixed(blk, x):
        return torch.cat([unit(blk.b0, x), unit(blk.b1b, unit(blk.b1a, x)), unit(blk.b2b, unit(blk.b2a, x)),
                          unit(blk.b3b, pool(x, (3, 3, 3), (1, 1, 1)))], 1)

    x = pool(unit(net.Conv3d_1a_7x7, x), (1, 3, 3), (1, 2, 2))
    x = pool(unit(net.Conv3d_2c_3x3, unit(net.Conv3d_2b_1x1, x)), (1, 3, 3), (1, 2, 2))
    x3 = mixed(net.Mixed_3c, mixed(net.Mixed_3b, x))
    x = pool(x3, (3, 3, 3), (2, 2, 2))
    for name in ("Mixed_4b", "Mixed_4c", "Mixed_4d", "Mixed_4e", "Mixed_4f"):
        x = mixed(getattr(net, name), x)
    x = pool(x, (2, 2, 2), (2, 2, 2))
    return x3, mixed(net.Mixed_5c, mixed(net.Mixed_5b, x))


def test_all_ones_mask_reproduces_plain_i3d():
    torch.manual_seed(0)
    net = I3DBackbone(0.25, temporal_stride=2).eval()
    for mod in net.modules():          # non-trivial BN statistics
        if isinstance(mod, torch.nn.BatchNorm3d):
            mod.running_mean.uniform_(-0.1, 0.1)
            mod.running_var.uniform_(0.5, 1.5)
    x = torch.rand(1, 3, 8, 64, 64) * 2 - 1
    ones = torch.ones(1, 1, 8, 64, 64)
    with torch.no_grad():
        x3, x5 = plain_i3d(net, x)
        for fast in (True, False):                   # the fast path and the masked path
            out = net(x, ones, allow_fast=fast)
            assert torch.allclose(out["mixed_3c"], x3, atol=1e-5)
            assert torch.allclose(out["mixed_5c"], x5, atol=1e-5)
            assert torch.equal(out["mask_3c"], torch.ones_like(out["mask_3c"]))


@pytest.mark.parametrize("border", ["ones", "replicate"])
def test_hole_survives_to_mixed_3c(border):
    """A 80 px hole (10 Mixed_3c cells) keeps a zero core at Mixed_3c in the middle frames;
    with "ones" padding the first/last 6 frames are filled in from the temporal border
    (documented in partial_conv.py), with "replicate" every frame keeps its hole."""
    net = I3DBackbone(0.25, temporal_stride=1, border=border).eval()
    mask = torch.ones(1, 1, 20, 112, 112)
    mask[..., 16:96, 16:96] = 0
    with torch.no_grad():
        out = net(torch.rand(1, 3, 20, 112, 112) * 2 - 1, mask)
    m3, x3 = out["mask_3c"][0, 0], out["mixed_3c"][0]
    core = (slice(None), slice(6, 8), slice(6, 8))
    assert m3[6:14][core].eq(0).all()
    assert x3[:, 6:14][(slice(None),) + core].eq(0).all()          # exactly zero features
    assert m3[:, 0, 0].eq(1).all() and x3[:, :, 0, 0].abs().sum() > 0
    edge_frames = m3[[0, 19]][core]
    assert edge_frames.eq(1).all() if border == "ones" else edge_frames.eq(0).all()


def test_loader_reads_public_layout(tmp_path):
    sd = public_state_dict()
    path = tmp_path / "rgb_imagenet.pt"
    torch.save(sd, path)
    net = I3DBackbone(1.0)
    ignored = load_pytorch_i3d(net, path)
    assert ignored == ["logits.conv3d.bias", "logits.conv3d.weight"]
    own = net.state_dict()
    for k, v in sd.items():
        if not k.startswith("logits.") and not k.endswith("num_batches_tracked"):
            assert torch.equal(own[k], v), k
    # DataParallel prefix and no num_batches_tracked (older files) are accepted too
    torch.save({"module." + k: v for k, v in sd.items() if "num_batches" not in k}, path)
    load_pytorch_i3d(I3DBackbone(1.0), path)


def test_loader_errors_name_the_file_and_keys(tmp_path):
    sd = public_state_dict()
    path = tmp_path / "bad.pt"
    broken = dict(sd)
    del broken["Mixed_4d.b1b.conv3d.weight"]
    broken["Mixed_5c.b0.bn.bias"] = torch.zeros(3)
    broken["extra.weight"] = torch.zeros(1)
    torch.save(broken, path)
    with pytest.raises(I3DWeightsError) as e:
        load_pytorch_i3d(I3DBackbone(1.0), path)
    msg = str(e.value)
    assert str(path) in msg and "Mixed_4d.b1b.conv3d.weight" in msg
    assert "Mixed_5c.b0.bn.bias" in msg and "extra.weight" in msg
    torch.save(sd, path)
    with pytest.raises(I3DWeightsError, match="width 0.25"):
        load_pytorch_i3d(I3DBackbone(0.25), path)
    path.write_bytes(b"not a torch file")
    with pytest.raises(I3DWeightsError, match="weights_only"):
        load_pytorch_i3d(I3DBackbone(1.0), path)
    with pytest.raises(I3DWeightsError, match="does not exist"):
        load_pytorch_i3d(I3DBackbone(1.0), tmp_path / "missing.pt")
