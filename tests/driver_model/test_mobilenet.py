"""Per-frame partial-conv MobileNetV2: the wheel's ImageNet weights load with every key
checked, features equal torchvision's MobileNetV2 forward of the same weights, holes stay
holes per frame, bad files are clear errors, and the driver model trains on top of it."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
import torchvision

from stages.driver_model import ModelConfig, build_model, remove_tracklet
from stages.driver_model.config import ModelConfigError
from stages.driver_model.mobilenet import MobileNetV2Backbone, load_mobilenet_v2
from stages.driver_model.pretrained_files import MobileNetWeightsError, wheel_weights_path
from stages.driver_model.partial_conv import PartialConv2d

IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def torchvision_keys(classic: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The classic layout renamed to torchvision's nested one, written out by hand:
    expansion-1 block conv.{0,1,3,4} -> conv.{0.0,0.1,1,2}; expanding blocks
    conv.{0,1,3,4,6,7} -> conv.{0.0,0.1,1.0,1.1,2,3}."""
    one = {"0": "0.0", "1": "0.1", "3": "1", "4": "2"}
    six = {"0": "0.0", "1": "0.1", "3": "1.0", "4": "1.1", "6": "2", "7": "3"}
    out = {}
    for k, v in classic.items():
        parts = k.split(".")
        if parts[0] == "features" and parts[2] == "conv":
            table = one if parts[1] == "1" else six
            parts = parts[:3] + table[parts[3]].split(".") + parts[4:]
        out[".".join(parts)] = v
    return out


