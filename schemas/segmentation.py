"""`segmentation` artifact: per-sampled-frame label map in the canonical label space.

Zarr array, axis 0 = sampled frame index within the clip (same F as `frames`):
  LABEL_MAP  (F, Hs, Ws) uint8  index into labelspace.LABELS (IGNORE = 255 unused
             by the backends here); chunks (frames.WINDOW_CHUNK, Hs, Ws).
(Hs, Ws) is the perception size unless the stage's `output_size` param says otherwise.
Group attrs: ATTR_* below.
"""
from __future__ import annotations

SCHEMA_VERSION = "1"

LABEL_MAP = "label_map"

ATTR_SIZE = "size"                  # [Ws, Hs] of LABEL_MAP
ATTR_PERCEPTION_SIZE = "perception_size"  # [W, H] of the frames artifact (boxes' pixel frame)
ATTR_LABELS = "labels"              # labelspace.LABELS at write time
ATTR_BACKEND = "backend"            # sim | hf
ATTR_UNKNOWN_CLASSES = "unknown_classes"  # hf: model class names mapped to background
ATTR_MODEL = "model"                # hf: model class name / config name_or_path
