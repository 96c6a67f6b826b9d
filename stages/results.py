"""`pipeline summary`: the paper's tables from the current `evaluate` artifact and where the results are.

What `make demo` prints at the end.  Reads only the committed artifacts of
the current fingerprints; if `evaluate` is not built it says how to build it.
"""
from __future__ import annotations

import click
import pandas as pd

from pipeline.api import Project
from pipeline.errors import ArtifactMissingError, PipelineError
from schemas import evaluation as EV
from schemas import report as RP
from schemas import scores as SC
from stages.report import paper_tables as PT


def _table1(project: Project) -> list[str]:
    from stages.sources.cli import collect_windows, format_stats, stats_frame

    try:
        by_source, _missing = collect_windows(project)
    except PipelineError:
        return []
    out = []
    for name, windows in sorted(by_source.items()):
        out += [format_stats(stats_frame(windows), f"Table 1 (source {name!r}; windows = their last frame):"), ""]
    return out


def summary_text(project: Project, split: str = EV.SPLIT_TEST) -> str:
    """The paper's tables (Table 1, 2, 4; placebo, agreement, frame-level) of one split and the result paths."""
    try:
        evaluation = project.reader("evaluate")
    except ArtifactMissingError:
        raise PipelineError("no current `evaluate` artifact: run `pipeline run` first") from None
    store = project.store
    table = lambda name: evaluation.table(name).to_pandas() if evaluation.exists(name) else pd.DataFrame()  # noqa: E731
    out = _table1(project)
    out += [f"Table 2 — driver response on the {split} sessions (ego_kinematics / ego_speed: logistic "
            "regressions fitted on val, no pixels; label t = the window's last frame, t+1 = the next):",
            PT.text_table(PT.table2(table(EV.RESPONSE_TABLE), split)), ""]
    droid = table(EV.DROID_TABLE)
    for subset, what in ((EV.SUBSET_ALL, "all frames"),
                         (EV.SUBSET_PREDICTED_STOP, "only frames the model predicts Stop on")):
        blocks = PT.table4_blocks(droid, split, EV.SET_DEFAULT, subset)
        if subset != EV.SUBSET_ALL:
            blocks = [b for b in blocks if b[0].startswith(EV.SCENARIO_ALL)]
        if blocks:
            out.append(f"Table 4 — risk object identification, set test2 (one frame per Stop event and risk "
                       f"object), {what}; 95% intervals resampled by event:")
            for caption, block in blocks:
                out += [f"  {caption}", PT.text_table(block), ""]
    for set_name in ("test2_mid", "test2_dense"):
        blocks = [b for b in PT.table4_blocks(droid, split, set_name) if b[0].startswith(EV.SCENARIO_ALL)]
        for caption, block in blocks:
            out += [f"Table 4, set {set_name}, {caption}", PT.text_table(block), ""]
    paired = PT.paired_block(table(EV.PAIRED_TABLE), split)
    if len(paired):
        out += ["Paired differences on test2, all scenarios (same frames, same bootstrap draws):",
                PT.text_table(paired), ""]
    with pd.option_context("display.width", 160, "display.max_columns", 20, "display.precision", 3):
        for name, caption in ((EV.PLACEBO_TABLE, "Placebo control (P(go) change: object vs same-size hole "
                                                 "where there is no object):"),
                              (EV.AGREEMENT_TABLE, "Agreement with the counterfactual ground truth (SynthHDD):"),
                              (EV.FRAME_LEVEL_TABLE, "Frame-level metrics (RiskBench style):")):
            df = table(name)
            if len(df):
                df = df[df[EV.COL_SPLIT] == split].drop(columns=[EV.COL_SPLIT])
                out += [caption, df.to_string(index=False, na_rep=PT.DASH), ""]
    artifact = store.full_url(store.artifact_dir("evaluate", evaluation.clip_id, evaluation.fingerprint))
    score = project.readers("score")
    try:
        drawn = project.reader("report")
        report = f"{store.full_url(store.artifact_dir('report', drawn.clip_id, drawn.fingerprint))}/{RP.REPORT_FILE}"
    except ArtifactMissingError:
        report = "not drawn yet: `pipeline run --until report`, or `pipeline report --out DIR`"
    out += [f"HTML report:        {report}",
            f"risk_scores (all):  {artifact}/{EV.RISK_SCORES_ALL_TABLE}.parquet",
            f"risk_scores (per clip, {len(score)} clips): "
            f"{store.full_url(store.path('score'))}/<clip_id>/<fingerprint>/{SC.RISK_SCORES_TABLE}.parquet"]
    return "\n".join(out)


@click.command("summary")
@click.option("--catalog", "catalog_path", default="data_catalog.yaml", show_default=True,
              type=click.Path(dir_okay=False))
@click.option("--split", type=click.Choice(list(EV.SPLITS)), default=EV.SPLIT_TEST, show_default=True,
              help="val: the sessions to tune on; test: the reported tables.")
def summary_command(catalog_path: str, split: str) -> None:
    """Print the paper's tables and where the report and risk scores are."""
    click.echo(summary_text(Project.load(catalog_path), split))


COMMANDS = [summary_command]
