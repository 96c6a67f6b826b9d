"""SynthHDD ground truth: what ``ground_truth/<session_id>/`` holds.

Dense maps (semantic, depth, instance) are not stored: they are re-rendered
from the stored states by ``stages.synth.truth.SessionTruth.render``.  Every
table is Parquet written with fixed metadata (no timestamps) so that the same
seed gives byte-identical files.

Coordinates
  world:  x east, y north, z up (metres); flat ground z = 0.
  camera: OpenCV convention, x right, y down, z forward (metres).
  frame:  index of a frame in the session's video (0-based).  HDD's 30 fps
          "source frame" is the same thing for a 30 fps release; for other
          fps use ``camera/center/timestamps.csv`` (frame -> ms).

Files (all per session)
  CAMERA_FILE  json: K (3x3 at source size), width, height, camera_height_m,
               pitch_rad, fps, hfov_deg, cam_forward_m (camera ahead of the
               ego centre), lighting, world (WorldSpec fields, rebuilds the
               static scene)
  EGO_TABLE    one row per frame: EGO_COLUMNS (ego pose, CAN-like signals
               and the per-frame camera jitter actually used to render)
  AGENTS_TABLE one row per (frame, active agent): AGENT_COLUMNS.  x, y, z is
               the centre of the agent's 3D box in world coords, yaw its heading
               (rad, 0 = east), length/width/height its 3D extent.  ``appearance``
               indexes APPEARANCE_TABLE.
  APPEARANCE_TABLE one row per agent: instance_id, class, kind (behaviour:
               lead / cross / oncoming / parked / pedestrian ...), colour, parts
               (json list of boxes in the agent frame: label, colour, extent)
  LIGHTS_TABLE one row per (frame, signalized approach in range): intersection
               i, j, approach (N/E/S/W heading of the traffic it controls),
               state (green / yellow / red)
  ROUTE_TABLE  the ego's planned path (ROUTE_COLUMNS)
  CONSTRAINTS_TABLE one row per frame: what bound the ego's speed (kind:
               none / lead / crossing / light / sign / deviate, agent id or -1)
  COUNTERFACTUAL_TABLE see COUNTERFACTUAL_COLUMNS: for each Stop (or Deviate)
               event, sampled at ~3 fps, and each object visible at that frame:
               re-simulation of the ego without that object (other agents keep
               their trajectories: they do not react to the ego).
               ego_stops_without: the ego still stops/deviates within
               CF_TOLERANCE_S of that frame, within CF_SAME_PLACE_M of the factual
               ego position; causal = not ego_stops_without.
"""
from __future__ import annotations

SCHEMA_VERSION = "1"

CAMERA_FILE = "camera.json"
EGO_TABLE = "ego.parquet"
AGENTS_TABLE = "agents.parquet"
APPEARANCE_TABLE = "appearance.parquet"
LIGHTS_TABLE = "lights.parquet"
CONSTRAINTS_TABLE = "constraints.parquet"
COUNTERFACTUAL_TABLE = "counterfactual.parquet"
ROUTE_TABLE = "route.parquet"    # the ego's planned path: ROUTE_COLUMNS every ~1 m
SUCCESS_MARKER = "_SUCCESS"      # written last at the release root
SUMMARY_FILE = "synth_summary.json"  # release root: params + counts

# ego table
COL_FRAME = "frame"
COL_TIMESTAMP_MS = "timestamp_ms"
EGO_COLUMNS = (
    "frame", "timestamp_ms", "x", "y", "yaw", "speed_mps", "accel_mps2", "brake",
    "steering_rad", "yaw_rate_rps", "cam_pitch_rad", "cam_roll_rad", "cam_dz_m", "exposure",
)
# CAN-like table at general/can.parquet (hdd_layout.CAN_FILE)
CAN_COLUMNS = ("frame", "timestamp_ms", "speed_mps", "accel_mps2", "brake", "steering_rad",
               "yaw_rate_rps")

# agents table
AGENT_COLUMNS = (
    "frame", "instance_id", "class", "x", "y", "z", "yaw", "length", "width", "height",
    "speed_mps",
)
APPEARANCE_COLUMNS = ("instance_id", "class", "kind", "role", "parts")  # role: "risk" if designed causal

LIGHTS_COLUMNS = ("frame", "i", "j", "approach", "state")
# s: arc length (m); x, y: lane centre line (world m); offset: the factual leftward shift
# around parked vehicles (m); the ego centre is at (x, y) + offset * left normal
ROUTE_COLUMNS = ("s", "x", "y", "offset")
CONSTRAINT_COLUMNS = ("frame", "kind", "agent_id")

# boxes returned by SessionTruth.boxes
BOX_COLUMNS = (
    "instance_id", "class", "x1", "y1", "x2", "y2", "visible_fraction", "truncation",
    "depth_m", "x", "y", "z",
)

COUNTERFACTUAL_COLUMNS = (
    "event_id",            # int32, index of the Stop/Deviate event in the session
    "response",            # str: stop / deviate
    "frame",               # int64 video frame
    "timestamp_ms",        # int64
    "instance_id",         # int64
    "class",               # THING_CLASSES name
    "x1", "y1", "x2", "y2",  # float32 source px
    "visible_fraction",    # float32
    "is_risk",             # bool: this is the labelled risk object at this frame
    "ego_stops_without",   # bool
    "causal",              # bool (= not ego_stops_without)
)
CF_TOLERANCE_S = 0.5
CF_SAME_PLACE_M = 15.0  # a counterfactual stop farther than this from the factual ego is another stop
CF_SAMPLE_FPS = 3.0

# dense maps returned by SessionTruth.render
SEMANTIC = "semantic"   # (H, W) uint8 labelspace index
DEPTH = "depth"         # (H, W) float32 metres, camera z; sky = SKY_DEPTH_M
INSTANCE = "instance"   # (H, W) int32 instance id, 0 = none
SKY_DEPTH_M = 1000.0
