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

from schemas import common as CM
from schemas import hdd_layout as HL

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

# CAMERA_FILE keys read by more than one module: those of the calibration file
CAMERA_K = HL.CALIBRATION_K
CAMERA_WIDTH = HL.CALIBRATION_WIDTH
CAMERA_HEIGHT = HL.CALIBRATION_HEIGHT

# ego table: one row per frame
COL_FRAME = CM.COL_FRAME                # int64 video frame
COL_TIMESTAMP_MS = CM.COL_TIMESTAMP_MS  # int64
COL_X = "x"                             # world m (ego centre; agents: box centre)
COL_Y = "y"
COL_YAW = "yaw"                         # rad, 0 = east
COL_SPEED_MPS = "speed_mps"
COL_ACCEL_MPS2 = "accel_mps2"
COL_BRAKE = "brake"                     # 0..1
COL_STEERING_RAD = "steering_rad"
COL_YAW_RATE_RPS = "yaw_rate_rps"
COL_CAM_PITCH_RAD = "cam_pitch_rad"     # the per-frame camera jitter used to render
COL_CAM_ROLL_RAD = "cam_roll_rad"
COL_CAM_DZ_M = "cam_dz_m"
COL_EXPOSURE = "exposure"
EGO_COLUMNS = (
    COL_FRAME, COL_TIMESTAMP_MS, COL_X, COL_Y, COL_YAW, COL_SPEED_MPS, COL_ACCEL_MPS2, COL_BRAKE,
    COL_STEERING_RAD, COL_YAW_RATE_RPS, COL_CAM_PITCH_RAD, COL_CAM_ROLL_RAD, COL_CAM_DZ_M, COL_EXPOSURE,
)
# CAN-like table at general/can.parquet (hdd_layout.CAN_FILE)
CAN_COLUMNS = (COL_FRAME, COL_TIMESTAMP_MS, COL_SPEED_MPS, COL_ACCEL_MPS2, COL_BRAKE, COL_STEERING_RAD,
               COL_YAW_RATE_RPS)

# agents table
COL_INSTANCE_ID = CM.COL_INSTANCE_ID
COL_CLASS = CM.COL_CLASS
COL_Z = "z"
COL_LENGTH = "length"  # the 3D box's extent (m)
COL_WIDTH = "width"
COL_HEIGHT = "height"
AGENT_COLUMNS = (
    COL_FRAME, COL_INSTANCE_ID, COL_CLASS, COL_X, COL_Y, COL_Z, COL_YAW, COL_LENGTH, COL_WIDTH, COL_HEIGHT,
    COL_SPEED_MPS,
)
COL_KIND = "kind"    # appearance: the agent's behaviour; constraints: what bound the ego's speed
COL_ROLE = "role"    # "risk" if designed causal
COL_PARTS = "parts"  # json
APPEARANCE_COLUMNS = (COL_INSTANCE_ID, COL_CLASS, COL_KIND, COL_ROLE, COL_PARTS)

COL_INTERSECTION_I = "i"
COL_INTERSECTION_J = "j"
COL_APPROACH = "approach"
COL_STATE = "state"
LIGHTS_COLUMNS = (COL_FRAME, COL_INTERSECTION_I, COL_INTERSECTION_J, COL_APPROACH, COL_STATE)
# s: arc length (m); x, y: lane centre line (world m); offset: the factual leftward shift
# around parked vehicles (m); the ego centre is at (x, y) + offset * left normal
COL_ARC_LENGTH = "s"
COL_OFFSET = "offset"
ROUTE_COLUMNS = (COL_ARC_LENGTH, COL_X, COL_Y, COL_OFFSET)
COL_AGENT_ID = "agent_id"  # -1: none
CONSTRAINT_COLUMNS = (COL_FRAME, COL_KIND, COL_AGENT_ID)

# boxes returned by SessionTruth.boxes
BOX = CM.BOX  # source px
COL_VISIBLE_FRACTION = "visible_fraction"
COL_TRUNCATION = "truncation"
COL_DEPTH_M = "depth_m"
BOX_COLUMNS = (
    COL_INSTANCE_ID,        # int64
    COL_CLASS,              # THING_CLASSES name, pandas' string dtype (also for a frame with no rows)
    *BOX, COL_VISIBLE_FRACTION, COL_TRUNCATION, COL_DEPTH_M, COL_X, COL_Y, COL_Z,  # float32
)

