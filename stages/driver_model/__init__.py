"""The driver behavior model (paper §4-5): partial-conv I3D, Ego-Thing/Ego-Stuff graphs,
TRN head, interventions and checkpoints.  See each module's docstring."""
import importlib

# name -> submodule: resolved on first use (PEP 562), so that declaring a stage that names
# this package's modules (fingerprints, `pipeline status`) never imports torch
_EXPORTS = {
    "WindowBatch": "batch", "CheckpointError": "checkpoint", "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint", "VARIANTS": "config", "ModelConfig": "config",
    "ModelConfigError": "config", "I3DBackbone": "i3d", "I3DWeightsError": "i3d",
    "load_pytorch_i3d": "i3d", "intervention_batch": "intervention", "remove_tracklet": "intervention",
    "window_track_ids": "intervention", "BatchShapeError": "model", "DriverModel": "model",
    "ModelOutput": "model", "build_model": "model", "PartialConv3d": "partial_conv",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
