"""`pipeline ablate`: train, score and evaluate the paper's variants, then write Tables 2-5.

``run_ablations(raw_catalog, base_dir, names, out_dir)`` runs the pipeline once per
named ablation on the same catalog with the `train` params overridden
(``Project.from_dict``).  Every variant shares the store: perception caches are built
once, and a variant already trained is not trained again (two names with the same
overrides, e.g. ``gcn_trn`` and ``no_augmentation``, are one training).

The rows follow the paper exactly:

* Table 2 (driver response, rows 1-8): I3D + LSTM, + multi-head, pixel-level and
  object-level attention (all four I3D + LSTM from Mixed_5c), GCN, GCN + multi-head,
  GCN + TRN head, GCN + TRN head + augmentation.  Rows 1-7 train without intervention
  augmentation; intention mAP is "/" for variants without an intention head.
* Table 3 (ablations): its reference row is Table 2 row 7 (GCN + TRN, no augmentation),
  so the graph and spatial rows train without augmentation too.
* Table 4 (risk object identification, mAcc per scenario): Random, driver attention
  (the user's saliency maps, score.params.saliency_dir), object- and pixel-level
  attention (their variants' read-outs), GCN, GCN + TRN, GCN + TRN + augmentation
  (causal inference), then this project's proximity baselines and the category-aware
  intervention (`category_balanced`: row 8 with `removal_sampling: balanced`) and the
  single-shot risk head (`single_shot`: row 8 plus the head, stage 3 of
  stages/training/distill.py, distilled onto row 8's saved model, so `droid` runs first
  where it is not named), marked as beyond the paper; then, SynthHDD only and marked as
  using synthetic truth, counterfactual-supervised training beside its reference
  (`placebo`: row 8 with placebo holes, the catalogs' default): `counterfactual_masking`
  (`augment: counterfactual`, Stop windows lose an object by masking, labelled by the truth),
  `counterfactual_masking_decoys` (the same, each branch also cutting a decoy of the other's object) and
  `counterfactual_rendered` (placebo plus the rendered `removed` windows of train sessions, the
  synth source's counterfactual_train_frames set by SOURCE_OVERRIDES).  Without a synth source
  in the catalog the SynthHDD-only rows are left out of the default set and are a clear error
  when named.
* Table 5 (causation vs correlation per variant): Acc@0.5, Acc@0.75, mAcc per scenario.

Every number is on the test sessions, Test2 = the `test2` set (one frame per event and
risk object), all frames; accuracies carry their 95 % event-bootstrap interval and the
response metrics their session-bootstrap interval (schemas/evaluation.py).  A row whose
variant was not run is left out; a cell without data is "—".

Outputs under ``out_dir``: ABLATION_TABLE (Parquet + CSV, one row per ablation: its
metrics and what it cost: train seconds, score seconds summed over clips) and
``paper_table{2,3,4,5}.csv`` plus ``paper_tables.md`` (all four as text).
"""
from __future__ import annotations

import copy
import json
import os
import typing
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import click

if typing.TYPE_CHECKING:  # pandas is imported where a command runs: declaring the CLI stays light
    import pandas as pd

from schemas import evaluation as EV
from schemas import scores as SC
from schemas import train as TR
from schemas.hdd_layout import TEST2_CAUSES

