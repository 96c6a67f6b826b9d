"""`depth` artifact: per-sampled-frame depth map.

Zarr array, axis 0 = sampled frame index within the clip (same F as `frames`):
  DEPTH  (F, Hd, Wd) float16; chunks (frames.WINDOW_CHUNK, Hd, Wd).
What the values are is said by two attrs:
  ATTR_KIND = KIND_METRIC    -> ATTR_QUANTITY = QUANTITY_DEPTH: camera z in metres
                                (sky / beyond range = ATTR_FAR_M)
  ATTR_KIND = KIND_RELATIVE  -> ATTR_QUANTITY = QUANTITY_INVERSE_DEPTH: relative inverse
                                depth (MiDaS-like, larger = nearer) with unknown scale
                                and shift; consumers normalise it (see stages/unproject.py)
Group attrs: ATTR_* below.
"""
from __future__ import annotations

SCHEMA_VERSION = "1"

DEPTH = "depth"

KIND_METRIC = "metric"
KIND_RELATIVE = "relative"
QUANTITY_DEPTH = "depth"
QUANTITY_INVERSE_DEPTH = "inverse_depth"

ATTR_KIND = "kind"                  # "metric" | "relative"
ATTR_QUANTITY = "quantity"          # "depth" | "inverse_depth"
ATTR_SIZE = "size"                  # [Wd, Hd] of DEPTH
ATTR_PERCEPTION_SIZE = "perception_size"
ATTR_BACKEND = "backend"            # sim | ground-plane | hf
ATTR_FAR_M = "far_m"                # metric depth written for sky / no ground
ATTR_CAMERA = "camera"              # camera used (K at ATTR_SIZE, height, pitch) or null
ATTR_FIT = "fit"                    # hf: summary of the scale/shift fit (frames fitted, median a, b)
