"""bench/bench_incremental_bound.py finds the dirty region by feeding the dirty indicator as a
partial-conv mask.  Its bound is only sound if every activation that a removal changes lies
inside that region: checked here against a real clean / removed forward pair."""
import importlib.util
import os

import pytest
import torch

from stages.driver_model.config import ModelConfig
from stages.driver_model.model import build_model
from stages.driver_model.partial_conv import PartialConv2d, PartialConv3d

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                     "bench", "bench_incremental_bound.py")


def _bench():
    spec = importlib.util.spec_from_file_location("bench_incremental_bound", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _outputs(backbone, run):
    seen = {}
    hooks = [m.register_forward_hook(lambda mod, i, o, n=n: seen.__setitem__(n, o[0].detach()))
             for n, m in backbone.named_modules() if isinstance(m, (PartialConv2d, PartialConv3d))]
    with torch.no_grad():
        run()
    for h in hooks:
        h.remove()
    return seen


@pytest.mark.parametrize("name,overrides", [("tiny", {"input_size": 64, "frames": 8}),
                                            ("mobile", {"input_size": 64, "frames": 3})])
@pytest.mark.parametrize("border", ["ones", "replicate"])
def test_every_changed_activation_is_inside_the_dirty_region(name, overrides, border):
    bench = _bench()
    torch.manual_seed(0)
    model = build_model(ModelConfig.named(name, border=border, **overrides)).eval()
    s, t = model.config.input_size, model.config.frames
    x = torch.rand(1, 3, t, s, s) * 2 - 1
    hole = torch.zeros(1, t, s, s)
    hole[:, 1:, 40:52, 3:13] = 1.0          # at the frame border, absent in frame 0
    keep = 1.0 - hole
    mobile = model.config.backbone == "mobilenet_v2"

    def forward(inputs, mask):
        if mobile:
            return lambda: model.backbone.forward_frames(inputs.permute(0, 2, 1, 3, 4).reshape(-1, 3, s, s),
                                                         mask.reshape(-1, 1, s, s))
        return lambda: model.backbone(inputs, mask[:, None], allow_fast=False)

    clean = _outputs(model.backbone, forward(x, torch.ones_like(keep)))
    removed = _outputs(model.backbone, forward(x * keep[:, None], keep))
    geometry = build_model(ModelConfig.named(name, border="zeros", **overrides)).eval()
    macs = {n: 1.0 for n, m in geometry.backbone.named_modules() if isinstance(m, (PartialConv2d, PartialConv3d))}
    counter = bench.DirtyCounter(geometry.backbone, macs, keep_masks=True)
    with torch.no_grad():
        if mobile:
            geometry.backbone.forward_frames(torch.zeros(t, 3, s, s), hole.reshape(-1, 1, s, s))
        else:
            geometry.backbone(torch.zeros(1, 3, t, s, s), hole[:, None], allow_fast=False)
    assert set(counter.masks) == set(clean)
    changed_somewhere = 0
    for layer, out in clean.items():
        changed = (out - removed[layer]).abs().amax(dim=1, keepdim=True) > 1e-6   # any channel
        dirty = counter.masks[layer]
        assert changed.shape == dirty.shape, layer
        assert not (changed & ~dirty).any(), f"{layer}: a changed cell outside the dirty region"
        changed_somewhere += int(changed.any())
    assert changed_somewhere > len(clean) // 2   # not vacuous: the removal changes most layers
    assert 0 < counter.dirty < counter.full  # and the region is a part of the map, not all of it
