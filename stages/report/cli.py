"""`pipeline report` and `pipeline ablate`: thin click commands over two library functions.

- ``regenerate_report(project, out_dir)`` rebuilds the HTML report (and its
  PNGs) from the current `evaluate`, `score`, `labels` and `frames` artifacts —
  no model run; use it after editing the report code or to put the report
  somewhere else.
- ``run_ablations(raw_catalog, base_dir, names, ...)`` trains, scores and
  evaluates each ablation variant by running the pipeline on the same catalog
  with the `train` params overridden (``Project.from_dict``), then writes one
  table.  Every variant shares the store: perception caches are built once,
  and a variant already trained is not trained again (its train fingerprint
  differs from the others' only through its params).

Ablations (paper Tables 2/3 and 4/5): the architecture rows follow Table 2's
progression and train *without* intervention augmentation (I3D+LSTM, GCN,
+multi-head, +TRN head); ``droid`` is the full model with augmentation; the
remaining rows remove one part of the full model (spatial indicator, one of the
graphs, the augmentation).
"""
from __future__ import annotations

import copy
import json
import os
from typing import Any, Mapping, Sequence

import typing

import click

if typing.TYPE_CHECKING:  # pandas/pyarrow are imported where a command runs: declaring the CLI stays light
    import pandas as pd

from schemas import evaluation as EV
from schemas import labels as LB
from schemas import scores as SC
from schemas.hdd_layout import TEST2_CAUSES

ABLATIONS: dict[str, dict[str, Any]] = {
    "i3d_lstm": {"variant": "i3d_lstm", "augment": False},
    "gcn": {"variant": "gcn", "augment": False},
    "gcn_multihead": {"variant": "gcn_multihead", "augment": False},
    "gcn_trn": {"variant": "gcn_trn", "augment": False},
    "droid": {"variant": "droid", "augment": True},
    "no_spatial": {"variant": "droid", "augment": True, "model_overrides": {"use_spatial": False}},
    "ego_thing_only": {"variant": "gcn_trn", "augment": True, "model_overrides": {"use_stuff": False}},
    "ego_stuff_only": {"variant": "gcn_trn", "augment": True, "model_overrides": {"use_thing": False}},
    "no_augmentation": {"variant": "droid", "augment": False},
}


def regenerate_report(project, out_dir: str, samples: int = 6) -> str:
    """Write report.html and fig_*.png under ``out_dir`` from current artifacts; returns the HTML path."""
    from stages.evaluate import frame_getter, load_label_tables, load_score_tables
    from stages.report.html import build_report

    evaluation = project.reader("evaluate")
    tables = {name: evaluation.table(name).to_pandas() for name in
              (EV.RESPONSE_TABLE, EV.CONFUSION_TABLE, EV.DROID_TABLE, EV.DROID_CURVE_TABLE, EV.PAIRED_TABLE,
               EV.PLACEBO_TABLE, EV.AGREEMENT_TABLE, EV.FRAME_LEVEL_TABLE) if evaluation.exists(name)}
    scores = project.readers("score")
    risk, predictions = load_score_tables(scores)
    windows, _ = load_label_tables(project.readers("labels"), scores.keys())
    variant = ", ".join(sorted(set(tables[EV.RESPONSE_TABLE][EV.COL_VARIANT]))) or "?"
    report = build_report(tables, risk, predictions, windows, frame_getter(project.readers("frames")), samples,
                          title=f"DROID report — {variant}")
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, EV.REPORT_FILE)
    with open(path, "w", encoding="utf-8") as f:
        f.write(report.html)
    for name, png in report.figures.items():
        with open(os.path.join(out_dir, f"{EV.FIGURE_PREFIX}{name}.png"), "wb") as f:
            f.write(png)
    return path


def merge_train_params(raw: Mapping, overrides: Mapping[str, Any]) -> dict:
    """A deep copy of catalog `raw` with `overrides` merged into train.params (model_overrides merged key by key)."""
    raw = copy.deepcopy(dict(raw))
    stages = raw.setdefault("stages", {}) or {}
    raw["stages"] = stages
    train = stages.setdefault("train", {}) or {}
    stages["train"] = train
    params = dict(train.get("params") or {})
    for key, value in overrides.items():
        if key == "model_overrides":
            params[key] = {**dict(params.get(key) or {}), **dict(value)}
        else:
            params[key] = value
    train["params"] = params
    return raw


