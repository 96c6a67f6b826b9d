"""End to end: `frames` + `labels` through pipeline.api.Project (sync scheduler), then `pipeline stats`."""
from __future__ import annotations

import pandas as pd
import pytest
import yaml
from click.testing import CliRunner

from pipeline.api import Project
from schemas import frames as FR
from schemas import labels as LB
from stages.sources.cli import stats_command, stats_frame
from tests.sources.hddfix import SESSION_A, SESSION_B, build_release
from tests.sources.videogen import read_number


@pytest.fixture(scope="module")
def catalog(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    root = build_release(tmp / "hdd", n_frames=450)
    return tmp, {"store": str(tmp / "store"),
                 "sources": {"hdd": {"kind": "hdd", "root": "hdd", "clip_seconds": 10}},
                 "stages": {"frames": {"params": {"fps": 3, "perception_size": [320, 180]}},
                            "labels": {"params": {"label_offset": 0}}}}


@pytest.mark.slow
def test_run_frames_and_labels_then_stats(catalog):
    tmp, raw = catalog
    project = Project.from_dict(raw, base_dir=tmp)
    report = project.run(only=("frames", "labels"), scheduler="sync")
    assert report.ok, report.failures
    clips = project.clips()
    assert {c.session for c in clips} == {SESSION_A, SESSION_B}
    for clip in clips:
        frames = project.reader("frames", clip.clip_id)
        rgb = frames.array(FR.RGB_PERCEPTION)
        assert rgb.shape[1:] == (180, 320, 3)
        assert [read_number(x) for x in rgb[:]] == list(clip.meta.sampled_source_frames)
        windows = project.reader("labels", clip.clip_id).table(LB.WINDOWS_TABLE).to_pandas()
        assert (windows[LB.COL_WINDOW_END_IDX] < rgb.shape[0]).all()
    again = project.run(only=("frames", "labels"), scheduler="sync")
    assert again.executed == []  # everything fresh

    (tmp / "catalog.yaml").write_text(yaml.safe_dump(raw))
    result = CliRunner().invoke(stats_command, ["--catalog", str(tmp / "catalog.yaml")])
    assert result.exit_code == 0, result.output
    lines = {ln.split()[0]: ln for ln in result.output.splitlines() if ln.split()}
    windows = pd.concat(project.reader("labels", c.clip_id).table(LB.WINDOWS_TABLE).to_pandas() for c in clips)
    table = stats_frame(windows)
    train = table.loc[("Train", "")]
    assert train.sum() - train["STP"] - train["G"] == (windows[LB.COL_SPLIT] == "train").sum()
    assert "Test2" in result.output and "Crossing Pedestrian" in result.output
    assert lines["Train"].split()[-2:] == [f"{train['STP']:,}", f"{train['G']:,}"]
    assert table.loc[("Test2", "Crossing Pedestrian"), "STP"] == 4
    assert table.loc[("Test2", "All"), "STP"] == int(windows[LB.COL_TEST2].sum())
