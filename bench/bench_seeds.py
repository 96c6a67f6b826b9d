"""Held-out quality across training seeds: how much of a result is the seed?

Runs the catalog's pipeline up to `evaluate` once per training seed (the
perception caches are shared, only train/score/evaluate run per seed) and
prints, per seed, on the test sessions: Test1 response metrics of the model
next to the best constant predictor and the ego-kinematics baseline (fitted on
val), and for the test2 set the mAcc of every method with its 95 % event
bootstrap interval, the paired difference Causation − {Correlation, nearest,
largest_box} with its interval, and the mean placebo Δ P(go); then mean,
standard deviation and minimum over seeds.

    .venv/bin/python bench/bench_seeds.py                          # the demo catalog, seeds 0 1 2
    .venv/bin/python bench/bench_seeds.py --catalog bench_catalog.yaml --seeds 0 1 --scheduler local
    .venv/bin/python bench/bench_seeds.py --seeds 0 1 --train-params '{"config": "mobile"}' --label mobile

On the tiny config the spread is large (see README "Demo results"): quote
held-out numbers with their seed spread, not one run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from pipeline.api import Project  # noqa: E402
from schemas import evaluation as EV  # noqa: E402
from schemas import labels as LB  # noqa: E402
from schemas import scores as SC  # noqa: E402
from stages.evaluate import load_label_tables  # noqa: E402
from stages.report.ablations import merge_train_params  # noqa: E402


def held_out_stop_share(project: Project, split: str) -> float:
    labels = project.readers("labels")
    windows, _ = load_label_tables(labels, labels.keys())
    responses = windows.loc[(windows[LB.COL_SPLIT] == split) & (windows[LB.COL_RESPONSE] >= 0), LB.COL_RESPONSE]
    return float(np.mean(responses == LB.RESPONSE_STOP)) if len(responses) else float("nan")


def seed_row(project: Project, seed: int, wall_s: float, test2_set: str = EV.SET_DEFAULT) -> dict:
    evaluation = project.reader("evaluate")
    response = evaluation.table(EV.RESPONSE_TABLE).to_pandas()
    response = response[(response[EV.COL_SPLIT] == EV.SPLIT_TEST) & (response[EV.COL_LABEL_OFFSET] == 0)]
    by_method = response.set_index(EV.COL_METHOD)
    droid = evaluation.table(EV.DROID_TABLE).to_pandas()
    droid = droid[(droid[EV.COL_SPLIT] == EV.SPLIT_TEST) & (droid[EV.COL_SET] == test2_set)
                  & (droid[EV.COL_SUBSET] == EV.SUBSET_ALL)]
    overall = droid[droid[EV.COL_SCENARIO] == EV.SCENARIO_ALL].set_index(EV.COL_METHOD)
    paired = evaluation.table(EV.PAIRED_TABLE).to_pandas()
    paired = paired[(paired[EV.COL_SPLIT] == EV.SPLIT_TEST) & (paired[EV.COL_SET] == test2_set)
                    & (paired[EV.COL_SUBSET] == EV.SUBSET_ALL) & (paired[EV.COL_SCENARIO] == EV.SCENARIO_ALL)
                    & (paired[EV.COL_METHOD] == SC.METHOD_CAUSATION)].set_index(EV.COL_BASELINE)
    placebo = evaluation.table(EV.PLACEBO_TABLE).to_pandas()
    placebo = placebo[(placebo[EV.COL_SPLIT] == EV.SPLIT_TEST) & (placebo[EV.COL_SET] == test2_set)]
    stop = held_out_stop_share(project, LB.SPLIT_TEST1)
    model = by_method.loc[EV.RESPONSE_METHOD_MODEL]
    row = {
        "seed": seed, "wall_s": round(wall_s, 1), "test2_set": test2_set,
        "micro_acc": model[EV.COL_MICRO_ACCURACY], "macro_acc": model[EV.COL_MACRO_ACCURACY],
        "response_map": model[EV.COL_RESPONSE_MAP], "stop_auc": model[EV.COL_STOP_AUC],
        "best_constant_acc": max(stop, 1 - stop),
        "kinematics_stop_auc": by_method.loc[EV.RESPONSE_METHOD_KINEMATICS, EV.COL_STOP_AUC],
        "kinematics_macro_acc": by_method.loc[EV.RESPONSE_METHOD_KINEMATICS, EV.COL_MACRO_ACCURACY],
        "test2_frames": int(overall[EV.COL_WINDOWS].max()) if len(overall) else 0,
        "placebo_mean_delta": float(placebo[EV.COL_MEAN_PLACEBO_DELTA].iloc[0]) if len(placebo) else np.nan,
    }
    for method in SC.METHODS:
        for suffix in ("", EV.LO, EV.HI):
            row[f"macc_{method}{suffix}"] = float(overall[EV.COL_MACC + suffix].get(method, np.nan))
    for method in SC.OPTIONAL_METHODS:   # only where the risk table holds them (a variant's read-out)
        if method in overall.index:
            for suffix in ("", EV.LO, EV.HI):
                row[f"macc_{method}{suffix}"] = float(overall[EV.COL_MACC + suffix].get(method, np.nan))
    for other in (SC.METHOD_CORRELATION, SC.METHOD_NEAREST, SC.METHOD_LARGEST_BOX):
        for suffix in ("", EV.LO, EV.HI):
            row[f"causation_minus_{other}{suffix}"] = float(paired[EV.COL_DIFF_MACC + suffix].get(other, np.nan))
    if SC.METHOD_SINGLE_SHOT in overall.index:
        row.update(single_shot_agreement(project, evaluation, test2_set))
        mine = evaluation.table(EV.PAIRED_TABLE).to_pandas()
        mine = mine[(mine[EV.COL_SPLIT] == EV.SPLIT_TEST) & (mine[EV.COL_SET] == test2_set)
                    & (mine[EV.COL_SUBSET] == EV.SUBSET_ALL) & (mine[EV.COL_SCENARIO] == EV.SCENARIO_ALL)
                    & (mine[EV.COL_METHOD] == SC.METHOD_SINGLE_SHOT)].set_index(EV.COL_BASELINE)
        for other in (SC.METHOD_CAUSATION, SC.METHOD_NEAREST, SC.METHOD_LARGEST_BOX):
            for suffix in ("", EV.LO, EV.HI):
                row[f"single_shot_minus_{other}{suffix}"] = float(mine[EV.COL_DIFF_MACC + suffix].get(other, np.nan))
    return row


def single_shot_agreement(project: Project, evaluation, test2_set: str) -> dict:
    """Top-1 agreement and Kendall tau of the single-shot head with causal inference on the test
    sessions' `test2_set` windows, and what its training stage says it cost."""
    from schemas import train as TR
    from stages.driver_model.checkpoint import read_metadata
    from stages.metrics.rank_agreement import rank_agreement

    risk = evaluation.table(EV.RISK_SCORES_ALL_TABLE).to_pandas()
    labels = project.readers("labels")
    windows, _ = load_label_tables(labels, labels.keys())
    flag = LB.TEST2_SETS[test2_set]
    keep = windows.loc[(windows[LB.COL_SPLIT] == LB.SPLIT_TEST1) & windows[flag].astype(bool),
                       [LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME]]
    risk = risk.merge(keep.drop_duplicates(), left_on=[SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME],
                      right_on=[LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME])
    a = rank_agreement(risk, SC.METHOD_SINGLE_SHOT, SC.METHOD_CAUSATION)
    _, extra = read_metadata(project.reader("train").local_path(TR.CHECKPOINT_FILE))
    facts = extra.get(TR.EXTRA_SINGLE_SHOT, {})
    return {"single_shot_windows": a.windows, "single_shot_top1": a.top1, "single_shot_top1_lo": a.top1_lo,
            "single_shot_top1_hi": a.top1_hi, "single_shot_kendall_tau": a.kendall_tau,
            "single_shot_kendall_tau_lo": a.kendall_tau_lo, "single_shot_kendall_tau_hi": a.kendall_tau_hi,
            "single_shot_distil_windows": facts.get(TR.SINGLE_SHOT_WINDOWS, np.nan),
            "single_shot_teacher_s": facts.get(TR.SINGLE_SHOT_TEACHER_SECONDS, np.nan),
            "single_shot_fit_s": facts.get(TR.SINGLE_SHOT_FIT_SECONDS, np.nan)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--catalog", default="data_catalog.yaml")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--scheduler", default="sync", help="sync | local | tcp://host:port")
    ap.add_argument("--tables", action="store_true", help="also print the paper's tables of every seed")
    ap.add_argument("--train-params", default="{}", help="JSON train params merged over the catalog's")
    ap.add_argument("--label", default="", help="a name printed with every row (the setting measured)")
    ap.add_argument("--set", default=EV.SET_DEFAULT, help="the Test2 set of the method rows (test2, test2_mid, "
                    "test2_dense where the catalog's score stage covers it)")
    args = ap.parse_args()
    train_params = json.loads(args.train_params)
    base = Project.load(args.catalog)
    rows = []
    for seed in args.seeds:
        project = Project.from_dict(merge_train_params(base.catalog.raw, {**train_params, "seed": seed}),
                                    base_dir=base.catalog.base_dir)
        t0 = time.perf_counter()
        report = project.run(until="evaluate", scheduler=args.scheduler)
        if not report.ok:
            raise SystemExit(f"seed {seed}: pipeline failed: {report.failures[:3]}")
        rows.append({"setting": args.label, **seed_row(project, seed, time.perf_counter() - t0, args.set)})
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in rows[-1].items()}), flush=True)
        if args.tables:
            from stages.results import summary_text

            print(f"===== training seed {seed}: test sessions =====\n{summary_text(project)}", flush=True)
    table = pd.DataFrame(rows).set_index("seed")
    with pd.option_context("display.width", 200, "display.precision", 3, "display.max_columns", None):
        print(f"setting {args.label!r}, train params {train_params}: mean / std / min over seeds {args.seeds}")
        print(table.drop(columns=["wall_s", "setting", "test2_set"]).agg(["mean", "std", "min"]).T)


if __name__ == "__main__":
    main()