def main_rows(evaluation) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(Test1 rows of the model at the label frame, Table 4 rows of test2 on all frames), test split."""
    response = evaluation.table(EV.RESPONSE_TABLE).to_pandas()
    droid = evaluation.table(EV.DROID_TABLE).to_pandas()
    response = response[(response[EV.COL_SPLIT] == EV.SPLIT_TEST) & (response[EV.COL_METHOD] == EV.RESPONSE_METHOD_MODEL)
                        & (response[EV.COL_LABEL_OFFSET] == 0)]
    droid = droid[(droid[EV.COL_SPLIT] == EV.SPLIT_TEST) & (droid[EV.COL_SET] == EV.SET_DEFAULT)
                  & (droid[EV.COL_SUBSET] == EV.SUBSET_ALL)]
    return response, droid


def ablation_row(name: str, overrides: Mapping, evaluation) -> dict:
    """One table row from a variant's evaluate artifact (test split, test2 set, all frames)."""
    response, droid = main_rows(evaluation)
    row: dict[str, Any] = {EV.COL_ABLATION: name, "train_overrides": json.dumps(dict(overrides), sort_keys=True)}
    if len(response):
        r = response.iloc[0]
        for col in (EV.COL_VARIANT, EV.COL_WINDOWS, EV.COL_PERPLEXITY, EV.COL_MACRO_ACCURACY,
                    EV.COL_MICRO_ACCURACY, EV.COL_RESPONSE_MAP, EV.COL_INTENTION_MAP):
            row[col] = r[col]
    for method in (SC.METHOD_CAUSATION, SC.METHOD_CORRELATION):
        mine = droid[droid[EV.COL_METHOD] == method].set_index(EV.COL_SCENARIO)
        for scenario in (*TEST2_CAUSES, EV.SCENARIO_ALL):
            if scenario in mine.index:
                row[f"{method}/{scenario}/{EV.COL_MACC}"] = float(mine.loc[scenario, EV.COL_MACC])
        if EV.SCENARIO_ALL in mine.index:
            row[f"{method}/{EV.SCENARIO_ALL}/{EV.COL_ACC_50}"] = float(mine.loc[EV.SCENARIO_ALL, EV.COL_ACC_50])
    return row


def run_ablations(raw: Mapping, base_dir: str, names: Sequence[str], out_dir: str, scheduler: str = "sync",
                  echo=print) -> pd.DataFrame:
    """Train + score + evaluate each named ablation; write ABLATION_TABLE (Parquet + CSV) under out_dir."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipeline.api import Project

    unknown = [n for n in names if n not in ABLATIONS]
    if unknown:
        raise click.BadParameter(f"unknown ablation(s) {unknown}; known: {', '.join(ABLATIONS)}")
    rows = []
    for name in names:
        overrides = ABLATIONS[name]
        project = Project.from_dict(merge_train_params(raw, overrides), base_dir=base_dir)
        echo(f"[ablate] {name}: train params {json.dumps(overrides, sort_keys=True)}")
        report = project.run(until="evaluate", scheduler=scheduler)
        if not report.ok:
            failed = ", ".join(f"{r.get('stage')}/{r.get('clip_id')}" for r in report.failures[:5])
            raise click.ClickException(f"ablation {name!r}: pipeline failed ({failed})")
        rows.append(ablation_row(name, overrides, project.reader("evaluate")))
    table = pd.DataFrame(rows)
    os.makedirs(out_dir, exist_ok=True)
    pq.write_table(pa.Table.from_pandas(table, preserve_index=False), os.path.join(out_dir, f"{EV.ABLATION_TABLE}.parquet"))
    table.to_csv(os.path.join(out_dir, f"{EV.ABLATION_TABLE}.csv"), index=False)
    return table


CATALOG = click.option("--catalog", "catalog_path", default="data_catalog.yaml", show_default=True,
                       type=click.Path(dir_okay=False), help="Data catalog (YAML).")


@click.command("report")
@CATALOG
@click.option("--out", "out_dir", default="report", show_default=True, help="Directory for report.html + PNGs.")
@click.option("--samples", default=6, show_default=True, help="Sample windows shown (Fig. 7 / Fig. 8).")
def report_command(catalog_path: str, out_dir: str, samples: int) -> None:
    """Regenerate the HTML report from the current evaluate/score artifacts."""
    from pipeline.api import Project

    path = regenerate_report(Project.load(catalog_path), out_dir, samples)
    click.echo(f"report: {os.path.abspath(path)}")


@click.command("ablate")
@CATALOG
@click.option("--variants", "-v", multiple=True, type=click.Choice(list(ABLATIONS)),
              help="Ablations to run (repeatable; default all).")
@click.option("--out", "out_dir", default="ablation", show_default=True, help="Directory for the table.")
@click.option("--scheduler", default="sync", show_default=True, help="sync | local | tcp://host:port")
def ablate_command(catalog_path: str, variants: tuple[str, ...], out_dir: str, scheduler: str) -> None:
    """Train, score and evaluate the paper's ablation variants; write one table."""
    import pandas as pd

    from pipeline.api import Project

    project = Project.load(catalog_path)
    table = run_ablations(project.catalog.raw, project.catalog.base_dir, list(variants) or list(ABLATIONS), out_dir,
                          scheduler, echo=click.echo)
    with pd.option_context("display.max_columns", None, "display.width", 200, "display.precision", 3):
        click.echo(table.drop(columns=["train_overrides"]).to_string(index=False))
    click.echo(f"table: {os.path.abspath(os.path.join(out_dir, EV.ABLATION_TABLE + '.parquet'))}")


COMMANDS = [report_command, ablate_command]
