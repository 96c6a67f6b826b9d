"""Intervention-fidelity summary (stages/metrics/fidelity.py) on a hand-made table."""
import math

import numpy as np
import pandas as pd

from schemas import fidelity as FI
from stages.metrics.fidelity import fidelity_summary, format_fidelity

NAN = float("nan")
COLS = [FI.COL_SESSION_ID, FI.COL_FRAME, FI.COL_INSTANCE_ID, FI.COL_IS_RISK, FI.COL_RESPONSE, FI.COL_GO_BASELINE,
        FI.COL_GO_MASKED, FI.COL_GO_REMOVED_VIDEO, FI.COL_GO_RESIMULATED]
# two frames of session a, one of session b; objects 1 (risk, a true cause) and 2 / 3 (bystanders)
ROWS = [
    ("a", 10, 1, True, "go", 0.2, 0.6, 0.8, 0.9),
    ("a", 10, 2, False, "stop", 0.2, 0.7, 0.3, 0.1),
    ("a", 20, 1, True, "go", 0.1, 0.4, 0.7, 0.6),
    ("a", 20, 3, False, "stop", 0.1, NAN, 0.2, 0.2),   # not tracked: no masking value
    ("b", 30, 1, True, "go", 0.6, 0.9, 0.9, 0.8),
    ("b", 30, 2, False, "stop", 0.6, 0.5, 0.4, 0.3),
]


def _table() -> pd.DataFrame:
    df = pd.DataFrame(ROWS, columns=COLS)
    df[FI.COL_CLASS], df[FI.COL_CANDIDATE] = "car", np.isfinite(df[FI.COL_GO_MASKED])
    return df


def test_counts_rates_and_argmax_by_hand():
    s = fidelity_summary(_table(), replicates=200, seed=0)
    assert s[FI.SUMMARY_FRAMES] == 3
    assert math.isclose(s[FI.SUMMARY_BASELINE_STOP], 2 / 3, abs_tol=1e-4)   # baselines 0.2, 0.1 < 0.5; 0.6 not
    m = s[FI.SUMMARY_INTERVENTIONS][FI.INTERVENTION_MASKING]
    assert m[FI.SUMMARY_PAIRS] == 5
    assert math.isclose(m[FI.SUMMARY_MEAN_GO], (0.6 + 0.7 + 0.4 + 0.9 + 0.5) / 5, abs_tol=1e-4)
    # causes masked: 0.6, 0.4, 0.9 -> 2 of 3 reach Go; bystanders masked: 0.7, 0.5 -> both
    assert math.isclose(m[FI.SUMMARY_GO_WHEN_CAUSE], 2 / 3, abs_tol=1e-4)
    assert math.isclose(m[FI.SUMMARY_GO_WHEN_NOT_CAUSE], 1.0, abs_tol=1e-4)
    # argmax per frame: masking picks 2 (frame 10), 1 (frame 20: object 3 has no value), 1 (frame 30)
    assert math.isclose(m[FI.SUMMARY_PICKS_RISK], 2 / 3, abs_tol=1e-4)
    # the rendered removal picks 1 everywhere: same argmax on frames 20 and 30
    assert math.isclose(m[FI.SUMMARY_SAME_ARGMAX], 2 / 3, abs_tol=1e-4)
    assert math.isclose(m[FI.SUMMARY_GAP], (0.2 + 0.4 + 0.3 + 0.0 + 0.1) / 5, abs_tol=1e-4)
    a = np.array([0.4, 0.5, 0.3, 0.3, -0.1])        # masked - baseline where both exist
    b = np.array([0.6, 0.1, 0.6, 0.3, -0.2])        # removed video - baseline
    assert math.isclose(m[FI.SUMMARY_DELTA_CORR], float(np.corrcoef(a, b)[0, 1]), abs_tol=1e-4)
    r = s[FI.SUMMARY_INTERVENTIONS][FI.INTERVENTION_REMOVED_VIDEO]
    assert r[FI.SUMMARY_PAIRS] == 6 and math.isclose(r[FI.SUMMARY_PICKS_RISK], 1.0)
    assert FI.SUMMARY_GAP not in r   # the reference is not compared with itself
    v = s[FI.SUMMARY_INTERVENTIONS][FI.INTERVENTION_RESIMULATED]
    assert math.isclose(v[FI.SUMMARY_GO_WHEN_CAUSE], 1.0) and math.isclose(v[FI.SUMMARY_GO_WHEN_NOT_CAUSE], 0.0)


def test_intervals_bracket_the_point_and_resample_sessions():
    # eight sessions, four of them with every masked P(go) at 0: the mean is between, and so is its interval
    df = pd.concat([_table().assign(**{FI.COL_SESSION_ID: f"a{q}"}) for q in range(4)] +
                   [_table().assign(**{FI.COL_SESSION_ID: f"c{q}", FI.COL_GO_MASKED: 0.0}) for q in range(4)])
    m = fidelity_summary(df, replicates=300, seed=1)[FI.SUMMARY_INTERVENTIONS][FI.INTERVENTION_MASKING]
    key = FI.SUMMARY_MEAN_GO
    assert m[key + FI.SUMMARY_LO] < m[key] < m[key + FI.SUMMARY_HI]
    # one session: nothing to resample, so no interval
    one = fidelity_summary(_table()[_table()[FI.COL_SESSION_ID] == "a"], replicates=100)
    assert one[FI.SUMMARY_INTERVENTIONS][FI.INTERVENTION_MASKING][key + FI.SUMMARY_LO] is None


def test_text_table_has_a_row_per_intervention():
    text = format_fidelity(fidelity_summary(_table(), replicates=50))
    lines = text.splitlines()
    assert lines[0].startswith("intervention fidelity: 3 Test2 frames")
    assert [ln.split(" | ")[0] for ln in lines[2:]] == list(FI.INTERVENTIONS)
    assert "—" in lines[3]   # the removed video has no gap to itself
