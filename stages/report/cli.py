"""`pipeline report` and `pipeline ablate`: thin click commands over two library functions.

- ``regenerate_report(project, out_dir)`` draws the HTML report (and its PNGs)
  into a directory of the user's choice from the current `evaluate`, `score`,
  `labels`, `frames` and (where there is one) `fidelity` artifacts, as the `report` stage does into the store
  (stages/report/stage.py) -- no model run.
- ``run_ablations(raw_catalog, base_dir, names, ...)`` (stages/report/ablations.py)
  trains, scores and evaluates each of the paper's variants and writes Tables 2-5.
"""
from __future__ import annotations

import os

import click

from schemas import evaluation as EV
from schemas import report as RP
from stages.report.ablations import ABLATIONS, TEXT_FILE, default_ablations, merge_train_params, run_ablations

__all__ = ["ABLATIONS", "COMMANDS", "merge_train_params", "regenerate_report", "run_ablations"]


def regenerate_report(project, out_dir: str, samples: int = 6) -> str:
    """Write report.html and fig_*.png under ``out_dir`` from current artifacts; returns the HTML path."""
    from stages.report.stage import render

    fidelity = next(iter(project.readers("fidelity").values()), None)  # fan-in: one artifact or none
    report = render(project.reader("evaluate"), project.readers("score"), project.readers("labels"),
                    project.readers("frames"), samples, fidelity)
    os.makedirs(out_dir, exist_ok=True)
    for name, data in report.files().items():
        with open(os.path.join(out_dir, name), "wb") as f:
            f.write(data)
    return os.path.join(out_dir, RP.REPORT_FILE)


CATALOG = click.option("--catalog", "catalog_path", default="data_catalog.yaml", show_default=True,
                       type=click.Path(dir_okay=False), help="Data catalog (YAML).")


@click.command("report")
@CATALOG
@click.option("--out", "out_dir", default="report", show_default=True, help="Directory for report.html + PNGs.")
@click.option("--samples", type=int, default=None,
              help="Sample windows shown (Fig. 7 / Fig. 8); default: the catalog's report.params.samples.")
def report_command(catalog_path: str, out_dir: str, samples: int | None) -> None:
    """Draw the HTML report from the current evaluate/score artifacts into a directory."""
    from pipeline.api import Project

    project = Project.load(catalog_path)
    if samples is None:
        samples = project.catalog.stages["report"].params.samples
    path = regenerate_report(project, out_dir, samples)
    click.echo(f"report: {os.path.abspath(path)}")


@click.command("ablate")
@CATALOG
@click.option("--variants", "-v", multiple=True, type=click.Choice(list(ABLATIONS)),
              help="Ablations to run (repeatable; default all, less the SynthHDD-only ones without a synth "
                   "source).")
@click.option("--out", "out_dir", default="ablation", show_default=True, help="Directory for the table.")
@click.option("--scheduler", default="sync", show_default=True, help="sync | local | tcp://host:port")
@click.option("--catalog-scoring", is_flag=True,
              help="Score with the catalog's score params (default: test2 windows only, no placebos, no "
                   "frame-level windows: what Tables 2-5 read).")
def ablate_command(catalog_path: str, variants: tuple[str, ...], out_dir: str, scheduler: str,
                   catalog_scoring: bool) -> None:
    """Train, score and evaluate the paper's ablation variants; write one table."""
    import pandas as pd

    from pipeline.api import Project

    project = Project.load(catalog_path)
    names = list(variants) or default_ablations(project.catalog.raw)
    table = run_ablations(project.catalog.raw, project.catalog.base_dir, names, out_dir,
                          scheduler, echo=click.echo, catalog_scoring=catalog_scoring)
    with pd.option_context("display.max_columns", None, "display.width", 200, "display.precision", 3):
        click.echo(table.drop(columns=[EV.COL_TRAIN_OVERRIDES]).to_string(index=False))
    with open(os.path.join(out_dir, TEXT_FILE), encoding="utf-8") as f:
        click.echo(f.read())
    click.echo(f"table: {os.path.abspath(os.path.join(out_dir, EV.ABLATION_TABLE + '.parquet'))}")
    click.echo(f"paper tables: {os.path.abspath(os.path.join(out_dir, TEXT_FILE))}")


COMMANDS = [report_command, ablate_command]
