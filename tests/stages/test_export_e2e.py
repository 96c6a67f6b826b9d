"""`pipeline export risk-scores` on the e2e store, and the examples/ scripts that read the export:
their answers are checked against pandas on the score artifacts themselves."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from pipeline.cli import cli
from schemas import scores as SC

pytestmark = pytest.mark.slow

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def expected_top_objects(scores: pd.DataFrame, top: int) -> pd.DataFrame:
    rows = scores[(scores[SC.COL_METHOD] == SC.METHOD_CAUSATION) & scores[SC.COL_CANDIDATE]
                  & scores[SC.COL_PREDICTED_STOP]]
    keys = [SC.COL_SESSION, SC.COL_CLASS, SC.COL_CLIP_ID, SC.COL_TRACK_ID]
    per_object = rows.groupby(keys).agg(max_risk=(SC.COL_RISK_SCORE, "max"),
                                        windows_picked=(SC.COL_RANK, lambda r: int((r == 1).sum()))).reset_index()
    per_object = per_object.sort_values([SC.COL_SESSION, SC.COL_CLASS, "max_risk", SC.COL_CLIP_ID, SC.COL_TRACK_ID],
                                        ascending=[True, True, False, True, True])
    return per_object.groupby([SC.COL_SESSION, SC.COL_CLASS], sort=False).head(top).reset_index(drop=True)


def expected_disagreements(scores: pd.DataFrame) -> pd.DataFrame:
    picks = scores[(scores[SC.COL_RANK] == 1) & scores[SC.COL_CANDIDATE]]
    window = [SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME]
    causation = picks[picks[SC.COL_METHOD] == SC.METHOD_CAUSATION]
    correlation = picks[picks[SC.COL_METHOD] == SC.METHOD_CORRELATION]
    both = causation.merge(correlation[[*window, SC.COL_TRACK_ID]], on=window, suffixes=("", "_correlation"))
    both = both[both[SC.COL_TRACK_ID] != both[f"{SC.COL_TRACK_ID}_correlation"]]
    return both.sort_values([SC.COL_SESSION, *window]).reset_index(drop=True)


def test_export_and_the_example_scripts_answer_from_it(synth_e2e, tmp_path):
    project, root = synth_e2e.project, synth_e2e.root
    scores = pd.concat([r.table(SC.RISK_SCORES_TABLE).to_pandas() for r in project.readers("score").values()],
                       ignore_index=True)
    dest = tmp_path / "export"
    result = CliRunner().invoke(cli, ["export", "risk-scores", "--catalog", str(root / "catalog.yaml"),
                                      "--to", str(dest)])
    assert result.exit_code == 0, result.output
    sessions = scores[SC.COL_SESSION].unique()
    assert f"exported {len(scores)} risk-score rows" in result.output
    assert sorted(p.name for p in dest.iterdir() if p.is_dir()) == sorted(f"session={s}" for s in sessions)
    again = CliRunner().invoke(cli, ["export", "risk-scores", "--catalog", str(root / "catalog.yaml"),
                                     "--to", str(dest)])
    assert again.exit_code == 1 and "pass --overwrite" in again.output

    top = expected_top_objects(scores, top=2)
    disagree = expected_disagreements(scores)
    assert len(top) > 0 and len(disagree) > 0  # the comparison has something to compare
    for script in ("risk_scores_duckdb.py", "risk_scores_polars.py"):
        out = tmp_path / script
        run = subprocess.run([sys.executable, str(EXAMPLES / script), str(dest), "--top", "2", "--csv-dir", str(out)],
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr
        got_top = pd.read_csv(out / "top_risk_objects.csv", dtype={SC.COL_SESSION: str, SC.COL_CLIP_ID: str})
        assert got_top[[SC.COL_SESSION, SC.COL_CLASS, SC.COL_CLIP_ID, SC.COL_TRACK_ID, "windows_picked"]].values.tolist() \
            == top[[SC.COL_SESSION, SC.COL_CLASS, SC.COL_CLIP_ID, SC.COL_TRACK_ID, "windows_picked"]].values.tolist(), script
        assert got_top["max_risk"].to_numpy() == pytest.approx(top["max_risk"].to_numpy(), abs=1e-6)
        got = pd.read_csv(out / "disagreements.csv", dtype={SC.COL_SESSION: str, SC.COL_CLIP_ID: str})
        assert got[[SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME, "causation_pick", "correlation_pick"]].values.tolist() \
            == disagree[[SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME, SC.COL_TRACK_ID,
                         f"{SC.COL_TRACK_ID}_correlation"]].values.tolist(), script
