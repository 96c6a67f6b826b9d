"""`pipeline summary`: the metric tables of the current `evaluate` artifact and where the results are.

What `make demo` prints at the end.  Reads only the committed artifacts of
the current fingerprints; if `evaluate` is not built it says how to build it.
"""
from __future__ import annotations

import click
import pandas as pd

from pipeline.api import Project
from pipeline.errors import ArtifactMissingError, PipelineError
from schemas import evaluation as EV
from schemas import scores as SC


def summary_text(project: Project) -> str:
    try:
        evaluation = project.reader("evaluate")
    except ArtifactMissingError:
        raise PipelineError("no current `evaluate` artifact: run `pipeline run` first") from None
    store = project.store
    out = []
    with pd.option_context("display.width", 140, "display.max_columns", 20, "display.precision", 3):
        response = evaluation.table(EV.RESPONSE_TABLE).to_pandas()
        out += ["Response / intention on Test1 (paper Table 2 columns):", response.to_string(index=False), ""]
        droid = evaluation.table(EV.DROID_TABLE).to_pandas()
        if len(droid):
            wide = droid.pivot_table(index=[EV.COL_VARIANT, EV.COL_METHOD], columns=EV.COL_SCENARIO,
                                     values=[EV.COL_ACC_50, EV.COL_ACC_75, EV.COL_MACC], aggfunc="first")
            out += ["Risk object identification on Test2 (paper Tables 4/5 layout):", wide.to_string(), ""]
        agreement = evaluation.table(EV.AGREEMENT_TABLE).to_pandas()
        if len(agreement):
            out += ["Agreement with the counterfactual ground truth (SynthHDD):",
                    agreement.to_string(index=False), ""]
    artifact = store.full_url(store.artifact_dir("evaluate", evaluation.clip_id, evaluation.fingerprint))
    score = project.readers("score")
    out += [f"HTML report:        {artifact}/{EV.REPORT_FILE}",
            f"risk_scores (all):  {artifact}/{EV.RISK_SCORES_ALL_TABLE}.parquet",
            f"risk_scores (per clip, {len(score)} clips): "
            f"{store.full_url(store.path('score'))}/<clip_id>/<fingerprint>/{SC.RISK_SCORES_TABLE}.parquet"]
    return "\n".join(out)


@click.command("summary")
@click.option("--catalog", "catalog_path", default="data_catalog.yaml", show_default=True,
              type=click.Path(dir_okay=False))
def summary_command(catalog_path: str) -> None:
    """Print the evaluation tables and where the report and risk scores are."""
    click.echo(summary_text(Project.load(catalog_path)))


COMMANDS = [summary_command]
