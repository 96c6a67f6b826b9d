"""`fidelity` artifact (SynthHDD counterfactual clips only): how well masking approximates removal.

FIDELITY_TABLE — one row per (session_id, frame, instance_id): a Test2 frame of a
test session and an object visible there (stages/synth/counterfactual_release.py):
  session_id string, frame int64 (factual source frame), instance_id int64, class string,
  is_risk bool (the labelled risk object of the frame),
  response string (go / stop: what the ego re-simulated without the object does at the
      frame: go = the object is a true cause),
  candidate bool (the model has a node of the object at the window's last frame, so
      the paper's scoring can pick it),
  go_baseline float32 — P(go) on the window as filmed, no intervention,
  go_masked float32 — P(go) after the paper's masking intervention on that window
      (the object's tracklets removed from the graph and its boxes masked in the
      partial convolutions; the score stage's go_removed); NaN where no tracklet
      of the model holds the object,
  go_removed_video float32 — P(go) on the `removed` window (same camera path, the
      object never drawn, perception re-run); NaN where not rendered,
  go_resimulated float32 — P(go) on the `resimulated` window (the ego re-simulated
      without the object and filmed along its new path); NaN where not rendered.

Every P(go) of a frame comes from short sessions whose perception starts at the same
frame (the CF_FACTUAL reference and the counterfactuals), so they differ by the object
alone.

FIDELITY_SUMMARY (JSON) — the intervention-fidelity table: for each intervention
(INTERVENTIONS) the pairs it has, mean P(go), P(go) >= 0.5 among true causes
(response go) and among the others, the share of frames whose argmax over the
frame's objects is the labelled risk object, and, against the rendered removal,
the mean absolute P(go) gap, the Pearson correlation of the P(go) changes and the
share of frames with the same argmax.  Intervals: 95 % bootstrap resampled by
session (SUMMARY_* keys; stages/metrics/bootstrap.py).
"""
from __future__ import annotations

import pyarrow as pa

from schemas import common as CM
from schemas import synth as SY

SCHEMA_VERSION = "1"

FIDELITY_TABLE = "fidelity"
FIDELITY_SUMMARY = "fidelity_summary"

COL_SESSION_ID = SY.COL_SESSION_ID
COL_FRAME = CM.COL_FRAME
COL_INSTANCE_ID = CM.COL_INSTANCE_ID
COL_CLASS = CM.COL_CLASS
COL_IS_RISK = SY.COL_IS_RISK
COL_RESPONSE = SY.COL_RESPONSE
COL_CANDIDATE = "candidate"
COL_GO_BASELINE = "go_baseline"
COL_GO_MASKED = "go_masked"
COL_GO_REMOVED_VIDEO = "go_removed_video"
COL_GO_RESIMULATED = "go_resimulated"

# intervention name -> the column of its P(go)
INTERVENTION_MASKING = "masking"
INTERVENTION_REMOVED_VIDEO = SY.CF_VIDEO_REMOVED
INTERVENTION_RESIMULATED = SY.CF_VIDEO_RESIMULATED
INTERVENTIONS = {INTERVENTION_MASKING: COL_GO_MASKED, INTERVENTION_REMOVED_VIDEO: COL_GO_REMOVED_VIDEO,
                 INTERVENTION_RESIMULATED: COL_GO_RESIMULATED}

FIDELITY_SCHEMA = pa.schema([
    (COL_SESSION_ID, pa.string()), (COL_FRAME, pa.int64()), (COL_INSTANCE_ID, pa.int64()), (COL_CLASS, pa.string()),
    (COL_IS_RISK, pa.bool_()), (COL_RESPONSE, pa.string()), (COL_CANDIDATE, pa.bool_()),
    (COL_GO_BASELINE, pa.float32()), (COL_GO_MASKED, pa.float32()), (COL_GO_REMOVED_VIDEO, pa.float32()),
    (COL_GO_RESIMULATED, pa.float32()),
])
FIDELITY_COLUMNS = tuple(FIDELITY_SCHEMA.names)

# FIDELITY_SUMMARY: {"frames": n, "baseline_stop_rate": x, "interventions": {name: {SUMMARY_*: value}}}
SUMMARY_FRAMES = "frames"
SUMMARY_BASELINE_STOP = "baseline_stop_rate"
SUMMARY_INTERVENTIONS = "interventions"
SUMMARY_PAIRS = "pairs"
SUMMARY_MEAN_GO = "mean_go"
SUMMARY_GO_WHEN_CAUSE = "go_when_cause"          # P(go) >= 0.5 where response is go
SUMMARY_GO_WHEN_NOT_CAUSE = "go_when_not_cause"  # P(go) >= 0.5 where response is stop
SUMMARY_PICKS_RISK = "picks_risk"                # argmax over the frame's objects is the risk object
SUMMARY_GAP = "gap_to_removed_video"             # mean |P(go) - P(go) removed video|
SUMMARY_DELTA_CORR = "delta_corr_to_removed_video"
SUMMARY_SAME_ARGMAX = "same_argmax_as_removed_video"
SUMMARY_LO, SUMMARY_HI = "_lo", "_hi"            # suffixes of a statistic's interval
# the summary drawn as a table (stages/metrics/fidelity.py fidelity_rows): this column names the
# intervention, then SUMMARY_PAIRS and one column per statistic
COL_INTERVENTION = "intervention"
