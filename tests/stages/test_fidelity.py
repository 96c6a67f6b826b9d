"""The `fidelity` stage on the e2e model: masking vs rendered counterfactual windows of SynthHDD."""
from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest

from pipeline.api import Project
from schemas import fidelity as FI
from schemas import synth as SY

CF_FRAMES = 2


@pytest.fixture(scope="module")
def fidelity_run(synth_e2e):
    catalog = synth_e2e.catalog_copy()
    catalog["sources"]["demo"].update(counterfactual_video=list(SY.CF_VIDEO_KINDS), counterfactual_frames=CF_FRAMES)
    project = Project.from_dict(catalog, base_dir=str(synth_e2e.root))
    report = project.run(until="fidelity", scheduler="sync")
    assert report.ok, report.failures
    return project


def _index(project) -> pd.DataFrame:
    clips = [c for c in project.clips() if c.split == SY.CF_SPLIT]
    root = os.path.dirname(os.path.dirname(clips[0].meta.ground_truth_dir))
    return pd.read_parquet(os.path.join(root, SY.CF_WINDOWS_TABLE))


def test_a_catalog_without_counterfactuals_plans_no_fidelity_task(synth_e2e):
    assert synth_e2e.project.plan(until="fidelity").counts().get("fidelity", 0) == 0


def test_one_row_per_frame_and_object_with_each_interventions_p_go(fidelity_run):
    reader = fidelity_run.reader("fidelity", "_all")
    df = reader.table(FI.FIDELITY_TABLE).to_pandas()
    assert list(df.columns) == list(FI.FIDELITY_COLUMNS)
    index = _index(fidelity_run)
    objects = index[index[SY.COL_CF_KIND] == SY.CF_VIDEO_REMOVED]
    assert sorted(zip(df[FI.COL_SESSION_ID], df[FI.COL_FRAME], df[FI.COL_INSTANCE_ID])) == \
        sorted(zip(objects[SY.COL_SESSION_ID], objects[SY.COL_FRAME], objects[SY.COL_INSTANCE_ID]))
    assert df.groupby([FI.COL_SESSION_ID, FI.COL_FRAME]).ngroups == CF_FRAMES
    # one reference window per frame: one baseline
    assert (df.groupby([FI.COL_SESSION_ID, FI.COL_FRAME])[FI.COL_GO_BASELINE].nunique() == 1).all()
    for column in (FI.COL_GO_BASELINE, FI.COL_GO_REMOVED_VIDEO, FI.COL_GO_RESIMULATED):
        assert df[column].between(0, 1).all(), column
    masked = df[FI.COL_GO_MASKED]
    # every object the model can pick has a masking value; the labelled cause is tracked
    assert masked[df[FI.COL_CANDIDATE]].notna().all() and masked.between(0, 1).sum() == masked.notna().sum()
    assert df[df[FI.COL_IS_RISK]][FI.COL_GO_MASKED].notna().any()
    # the video without an object is another input than the one with it
    assert (np.abs(df[FI.COL_GO_REMOVED_VIDEO] - df[FI.COL_GO_BASELINE]) > 0).any()


def test_summary_counts_what_the_table_holds(fidelity_run):
    reader = fidelity_run.reader("fidelity", "_all")
    df = reader.table(FI.FIDELITY_TABLE).to_pandas()
    summary = reader.json(FI.FIDELITY_SUMMARY)
    assert summary[FI.SUMMARY_FRAMES] == CF_FRAMES
    for name, column in FI.INTERVENTIONS.items():
        stats = summary[FI.SUMMARY_INTERVENTIONS][name]
        assert stats[FI.SUMMARY_PAIRS] == int(df[column].notna().sum())
        assert np.isclose(stats[FI.SUMMARY_MEAN_GO], df[column].mean(), atol=1e-4)


def test_the_report_reads_the_fidelity_summary_where_the_catalog_has_one(fidelity_run, synth_e2e, tmp_path):
    import re

    from stages.report.cli import regenerate_report

    # the report stage takes the fidelity artifact as an input only where there is one
    assert ("fidelity", "_all") in fidelity_run.current_node("report").upstream
    assert not any(name == "fidelity" for name, _ in synth_e2e.project.current_node("report").upstream)
    summary = fidelity_run.reader("fidelity", "_all").json(FI.FIDELITY_SUMMARY)
    doc = open(regenerate_report(fidelity_run, str(tmp_path / "report"), samples=0)).read()
    section = re.search(r'<section id="table-fidelity">(.*?)</section>', doc).group(1)
    assert f"{CF_FRAMES} Test2 frames" in section
    rows = [re.findall(r"<td>(.*?)</td>", row) for row in re.findall(r"<tr>(.*?)</tr>", section)[1:]]
    assert [(row[0], int(row[1])) for row in rows] == \
        [(name, stats[FI.SUMMARY_PAIRS]) for name, stats in summary[FI.SUMMARY_INTERVENTIONS].items()]