NO_AUG = {"augment": False}
ABLATIONS: dict[str, dict[str, Any]] = {
    "i3d_lstm": {"variant": "i3d_lstm", **NO_AUG},
    "i3d_lstm_multihead": {"variant": "i3d_lstm_multihead", **NO_AUG},
    "pixel_attention": {"variant": "pixel_attention", **NO_AUG},
    "object_attention": {"variant": "object_attention", **NO_AUG},
    "gcn": {"variant": "gcn", **NO_AUG},
    "gcn_multihead": {"variant": "gcn_multihead", **NO_AUG},
    "gcn_trn": {"variant": "gcn_trn", **NO_AUG},
    "droid": {"variant": "droid", "augment": True},
    # Table 3: one change to its reference row, Table 2 row 7 (GCN + TRN, no augmentation)
    "ego_stuff_only": {"variant": "gcn_trn", **NO_AUG, "model_overrides": {"use_thing": False}},
    "ego_thing_only": {"variant": "gcn_trn", **NO_AUG, "model_overrides": {"use_stuff": False}},
    "no_spatial": {"variant": "gcn_trn", **NO_AUG, "model_overrides": {"use_spatial": False}},
    "no_augmentation": {"variant": "gcn_trn", **NO_AUG},   # = gcn_trn: the same training
    # beyond the paper (section 7.3.3's proposal): Table 2 row 8 with class-balanced removals
    "category_balanced": {"variant": "droid", "augment": True, "removal_sampling": "balanced"},
    # beyond the paper (sections 7.4 / 8): row 8 plus the single-shot risk head distilled from its causal
    # inference (stage 3, on row 8's saved model: WARM_STARTS); its causation rows equal row 8's
    "single_shot": {"variant": "droid", "augment": True, "model_overrides": {"single_shot": True}},
    # beyond the paper, SynthHDD only (its counterfactual truth): row 8 with placebo holes (the catalogs'
    # default, the reference of the two below), then Stop windows whose object is removed labelled by the
    # truth, by masking or by rendering the windows without it (stages/training/augment.py, stages/train.py)
    "placebo": {"variant": "droid", "augment": "placebo"},
    "counterfactual_masking": {"variant": "droid", "augment": "counterfactual"},
    # the same with a decoy of the other branch's object, so Go and Stop rows cut holes of the same sizes
    "counterfactual_masking_decoys": {"variant": "droid", "augment": "counterfactual", "counterfactual_decoys": True},
    "counterfactual_rendered": {"variant": "droid", "augment": "placebo", "counterfactual_windows": True},
}
# ablations that start from another's trained model and run only their own training stage: the
# single-shot head is built last and draws no random numbers, and stage 3 draws its batches by
# step (stages/training/distill.py), so distilling it onto row 8's saved model gives the model a
# full `single_shot` training would, one training fewer
WARM_STARTS: dict[str, str] = {"single_shot": "droid"}
WARM_START_PARAMS = {"stage1_iters": 0, "stage2_iters": 0}
# ablations that need SynthHDD's counterfactual truth, and what each sets on every synth source
SYNTH_ONLY = ("counterfactual_masking", "counterfactual_masking_decoys", "counterfactual_rendered")
SOURCE_OVERRIDES: dict[str, dict[str, Any]] = {"counterfactual_rendered": {"counterfactual_train_frames": 60}}

# what every ablation scores: Tables 2-5 read the Test1 predictions and the test2 / test2_mid
# interventions, not the dense set, the frame-level windows or the placebos (about a third of
# the scoring cost on the benchmark catalog); `catalog_scoring=True` keeps the catalog's params
ABLATION_SCORE_PARAMS = {"windows": "test2", "frame_stride": 0, "placebo": False}

TABLE2_ROWS = (("1. I3D + LSTM", "i3d_lstm"), ("2. I3D + LSTM + Multi-head", "i3d_lstm_multihead"),
               ("3. Pixel-level Attention", "pixel_attention"), ("4. Object-level Attention", "object_attention"),
               ("5. GCN", "gcn"), ("6. GCN + Multi-head", "gcn_multihead"), ("7. GCN + TRN Head", "gcn_trn"),
               ("8. GCN + TRN Head + Data Augmentation", "droid"))
TABLE3_ROWS = (("Intention Modeling", "Without intention modeling", "gcn"),
               ("Intention Modeling", "Multi-head", "gcn_multihead"),
               ("Intention Modeling", "TRN Head", "gcn_trn"),
               ("Different Graphs", "Ego-Stuff Graph", "ego_stuff_only"),
               ("Different Graphs", "Ego-Thing Graph", "ego_thing_only"),
               ("Different Graphs", "Ego-Thing Graph + Ego-Stuff Graph", "gcn_trn"),
               ("Spatial Modeling", "Appearance Relation", "no_spatial"),
               ("Spatial Modeling", "Appearance + Spatial Relation", "gcn_trn"),
               ("Data Augmentation", "Without Augmentation", "gcn_trn"),
               ("Data Augmentation", "With Augmentation", "droid"))
