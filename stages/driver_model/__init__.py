"""The driver behavior model (paper §4-5): partial-conv I3D or per-frame MobileNetV2,
Ego-Thing/Ego-Stuff graphs, TRN head, interventions and checkpoints.  See each module's
docstring.

Names are resolved lazily (PEP 562), so `stages.driver_model.config` and
`stages.driver_model.pretrained_files` can be read while a stage is planned without
importing torch."""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "WindowBatch": "batch", "CheckpointError": "checkpoint", "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint", "VARIANTS": "config", "ModelConfig": "config",
    "ModelConfigError": "config", "I3DBackbone": "i3d", "I3DWeightsError": "i3d",
    "load_pytorch_i3d": "i3d", "MobileNetV2Backbone": "mobilenet", "load_mobilenet_v2": "mobilenet",
    "intervention_batch": "intervention", "remove_tracklet": "intervention",
    "window_track_ids": "intervention", "BatchShapeError": "model", "DriverModel": "model",
    "ModelOutput": "model", "build_model": "model", "PartialConv3d": "partial_conv",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value
