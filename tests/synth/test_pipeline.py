"""SynthHDD through the orchestration: the `synth` source and the `labels` stage read it."""
from __future__ import annotations

import pandas as pd
import pytest

from pipeline.api import Project
from schemas import labels as LB


@pytest.mark.slow
def test_synth_source_through_project_run(tmp_path):
    raw = {"store": str(tmp_path / "store"),
           "sources": {"demo": {"kind": "synth", "sessions": 2, "seed": 5, "size": [320, 180], "fps": 10,
                                "duration": 24, "test_fraction": 0.5, "workers": 1}},
           "stages": {"labels": {"params": {"label_offset": 0}}}}
    project = Project.from_dict(raw, base_dir=str(tmp_path))
    clips = project.clips()
    assert len({c.session for c in clips}) == 2
    report = project.run(only=("labels",), scheduler="sync")
    assert report.ok, report.failures
    windows = pd.concat(project.reader("labels", c.clip_id).table(LB.WINDOWS_TABLE).to_pandas() for c in clips)
    assert set(windows[LB.COL_RESPONSE]) == {LB.RESPONSE_GO, LB.RESPONSE_STOP}
    assert set(windows[LB.COL_SPLIT]) == {"train", "test1"}
    t2 = windows[windows[LB.COL_TEST2]]
    # Test2 windows carry the SynthHDD risk object (instance id) and its box
    assert len(t2) > 0
    assert (t2[LB.COL_RISK_TRACK_ID] > 0).all() and t2[list(LB.RISK_BOX)].notna().all().all()
    assert (t2[LB.COL_RESPONSE] == LB.RESPONSE_STOP).all()