# (row label, ablation whose run holds the method, method); the model-free rows take any run
TABLE4_ROWS = (("Random Selection", None, SC.METHOD_RANDOM),
               ("Driver's Attention Prediction", None, SC.METHOD_DRIVER_ATTENTION),
               ("Object-level Attention", "object_attention", SC.METHOD_OBJECT_ATTENTION),
               ("Pixel-level Attention", "pixel_attention", SC.METHOD_PIXEL_ATTENTION),
               ("GCN", "gcn", SC.METHOD_CAUSATION),
               ("GCN + TRN Head", "gcn_trn", SC.METHOD_CAUSATION),
               ("GCN + TRN Head + Data Augmentation", "droid", SC.METHOD_CAUSATION),
               ("nearest (beyond the paper)", None, SC.METHOD_NEAREST),
               ("largest_box (beyond the paper)", None, SC.METHOD_LARGEST_BOX),
               ("GCN + TRN Head + Category-aware Augmentation (beyond the paper)", "category_balanced",
                SC.METHOD_CAUSATION),
               ("Single-shot Risk Head, distilled from row 8's causal inference (beyond the paper)", "single_shot",
                SC.METHOD_SINGLE_SHOT),
               ("GCN + TRN Head + Placebo Augmentation (beyond the paper)", "placebo", SC.METHOD_CAUSATION),
               ("GCN + TRN Head + Placebo + Counterfactual-supervised Masking (beyond the paper; SynthHDD truth)",
                "counterfactual_masking", SC.METHOD_CAUSATION),
               ("GCN + TRN Head + Placebo + Counterfactual-supervised Masking with Decoys (beyond the paper; "
                "SynthHDD truth)", "counterfactual_masking_decoys", SC.METHOD_CAUSATION),
               ("GCN + TRN Head + Placebo + Rendered Counterfactual Windows (beyond the paper; SynthHDD truth)",
                "counterfactual_rendered", SC.METHOD_CAUSATION))
# (row label, augmentation, causal inference, ablation, method)
TABLE5_ROWS = (("I3D + LSTM", False, True, "i3d_lstm", SC.METHOD_CAUSATION),
               ("GCN", False, True, "gcn", SC.METHOD_CAUSATION),
               ("GCN + Multi-head", False, True, "gcn_multihead", SC.METHOD_CAUSATION),
               ("GCN + TRN Head", False, True, "gcn_trn", SC.METHOD_CAUSATION),
               ("GCN + TRN Head", True, False, "droid", SC.METHOD_CORRELATION),
               ("GCN + TRN Head", True, True, "droid", SC.METHOD_CAUSATION))
SCENARIOS = (*TEST2_CAUSES, EV.SCENARIO_ALL)
TABLE_FILES = {2: "paper_table2.csv", 3: "paper_table3.csv", 4: "paper_table4.csv", 5: "paper_table5.csv"}
TEXT_FILE = "paper_tables.md"


@dataclass
class AblationResult:
    """What one ablation's evaluate artifact says (test split), and what it cost."""

    name: str
    variant: str
    response: dict             # Table 2 row of the model at the label frame ({} if none)
    droid: "pd.DataFrame"      # DROID_TABLE rows: test split, test2 set, all frames
    train_seconds: float
    score_seconds: float


def merge_train_params(raw: Mapping, overrides: Mapping[str, Any], stage: str = "train") -> dict:
    """A deep copy of catalog `raw` with `overrides` merged into {stage}.params (model_overrides merged
    key by key)."""
    raw = copy.deepcopy(dict(raw))
    stages = raw.setdefault("stages", {}) or {}
    raw["stages"] = stages
    train = stages.setdefault(stage, {}) or {}
    stages[stage] = train
    params = dict(train.get("params") or {})
    for key, value in overrides.items():
        if key == "model_overrides":
            params[key] = {**dict(params.get(key) or {}), **dict(value)}
        else:
            params[key] = value
    train["params"] = params
    return raw


def _is_synth(source) -> bool:
    return (source or {}).get("kind") == "synth"   # not a column: a catalog source's key


def has_synth_source(raw: Mapping) -> bool:
    return any(_is_synth(src) for src in (raw.get("sources") or {}).values())


def default_ablations(raw: Mapping) -> list[str]:
    """Every ablation, less the SynthHDD-only ones where the catalog has no synth source."""
    return [n for n in ABLATIONS if n not in SYNTH_ONLY or has_synth_source(raw)]


