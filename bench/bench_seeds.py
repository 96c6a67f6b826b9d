"""Held-out quality across training seeds: how much of a result is the seed?

Runs the catalog's pipeline up to `evaluate` once per training seed (the
perception caches are shared, only train/score/evaluate run per seed) and
prints, per seed, the Test1 response metrics on the held-out sessions next to
the constant-predictor baselines, and the Test2 mAcc of Causation, Correlation
and Random; then mean and standard deviation over seeds.

    .venv/bin/python bench/bench_seeds.py                          # the demo catalog, seeds 0 1 2
    .venv/bin/python bench/bench_seeds.py --catalog my.yaml --seeds 0 1 2 3 4 --scheduler local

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
from pipeline.stage import ALL_CLIPS  # noqa: E402
from schemas import evaluation as EV  # noqa: E402
from schemas import labels as LS  # noqa: E402
from schemas import scores as SC  # noqa: E402
from schemas import train as TS  # noqa: E402
from stages.evaluate import load_label_tables  # noqa: E402
from stages.report.cli import merge_train_params  # noqa: E402


def held_out_stop_share(project: Project, split: str) -> float:
    labels = project.readers("labels")
    windows, _ = load_label_tables(labels, labels.keys())
    responses = windows.loc[(windows[LS.COL_SPLIT] == split) & (windows[LS.COL_RESPONSE] >= 0), LS.COL_RESPONSE]
    return float(np.mean(responses == LS.RESPONSE_STOP)) if len(responses) else float("nan")


def seed_row(project: Project, seed: int, wall_s: float) -> dict:
    val = project.reader("train", ALL_CLIPS).table(TS.VALIDATION_TABLE).to_pandas()
    m = dict(zip(val[TS.COL_METRIC], val[TS.COL_VALUE]))
    stop = held_out_stop_share(project, str(val[TS.COL_SPLIT].iloc[0]))
    droid = project.reader("evaluate").table(EV.DROID_TABLE).to_pandas()
    overall = droid[droid[EV.COL_SCENARIO] == EV.SCENARIO_ALL].set_index(EV.COL_METHOD)[EV.COL_MACC]
    return {
        "seed": seed, "wall_s": round(wall_s, 1),
        "micro_acc": m[TS.METRIC_MICRO_ACCURACY], "macro_acc": m[TS.METRIC_MACRO_ACCURACY],
        "response_map": m[TS.METRIC_RESPONSE_MAP], "perplexity": m[TS.METRIC_PERPLEXITY],
        "train_majority_acc": m[TS.METRIC_MAJORITY_ACCURACY], "best_constant_acc": max(stop, 1 - stop),
        **{f"test2_macc_{method}": float(overall.get(method, np.nan)) for method in SC.METHODS},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--catalog", default="data_catalog.yaml")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--scheduler", default="sync", help="sync | local | tcp://host:port")
    args = ap.parse_args()
    base = Project.load(args.catalog)
    rows = []
    for seed in args.seeds:
        project = Project.from_dict(merge_train_params(base.catalog.raw, {"seed": seed}),
                                    base_dir=base.catalog.base_dir)
        t0 = time.perf_counter()
        report = project.run(until="evaluate", scheduler=args.scheduler)
        if not report.ok:
            raise SystemExit(f"seed {seed}: pipeline failed: {report.failures[:3]}")
        rows.append(seed_row(project, seed, time.perf_counter() - t0))
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in rows[-1].items()}), flush=True)
    table = pd.DataFrame(rows).set_index("seed")
    with pd.option_context("display.width", 200, "display.precision", 3, "display.max_columns", None):
        print(table.drop(columns=["wall_s"]).agg(["mean", "std", "min"]).T)


if __name__ == "__main__":
    main()