COL_EVENT_ID = "event_id"
COL_RESPONSE = "response"
COL_IS_RISK = "is_risk"
COL_EGO_STOPS_WITHOUT = "ego_stops_without"
COL_CAUSAL = "causal"
COUNTERFACTUAL_COLUMNS = (
    COL_EVENT_ID,           # int32, index of the Stop/Deviate event in the session
    COL_RESPONSE,           # str: stop / deviate
    COL_FRAME,              # int64 video frame
    COL_TIMESTAMP_MS,       # int64
    COL_INSTANCE_ID,        # int64
    COL_CLASS,              # THING_CLASSES name
    *BOX,                   # float32 source px
    COL_VISIBLE_FRACTION,   # float32
    COL_IS_RISK,            # bool: this is the labelled risk object at this frame
    COL_EGO_STOPS_WITHOUT,  # bool
    COL_CAUSAL,             # bool (= not ego_stops_without)
)
CF_TOLERANCE_S = 0.5
CF_SAME_PLACE_M = 15.0  # a counterfactual stop farther than this from the factual ego is another stop
CF_SAMPLE_FPS = 3.0

# rendered counterfactual windows (stages/synth/counterfactual_video.py): object k taken out of the world
CF_VIDEO_REMOVED = "removed"          # factual camera path, k not drawn
CF_VIDEO_RESIMULATED = "resimulated"  # ego re-simulated without k from the window's first frame
CF_VIDEO_KINDS = (CF_VIDEO_REMOVED, CF_VIDEO_RESIMULATED)

# A counterfactual release (stages/synth/counterfactual_release.py): one short session per
# (Test2 frame, object, kind) and one CF_FACTUAL per frame, each in the HDD layout of a release session under
# <root>/<cf session id>/ with its ground truth under <root>/ground_truth/<cf session id>/.
CF_FACTUAL = "factual"                    # the reference session of a frame: its window as filmed
CF_NO_OBJECT = -1                         # instance_id of a CF_FACTUAL row
CF_SPLIT = "counterfactual"               # the clips' split: no train / score / evaluate stage takes them
# the split of the rendered counterfactual windows of *train* sessions (no CF_FACTUAL references):
# only `train` takes them, and fits them where its params ask (stages/train.py counterfactual_windows)
CF_TRAIN_SPLIT = "counterfactual_train"
CF_WINDOWS_TABLE = "counterfactual_windows.parquet"   # release root: one row per counterfactual session
CF_WINDOW_FILE = "counterfactual_window.json"         # in its ground-truth folder: that row
COL_CF_SESSION_ID = "cf_session_id"       # the counterfactual session (and clip) name
COL_SESSION_ID = HL.COL_SESSION_ID         # the factual session
COL_START_FRAME = "start_frame"           # factual source frame of the counterfactual session's frame 0
COL_CF_KIND = "cf_kind"                   # CF_VIDEO_KINDS
CF_WINDOW_COLUMNS = (
    COL_CF_SESSION_ID,      # str
    COL_SESSION_ID,         # str
    COL_FRAME,              # int64: the Test2 frame (factual source frame), the last window's last frame
    COL_START_FRAME,        # int64
    COL_INSTANCE_ID,        # int64: the object taken out (CF_NO_OBJECT for CF_FACTUAL)
    COL_CLASS,              # str ("" for CF_FACTUAL)
    COL_CF_KIND,            # str: CF_FACTUAL or one of CF_VIDEO_KINDS
    COL_IS_RISK,            # bool: the labelled risk object of the frame
    COL_RESPONSE,           # str go / stop: the re-simulated ego's response at the frame (either kind;
)                           # CF_FACTUAL: the filmed ego's, stop; a train release: the counterfactual table's)

# dense maps returned by SessionTruth.render
SEMANTIC = "semantic"   # (H, W) uint8 labelspace index
DEPTH = "depth"         # (H, W) float32 metres, camera z; sky = SKY_DEPTH_M
INSTANCE = "instance"   # (H, W) int32 instance id, 0 = none
SKY_DEPTH_M = 1000.0