@pytest.fixture(scope="module")
def wheel_state():
    return torch.load(wheel_weights_path(), map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def reference(wheel_state):
    net = torchvision.models.mobilenet_v2()
    missing, unexpected = net.load_state_dict(torchvision_keys(wheel_state), strict=False)
    assert unexpected == [] and sorted(missing) == ["classifier.1.bias", "classifier.1.weight"]
    return net.eval()


def test_wheel_file_is_the_imagenet_mobilenet_v2(wheel_state):
    backbone = MobileNetV2Backbone()
    load_mobilenet_v2(backbone)                            # every key and shape checked
    params = sum(v.numel() for k, v in wheel_state.items()
                 if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    assert params == 2_223_872                             # 2.26 M less the 1000-class head's
    assert sum(p.numel() for p in backbone.parameters()) == params
    for k, v in backbone.state_dict().items():
        if not k.endswith("num_batches_tracked"):
            assert torch.equal(v, wheel_state[k]), k


@pytest.mark.parametrize("roi_block", [6, 13])
def test_features_equal_torchvision_forward_of_the_same_weights(reference, roi_block):
    backbone = MobileNetV2Backbone(roi_block=roi_block).eval()
    load_mobilenet_v2(backbone)
    g = torch.Generator().manual_seed(0)
    video = torch.rand(2, 3, 3, 64, 64, generator=g) * 2 - 1          # (B, 3, T, S, S) in [-1, 1]
    frames = video.permute(0, 2, 1, 3, 4).reshape(6, 3, 64, 64)
    imagenet = ((frames + 1) / 2 - IMAGENET_MEAN) / IMAGENET_STD
    with torch.no_grad():
        want_roi = reference.features[:roi_block + 1](imagenet)
        want_top = reference.features(imagenet).mean(dim=(2, 3), keepdim=True)   # pooled per frame
        for allow_fast in (True, False):                               # plain path and all-ones masked path
            out = backbone(video, torch.ones(2, 1, 3, 64, 64), allow_fast=allow_fast)
            got_roi = out["mixed_3c"].permute(0, 2, 1, 3, 4).reshape(want_roi.shape)
            got_top = out["mixed_5c"].permute(0, 2, 1, 3, 4).reshape(want_top.shape)
            assert torch.allclose(got_roi, want_roi, atol=1e-4), (allow_fast, (got_roi - want_roi).abs().max())
            assert torch.allclose(got_top, want_top, atol=1e-4), (allow_fast, (got_top - want_top).abs().max())
            assert torch.equal(out["mask_3c"], torch.ones_like(out["mask_3c"]))


def test_pretrained_features_are_not_random(reference):
    """ImageNet features separate two textures that random init barely does (sanity that
    the weights are used, not only copied)."""
    pretrained = MobileNetV2Backbone().eval()
    load_mobilenet_v2(pretrained)
    torch.manual_seed(0)
    random_init = MobileNetV2Backbone().eval()
    ramp = torch.linspace(-1, 1, 64).view(1, 1, 1, 1, 64).expand(1, 3, 1, 64, 64)
    stripes = torch.sign(torch.sin(torch.arange(64.0) * 1.5)).view(1, 1, 1, 1, 64).expand(1, 3, 1, 64, 64)
    ones = torch.ones(1, 1, 1, 64, 64)

    def distance(net):
        with torch.no_grad():
            a = net(ramp, ones)["mixed_5c"].flatten()
            b = net(stripes, ones)["mixed_5c"].flatten()
        return 1 - F.cosine_similarity(a, b, dim=0).item()
    assert distance(pretrained) > 2 * distance(random_init)


def test_a_hole_stays_a_hole_in_its_own_frame_only():
    torch.manual_seed(0)
    backbone = MobileNetV2Backbone(roi_block=6).eval()
    x = torch.rand(1, 3, 4, 128, 128) * 2 - 1
    mask = torch.ones(1, 1, 4, 128, 128)
    mask[:, :, 1, 16:112, 16:112] = 0                       # a 96 px hole in frame 1
    with torch.no_grad():
        out = backbone(x, mask)
        plain = backbone(x, torch.ones_like(mask))
    m3 = out["mask_3c"][0, 0]                                # (T, 16, 16) at stride 8
    # the hole survives to block 6 in the centre; partial convs shrink it from its rim inwards
    assert m3[1, 7:9, 7:9].max() == 0 and m3[1, :2].min() == 1 and 0 < (m3[1] == 0).sum() < 12 * 12
    for t in (0, 2, 3):                                      # the other frames are untouched
        assert torch.equal(m3[t], torch.ones_like(m3[t]))
        assert torch.allclose(out["mixed_3c"][:, :, t], plain["mixed_3c"][:, :, t], atol=1e-5)
    assert torch.all(out["mixed_3c"][0, :, 1][:, m3[1] == 0] == 0)   # holes exactly 0
    # what the hole hid cannot reach the output: change the pixels under it, nothing moves
    x2 = x.clone()
    x2[:, :, 1, 16:112, 16:112] = 0.0
    with torch.no_grad():
        out2 = backbone(x2, mask)
    assert torch.allclose(out2["mixed_5c"], out["mixed_5c"], atol=1e-5)


@pytest.mark.parametrize("border", ["ones", "replicate", "zeros"])
def test_partial_conv2d_depthwise_matches_the_formula(border):
    """Hand formula on a depthwise 3x3 with a hole: out = conv(x*m) * 9 / valid, 0 where none."""
    torch.manual_seed(0)
    conv = PartialConv2d(4, 4, 3, 1, 1, groups=4, bias=False, border=border)
    x = torch.randn(1, 4, 6, 6)
    m = torch.ones(1, 1, 6, 6)
    m[..., 2:5, 2:5] = 0
    out, new_mask = conv(x, m)
    pad_value = {"ones": 1.0, "zeros": 0.0}.get(border)
    mp = F.pad(m, (1, 1, 1, 1), mode="replicate") if pad_value is None else F.pad(m, (1, 1, 1, 1), value=pad_value)
    valid = F.unfold(mp, 3).sum(1).view(1, 1, 6, 6)
    want = F.conv2d(x * m, conv.weight, padding=1, groups=4) * torch.where(valid > 0, 9 / valid.clamp_min(1), 0)
    assert torch.allclose(out, want, atol=1e-5)
    assert torch.equal(new_mask, (valid > 0).float())
    assert new_mask[0, 0, 3, 3] == 0                          # the centre of the 3x3 hole has no valid input


def test_wrong_weights_files_name_what_is_wrong(tmp_path, wheel_state):
    backbone = MobileNetV2Backbone()
    with pytest.raises(MobileNetWeightsError, match="does not exist"):
        load_mobilenet_v2(backbone, tmp_path / "absent.pt")
    bad = dict(wheel_state)
    del bad["features.3.conv.4.weight"]
    bad["features.18.0.weight"] = torch.zeros(1000, 320, 1, 1)
    bad["extra.weight"] = torch.zeros(1)
    path = tmp_path / "bad.pt"
    torch.save(bad, path)
    with pytest.raises(MobileNetWeightsError) as err:
        load_mobilenet_v2(backbone, path)
    msg = str(err.value)
    assert str(path) in msg
    assert "1 missing [features.3.conv.4.weight]" in msg
    assert "1 unexpected [extra.weight]" in msg
    assert "features.18.0.weight: file (1000, 320, 1, 1) vs model (1280, 320, 1, 1)" in msg
    wrapped = tmp_path / "wrapped.pt"                          # {"state_dict": ...} with a DataParallel prefix
    torch.save({"state_dict": {f"module.{k}": v for k, v in wheel_state.items()}}, wrapped)
    assert load_mobilenet_v2(backbone, wrapped) == wrapped
    assert torch.equal(backbone.state_dict()["features.18.0.weight"], wheel_state["features.18.0.weight"])
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(MobileNetWeightsError, match="weights_only=True"):
        load_mobilenet_v2(backbone, tmp_path / "junk.pt")


def test_config_rules():
    with pytest.raises(ModelConfigError, match="width"):
        ModelConfig.mobile(width=0.5)
    with pytest.raises(ModelConfigError, match="multiple of 32"):
        ModelConfig.mobile(input_size=168)
    with pytest.raises(ModelConfigError, match="roi_block"):
        ModelConfig.mobile(roi_block=19)
    with pytest.raises(ModelConfigError, match="backbone"):
        ModelConfig.mobile(backbone="resnet")


def test_frozen_backbone_gets_no_gradient_and_keeps_imagenet_statistics(make_batch):
    torch.manual_seed(0)
    cfg = ModelConfig.mobile(input_size=96)
    model = build_model(cfg)
    load_mobilenet_v2(model.backbone)
    before = {k: v.clone() for k, v in model.backbone.state_dict().items()}
    model.train()
    assert not model.backbone.training                       # BatchNorm stays in eval mode
    batch = remove_tracklet(make_batch(b=2, seed=1), torch.tensor([11, 13]))
    out = model(batch)
    loss = F.cross_entropy(out.response_logits, torch.tensor([0, 1])) + out.intention_logits.logsumexp(-1).mean()
    loss.backward()
    assert all(p.grad is None for p in model.backbone.parameters())
    trained = [p for p in model.head_parameters() if p.grad is not None]
    assert trained and all(torch.isfinite(p.grad).all() for p in trained)
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, before[k]), k                  # running stats did not move


@pytest.mark.parametrize("frozen", [True, False])
def test_split_and_shared_frames_equal_the_all_masked_forward(frozen):
    """An intervention batch (the clean window twice, once with a hole in some frames) on the
    fast path — clean frames plain and computed once, holed frames partial — equals running
    every frame through the partial convs."""
    torch.manual_seed(0)
    backbone = MobileNetV2Backbone(roi_block=13, frozen=frozen).eval()
    load_mobilenet_v2(backbone)
    clean = torch.rand(1, 3, 5, 64, 64) * 2 - 1
    x = clean.expand(3, -1, -1, -1, -1).clone()
    mask = torch.ones(3, 1, 5, 64, 64)
    mask[1, :, 1:4, 10:40, 20:50] = 0
    with torch.no_grad():
        fast = backbone(x, mask)
        slow = backbone(x, mask, allow_fast=False)
    for key in ("mixed_3c", "mask_3c", "mixed_5c", "mask_5c"):
        assert fast[key].shape == slow[key].shape
        assert torch.allclose(fast[key], slow[key], atol=1e-5), key
    assert (fast["mixed_5c"][1] - fast["mixed_5c"][0]).abs().max() > 0.1              # the hole mattered
    assert torch.allclose(fast["mixed_5c"][1][:, [0, 4]], fast["mixed_5c"][0][:, [0, 4]], atol=1e-5)


def test_pooled_top_layer_gives_the_masked_mean_over_all_cells():
    """What reads the top layer (the intention's 1x1 conv + masked mean) gets exactly the
    masked mean over every (frame, cell) from the per-frame means and valid shares."""
    torch.manual_seed(0)
    backbone = MobileNetV2Backbone(border="replicate").eval()     # a fully removed frame stays removed
    load_mobilenet_v2(backbone)
    x = torch.rand(1, 3, 4, 128, 128) * 2 - 1
    mask = torch.ones(1, 1, 4, 128, 128)
    mask[:, :, 1, 0:96, 0:96] = 0                            # a hole: by stride 32 the valid region covers it
    mask[:, :, 2] = 0                                         # a removed frame: no valid cell at all
    conv = torch.nn.Conv3d(1280, 7, kernel_size=1)
    with torch.no_grad():
        out = backbone(x, mask)
        frames = ((x[0].transpose(0, 1) + 1) / 2 - IMAGENET_MEAN) / IMAGENET_STD
        _, _, top, top_mask = backbone.forward_frames(frames, mask[0].transpose(0, 1))     # (T,1280,4,4)
        z = conv(top.transpose(0, 1)[None])                                               # (1,7,T,4,4)
        m = top_mask.transpose(0, 1)[None]
        want = (z * m).sum(dim=(2, 3, 4)) / m.sum(dim=(2, 3, 4))
        zp, mp = conv(out["mixed_5c"]), out["mask_5c"]
        got = (zp * mp).sum(dim=(2, 3, 4)) / mp.sum(dim=(2, 3, 4))
    assert mp.flatten().tolist() == [1.0, 1.0, 0.0, 1.0]
    assert torch.allclose(got, want, atol=1e-5)


def test_frame_cache_serves_repeated_frames_and_only_those():
    torch.manual_seed(0)
    backbone = MobileNetV2Backbone(frozen=True).eval()
    load_mobilenet_v2(backbone)
    x = torch.rand(1, 3, 6, 64, 64) * 2 - 1
    ones = torch.ones(1, 1, 6, 64, 64)
    first = backbone(x, ones)
    assert (backbone.cache_hits, backbone.cache_misses) == (0, 6)
    shifted = torch.cat([x[:, :, 1:], torch.rand(1, 3, 1, 64, 64) * 2 - 1], dim=2)   # the next window
    second = backbone(shifted, ones)
    assert (backbone.cache_hits, backbone.cache_misses) == (5, 7)
    assert torch.equal(second["mixed_3c"][:, :, :5], first["mixed_3c"][:, :, 1:])
    uncached = MobileNetV2Backbone(frozen=True).eval()
    load_mobilenet_v2(uncached)
    uncached.cache_bytes = 0
    with torch.no_grad():
        want = uncached(shifted, ones)
    assert torch.allclose(second["mixed_3c"], want["mixed_3c"], atol=1e-5)
    assert torch.allclose(second["mixed_5c"], want["mixed_5c"], atol=1e-5)
    assert len(uncached._cache) == 0
    load_mobilenet_v2(backbone)                                  # new weights: nothing stale is served
    assert len(backbone._cache) == 0
    trainable = MobileNetV2Backbone(frozen=False).train()
    trainable(x, ones)
    assert trainable.cache_misses == 0 and len(trainable._cache) == 0   # gradients needed: no cache


def test_a_frozen_i3d_backbone_also_keeps_its_statistics(make_batch):
    model = build_model(ModelConfig.tiny(freeze_backbone=True)).train()
    assert model.training and not model.backbone.training
    assert all(not p.requires_grad for p in model.backbone.parameters())
