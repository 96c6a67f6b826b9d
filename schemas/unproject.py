"""`unproject` artifact: 3D positions of Things and the ego, Ego-Stuff masks and distances.

Coordinates are camera coordinates (x right, y down, z forward; see
stages/perception/camera.py) in metres when the depth is metric and in
relative units otherwise (ATTR_DEPTH_KIND).

THINGS_TABLE (Parquet), one row per row of the tracks table:
  frame int32 (sampled idx), track_id int64, class_id int8, score float32,
  u, v float32 (perception px of the unprojected pixel: the box centre),
  depth float32 (depth used, after relative normalisation), x, y, z float32,
  valid bool (depth finite and > 0; x, y, z are NaN otherwise)

Zarr arrays, axis 0 = sampled frame index (same F as `frames`):
  EGO_POS        (F, 3) float32        unprojected middle-bottom pixel
  STUFF_MASK     (F, S, 28, 28) uint8  per labelspace.STUFF_CLASSES, frame-wide grid
  STUFF_PRESENT  (F, S) uint8          any cell set
  STUFF_DIST     (F, S) float32        min 3D distance of mask cells to EGO_POS (inf if absent)
Group attrs: ATTR_* below.
"""
from __future__ import annotations

import pyarrow as pa

from schemas import common as CM

SCHEMA_VERSION = "1"

THINGS_TABLE = "things"
COL_FRAME = CM.COL_FRAME
COL_TRACK_ID = CM.COL_TRACK_ID
COL_CLASS_ID = "class_id"
COL_SCORE = "score"
COL_U = "u"
COL_V = "v"
COL_DEPTH = "depth"
COL_X = "x"
COL_Y = "y"
COL_Z = "z"
POS_COLUMNS = (COL_X, COL_Y, COL_Z)
COL_VALID = "valid"

THINGS_SCHEMA = pa.schema(
    [
        (COL_FRAME, pa.int32()),
        (COL_TRACK_ID, pa.int64()),
        (COL_CLASS_ID, pa.int8()),
        (COL_SCORE, pa.float32()),
        (COL_U, pa.float32()),
        (COL_V, pa.float32()),
        (COL_DEPTH, pa.float32()),
        (COL_X, pa.float32()),
        (COL_Y, pa.float32()),
        (COL_Z, pa.float32()),
        (COL_VALID, pa.bool_()),
    ]
)

EGO_POS = "ego_pos"
STUFF_MASK = "stuff_mask"
STUFF_PRESENT = "stuff_present"
STUFF_DIST = "stuff_dist"
MASK_SIZE = 28

ATTR_DEPTH_KIND = "depth_kind"          # depth artifact's kind: metric | relative
ATTR_POSITION = "position"              # center | median | bottom (resolved, never "auto")
ATTR_CAMERA = "camera"                  # camera at the map size used (K, size, height, pitch)
ATTR_MAP_SIZE = "map_size"              # [W, H] at which depth and labels were read
ATTR_PERCEPTION_SIZE = "perception_size"
ATTR_STUFF_CLASSES = "stuff_classes"
ATTR_RELATIVE_UNIT = "relative_unit"    # how relative depth was normalised (text)