def merge_source_params(raw: Mapping, overrides: Mapping[str, Any]) -> dict:
    """A deep copy of catalog `raw` with `overrides` set on every synth source."""
    raw = copy.deepcopy(dict(raw))
    for name, src in (raw.get("sources") or {}).items():
        if _is_synth(src):
            raw["sources"][name] = {**src, **overrides}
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


def _seconds(reader) -> float:
    try:
        return float(reader.manifest.get("timings", {}).get("seconds", float("nan")))
    except (AttributeError, TypeError, ValueError):
        return float("nan")


def collect(name: str, project) -> AblationResult:
    response, droid = main_rows(project.reader("evaluate"))
    resp = response.iloc[0].to_dict() if len(response) else {}
    variant = str(resp.get(EV.COL_VARIANT) or ABLATIONS[name]["variant"])  # not a column: a train param
    score = sum(_seconds(r) for r in project.readers("score").values())
    return AblationResult(name, variant, resp, droid.reset_index(drop=True), _seconds(project.reader("train")), score)


def ablation_row(result: AblationResult, overrides: Mapping) -> dict:
    """One row of ABLATION_TABLE: the response metrics, causation and correlation mAcc per scenario, cost."""
    row: dict[str, Any] = {EV.COL_ABLATION: result.name,
                           EV.COL_TRAIN_OVERRIDES: json.dumps(dict(overrides), sort_keys=True),
                           EV.COL_VARIANT: result.variant}
    for col in (EV.COL_WINDOWS, EV.COL_PERPLEXITY, EV.COL_MACRO_ACCURACY, EV.COL_MICRO_ACCURACY,
                EV.COL_RESPONSE_MAP, EV.COL_INTENTION_MAP):
        if col in result.response:
            row[col] = result.response[col]
    if not _has_intention_head(result.variant):
        # every model has stage 1's intention classifier, but only the multi-head and TRN heads use
        # and train it in stage 2: the number is of no output of the variant (Table 2: "/", the paper's)
        row[EV.COL_INTENTION_MAP] = float("nan")
    droid = result.droid.set_index([EV.COL_METHOD, EV.COL_SCENARIO]) if len(result.droid) else None
    for method in (SC.METHOD_CAUSATION, SC.METHOD_CORRELATION):
        for scenario in SCENARIOS:
            if droid is not None and (method, scenario) in droid.index:
                row[f"{method}/{scenario}/{EV.COL_MACC}"] = float(droid.loc[(method, scenario), EV.COL_MACC])
        if droid is not None and (method, EV.SCENARIO_ALL) in droid.index:
            row[f"{method}/{EV.SCENARIO_ALL}/{EV.COL_ACC_50}"] = float(droid.loc[(method, EV.SCENARIO_ALL),
                                                                               EV.COL_ACC_50])
    row[EV.COL_TRAIN_SECONDS], row[EV.COL_SCORE_SECONDS] = result.train_seconds, result.score_seconds
    return row


# ------------------------------------------------------------------ paper tables ----

def _has_intention_head(variant: str) -> bool:
    from stages.driver_model.config import ModelConfig
    return ModelConfig(variant=variant).joint_intention


def _metric(d: Mapping, col: str) -> str:
    from stages.report.paper_tables import with_interval
    return with_interval(d.get(col), d.get(col + EV.LO), d.get(col + EV.HI))


def table2(results: Mapping[str, AblationResult]) -> pd.DataFrame:
    import pandas as pd

    rows = []
    for label, name in TABLE2_ROWS:
        if name not in results:
            continue
        r = results[name]
        d = r.response
        rows.append({"model": label, "n": int(d.get(EV.COL_WINDOWS, 0) or 0),
                     "sessions": int(d.get(EV.COL_SESSIONS, 0) or 0),
                     "perplexity": _metric(d, EV.COL_PERPLEXITY), "macro accuracy": _metric(d, EV.COL_MACRO_ACCURACY),
                     "micro accuracy": _metric(d, EV.COL_MICRO_ACCURACY),
                     "response mAP": _metric(d, EV.COL_RESPONSE_MAP),
                     "intention mAP": _metric(d, EV.COL_INTENTION_MAP) if _has_intention_head(r.variant) else "/"})
    return pd.DataFrame(rows)


