"""The driver behavior model (paper §4-5): partial-conv I3D, Ego-Thing/Ego-Stuff graphs,
TRN head, interventions and checkpoints.  See each module's docstring."""
from .batch import WindowBatch
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import VARIANTS, ModelConfig, ModelConfigError
from .i3d import I3DBackbone, I3DWeightsError, load_pytorch_i3d
from .intervention import intervention_batch, remove_tracklet, window_track_ids
from .model import BatchShapeError, DriverModel, ModelOutput, build_model
from .partial_conv import PartialConv3d

__all__ = [
    "WindowBatch", "ModelConfig", "ModelConfigError", "VARIANTS", "PartialConv3d",
    "I3DBackbone", "I3DWeightsError", "load_pytorch_i3d", "DriverModel", "ModelOutput",
    "BatchShapeError", "build_model", "remove_tracklet", "intervention_batch",
    "window_track_ids", "save_checkpoint", "load_checkpoint", "CheckpointError",
]
