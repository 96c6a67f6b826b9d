"""`report` stage (fan-in over the val and test clips): the HTML report a person reads.

Draws the `evaluate` tables, the `score` tables of every val/test clip, the
`fidelity` summary where the catalog has counterfactual clips, and a few
frames of the sample windows into one self-contained page and its PNG figures
(schemas/report.py), with stages/report/html.py.  All presentation lives here and
in stages/report/; `evaluate` only computes.  `pipeline report --out DIR` draws the
same page from the current artifacts into a directory of the user's choice.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import pandas as pd

from pipeline.stage import Stage, StageContext
from schemas import evaluation as EV
from schemas import fidelity as FI
from schemas import report as RP
from stages.evaluation_inputs import frame_getter, load_label_tables, load_score_tables


@dataclass(frozen=True)
class ReportParams:
    samples: int = 6                # sample windows shown (Fig. 7 / Fig. 8)

    def __post_init__(self):
        if self.samples < 0:
            raise ValueError(f"report: samples must be >= 0, got {self.samples}")


def render(evaluation, scores: Mapping, labels: Mapping, frames: Mapping | None, samples: int, fidelity=None):
    """The report (stages/report/html.py `Report`: html, figures) from the readers of one run;
    ``fidelity`` is the `fidelity` artifact's reader, where the catalog has one."""
    from stages.report.html import build_report  # matplotlib: only where a report is drawn

    tables = {name: evaluation.table(name).to_pandas() for name in EV.METRIC_TABLES if evaluation.exists(name)}
    risk, predictions = load_score_tables(scores)
    windows, _ = load_label_tables(labels, scores.keys())
    response = tables.get(EV.RESPONSE_TABLE, pd.DataFrame())
    variant = ", ".join(sorted(set(response[EV.COL_VARIANT]))) if EV.COL_VARIANT in response else ""
    summary = fidelity.json(FI.FIDELITY_SUMMARY) if fidelity is not None else None
    return build_report(tables, risk, predictions, windows, frame_getter(frames), samples,
                        title=f"DROID report — {variant or '?'}", fidelity=summary)


def run(ctx: StageContext) -> dict:
    scores = ctx.inputs["score"]
    if not scores:
        raise ValueError("report: no score artifact among the val/test clips (is any clip in those splits?)")
    report = render(ctx.inputs["evaluate"], scores, ctx.inputs.get("labels", {}), ctx.inputs.get("frames"),
                    ctx.params.samples, ctx.inputs.get("fidelity"))
    for name, data in report.files().items():
        ctx.out.write_bytes(name, data)
    return {"figures": len(report.figures), "session_pages": len(report.pages), "html_bytes": len(report.html)}


STAGE = Stage(
    name="report",
    run=run,
    version="1",
    # `fidelity` is there only where the catalog renders counterfactual clips (a fan-in stage
    # reads the inputs that have a task); the page then shows its table
    inputs=("evaluate", "score", "labels", "frames", "fidelity"),
    params=ReportParams,
    fan_in=True,
    splits=("val", "test"),
    schema_version=RP.SCHEMA_VERSION,
    description="the HTML report and its figures, drawn from the evaluate and score tables (and fidelity, where present)",
)