def table3(results: Mapping[str, AblationResult]) -> pd.DataFrame:
    import pandas as pd

    rows = [{"group": group, "model": label, "n": int(results[name].response.get(EV.COL_WINDOWS, 0) or 0),
             "perplexity": _metric(results[name].response, EV.COL_PERPLEXITY),
             "macro accuracy": _metric(results[name].response, EV.COL_MACRO_ACCURACY)}
            for group, label, name in TABLE3_ROWS if name in results]
    return pd.DataFrame(rows)


def _droid_row(result: AblationResult, method: str):
    d = result.droid
    sub = d[d[EV.COL_METHOD] == method] if len(d) else d
    return sub.set_index(EV.COL_SCENARIO) if len(sub) else None


def _cell(block, scenario: str, col: str) -> str:
    from stages.report.paper_tables import DASH, with_interval
    if block is None or scenario not in block.index:
        return DASH
    r = block.loc[scenario]
    if not r[EV.COL_WINDOWS]:
        return DASH
    return with_interval(r[col], r[col + EV.LO], r[col + EV.HI])


def _any_run(results: Mapping[str, AblationResult], method: str) -> AblationResult | None:
    """The run that holds a model-free method: the full model's if it ran, else the first that has it."""
    order = ["droid"] + [n for n in results if n != "droid"]
    for name in order:
        if name in results and _droid_row(results[name], method) is not None:
            return results[name]
    return None


def table4(results: Mapping[str, AblationResult]) -> pd.DataFrame:
    import pandas as pd

    rows = []
    for label, name, method in TABLE4_ROWS:
        run = results.get(name) if name is not None else _any_run(results, method)
        block = _droid_row(run, method) if run is not None else None
        if block is None:
            continue
        n = {s: int(block.loc[s, EV.COL_WINDOWS]) if s in block.index else 0 for s in SCENARIOS}
        rows.append({"model": label, "run": run.name,
                     **{f"{s} mAcc": _cell(block, s, EV.COL_MACC) for s in SCENARIOS},
                     "n": " / ".join(str(n[s]) for s in SCENARIOS)})
    return pd.DataFrame(rows)


def table5(results: Mapping[str, AblationResult]) -> pd.DataFrame:
    import pandas as pd

    rows = []
    for label, augment, causal, name, method in TABLE5_ROWS:
        if name not in results:
            continue
        block = _droid_row(results[name], method)
        row = {"model": label, "augmentation": "yes" if augment else "no", "causal inference": "yes" if causal else "no"}
        for s in TEST2_CAUSES:
            for col, head in ((EV.COL_ACC_50, "Acc0.5"), (EV.COL_ACC_75, "Acc0.75"), (EV.COL_MACC, "mAcc")):
                row[f"{s} {head}"] = _cell(block, s, col)
        rows.append(row)
    return pd.DataFrame(rows)


def with_aliases(results: Mapping[str, AblationResult]) -> dict[str, AblationResult]:
    """``results`` plus every ablation with the same train overrides as one that ran (``no_augmentation``
    is ``gcn_trn``'s training: one run fills both names' rows)."""
    out = dict(results)
    for name, overrides in ABLATIONS.items():
        if name not in out:
            same = [n for n in results if ABLATIONS.get(n) == overrides]
            if same:
                out[name] = results[same[0]]
    return out


def paper_tables(results: Mapping[str, AblationResult]) -> dict[int, pd.DataFrame]:
    results = with_aliases(results)
    return {2: table2(results), 3: table3(results), 4: table4(results), 5: table5(results)}


def tables_text(tables: Mapping[int, pd.DataFrame]) -> str:
    from stages.report.paper_tables import text_table
    titles = {2: "Table 2 - driver response (test sessions, Test1 windows; [95% interval by session])",
              3: "Table 3 - ablations (reference: Table 2 row 7, no augmentation)",
              4: "Table 4 - risk object identification, mAcc on test2 (one frame per event and risk object; "
                 "[95% interval by event]; n per scenario)",
              5: "Table 5 - causal inference per variant (test2)"}
    parts = []
    for k in (2, 3, 4, 5):
        df = tables.get(k)
        parts.append(f"{titles[k]}\n\n{text_table(df) if df is not None and len(df) else '(no rows: run its variants)'}")
    return "\n\n".join(parts) + "\n"


