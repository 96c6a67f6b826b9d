"""`graphs` artifact: per-sampled-frame Ego-Thing and Ego-Stuff graph inputs.

Zarr arrays, axis 0 = sampled frame index within the clip (same F as `frames`).
Node slot 0 is the ego (box = the whole frame, track id EGO_TRACK_ID); slots
1..K hold the top-K Thing detections of that frame by score; empty slots have
track id EMPTY_TRACK_ID and valid = 0.

  NODE_TRACK_ID   (F, K+1) int64
  NODE_VALID      (F, K+1) uint8
  NODE_CLASS      (F, K+1) int8     thing class index (labelspace.THING_CLASSES), -1 ego/empty
  NODE_SCORE      (F, K+1) float32
  NODE_BOX        (F, K+1, 4) float32  xyxy at model size (224 px)
  NODE_POS        (F, K+1, 3) float32  3D position in camera coords (m if metric)
  THING_ADJ       (F, K+1, K+1) uint8  spatial indicator 1[||p_i - p_j|| <= mu_thing]
  STUFF_MASK      (F, S, 28, 28) uint8 per Stuff class (labelspace.STUFF_CLASSES)
  STUFF_PRESENT   (F, S) uint8
  STUFF_DIST      (F, S) float32       min 3D distance of mask pixels to ego (inf if absent)
  STUFF_ADJ       (F, S) uint8         1[STUFF_DIST <= mu_stuff]
  NODE_OBJECT_ID  (F, K+1) int64       object of each node (ego EGO_TRACK_ID, empty EMPTY_TRACK_ID)
  OBJECT_ID       (F, M) int64         object of every tracked box of the frame, EMPTY_TRACK_ID padded
  OBJECT_TRACK_ID (F, M) int64         the tracklet (fragment) each of those boxes belongs to
  OBJECT_BOX      (F, M, 4) float32    xyxy at model size; M = most boxes in one frame of the clip (>= 1)
Group attrs: ATTR_* below.

Objects: the unit of an intervention.  An object is one or more tracklets (its
fragments); removing it removes, in every frame of the window, every box of every
fragment (OBJECT_BOX where OBJECT_ID matches, so also the frames in which it is not
among the top-K nodes) and every valid node whose NODE_OBJECT_ID matches.  The
object ids are the tracks table's ``object_id`` (offline stitching, schemas/tracks.py);
with stitching off each tracklet is its own object (OBJECT_ID = OBJECT_TRACK_ID).
risk_scores rows are per object (its id in ``track_id``, its fragments in the window
in ``fragments``).
"""
from __future__ import annotations

SCHEMA_VERSION = "3"   # 2: object arrays; 3: object ids from stitched tracks

NODE_TRACK_ID = "node_track_id"
NODE_VALID = "node_valid"
NODE_CLASS = "node_class"
NODE_SCORE = "node_score"
NODE_BOX = "node_box"
NODE_POS = "node_pos"
THING_ADJ = "thing_adj"
STUFF_MASK = "stuff_mask"
STUFF_PRESENT = "stuff_present"
STUFF_DIST = "stuff_dist"
STUFF_ADJ = "stuff_adj"
NODE_OBJECT_ID = "node_object_id"
OBJECT_ID = "object_id"
OBJECT_TRACK_ID = "object_track_id"
OBJECT_BOX = "object_box"

EGO_TRACK_ID = -2
EMPTY_TRACK_ID = -1
MASK_SIZE = 28

ATTR_TOP_K = "top_k"
ATTR_MU_THING = "mu_thing"
ATTR_MU_STUFF = "mu_stuff"
ATTR_DEPTH_KIND = "depth_kind"      # "metric" or "relative"
ATTR_MODEL_SIZE = "model_size"      # [W, H]
ATTR_PERCEPTION_SIZE = "perception_size"
ATTR_STUFF_CLASSES = "stuff_classes"