def run_ablations(raw: Mapping, base_dir: str, names: Sequence[str], out_dir: str, scheduler: str = "sync",
                  echo=print, catalog_scoring: bool = False) -> pd.DataFrame:
    """Train + score + evaluate each named ablation; write ABLATION_TABLE and Tables 2-5 under out_dir.

    The tables are rewritten after every ablation, so a run stopped or failed part way (the
    benchmark's set takes hours) leaves those of the ablations done so far.  Scoring uses
    ABLATION_SCORE_PARAMS over the catalog's unless ``catalog_scoring``.  An ablation in
    WARM_STARTS trains from its base's checkpoint (the base runs first, ablation_order), and
    its train seconds are its own stage's only."""
    from pipeline.api import Project

    if not names:
        raise click.BadParameter("no ablations to run")
    unknown = [n for n in names if n not in ABLATIONS]
    if unknown:
        raise click.BadParameter(f"unknown ablation(s) {unknown}; known: {', '.join(ABLATIONS)}")
    synthetic = [n for n in names if n in SYNTH_ONLY]
    if synthetic and not has_synth_source(raw):
        raise click.BadParameter(f"ablation(s) {synthetic} train with SynthHDD's counterfactual truth: the catalog "
                                 f"has no synth source")
    results: dict[str, AblationResult] = {}
    projects: dict[str, Any] = {}
    rows: list[dict] = []
    for name in ablation_order(names):
        overrides = dict(ABLATIONS[name])
        if name in WARM_STARTS:
            base = projects[WARM_STARTS[name]]   # ablation_order ran it first
            overrides.update(WARM_START_PARAMS, init_checkpoint=base.reader("train").local_path(TR.CHECKPOINT_FILE))
        catalog = merge_train_params(merge_source_params(raw, SOURCE_OVERRIDES.get(name, {})), overrides)
        if not catalog_scoring:
            catalog = merge_train_params(catalog, ABLATION_SCORE_PARAMS, stage="score")
        project = Project.from_dict(catalog, base_dir=base_dir)
        echo(f"[ablate] {name}: train params {json.dumps(overrides, sort_keys=True)}")
        report = project.run(until="evaluate", scheduler=scheduler)
        if not report.ok:
            failed = ", ".join(f"{r.get('stage')}/{r.get('clip_id')}" for r in report.failures[:5])  # not a column: task results
            raise click.ClickException(f"ablation {name!r}: pipeline failed ({failed})")
        projects[name] = project
        results[name] = collect(name, project)
        rows.append(ablation_row(results[name], overrides))
        table = write_tables(rows, results, out_dir)
    return table


def ablation_order(names: Sequence[str]) -> list[str]:
    """``names`` in order, each once, with the ablation a warm start needs (WARM_STARTS) run just
    before it where it is not named earlier: its row is in the tables too."""
    order: list[str] = []
    for name in names:
        base = WARM_STARTS.get(name)
        if base is not None and base not in order:
            order.append(base)
        if name not in order:
            order.append(name)
    return order


def write_tables(rows: Sequence[Mapping], results: Mapping[str, AblationResult], out_dir: str) -> pd.DataFrame:
    """ABLATION_TABLE (Parquet + CSV) of ``rows`` and Tables 2-5 of ``results`` under out_dir."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipeline.local_files import replace_file

    # each file replaced whole: a run killed while writing leaves the previous tables intact
    table = pd.DataFrame(list(rows))   # replace_file creates out_dir
    parquet = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pandas(table, preserve_index=False), parquet)
    replace_file(os.path.join(out_dir, f"{EV.ABLATION_TABLE}.parquet"), parquet.getvalue().to_pybytes())
    replace_file(os.path.join(out_dir, f"{EV.ABLATION_TABLE}.csv"), table.to_csv(index=False).encode())
    tables = paper_tables(results)
    for k, df in tables.items():
        replace_file(os.path.join(out_dir, TABLE_FILES[k]), df.to_csv(index=False).encode())
    replace_file(os.path.join(out_dir, TEXT_FILE), tables_text(tables).encode("utf-8"))
    return table
