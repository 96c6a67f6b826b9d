"""The two questions of examples/risk_scores_duckdb.py, with polars (lazy).

    python examples/risk_scores_polars.py EXPORT_DIR [--top 3] [--csv-dir OUT]

1. top_risk_objects: per session and object class, the objects with the highest causation
   risk score in windows where the model predicts Stop, and in how many of those windows the
   object was causation's pick;
2. disagreements: the windows where causation and correlation pick different objects.
"""
import argparse
import os

import polars as pl


def top_risk_objects(scores: pl.LazyFrame, top: int) -> pl.DataFrame:
    per_object = (
        scores.filter((pl.col("method") == "causation") & pl.col("candidate") & pl.col("predicted_stop"))
        .group_by("session", "class", "clip_id", "track_id")
        .agg(pl.col("risk_score").max().alias("max_risk"),
             (pl.col("rank") == 1).sum().alias("windows_picked"))
    )
    return (
        per_object.sort(["session", "class", "max_risk", "clip_id", "track_id"],
                        descending=[False, False, True, False, False])
        .group_by("session", "class", maintain_order=True).head(top)
        .collect()
    )


def disagreements(scores: pl.LazyFrame) -> pl.DataFrame:
    picks = scores.filter((pl.col("rank") == 1) & pl.col("candidate"))
    causation = picks.filter(pl.col("method") == "causation").select(
        "session", "clip_id", "window_end_frame", pl.col("track_id").alias("causation_pick"), "go_baseline", "test2")
    correlation = picks.filter(pl.col("method") == "correlation").select(
        "clip_id", "window_end_frame", pl.col("track_id").alias("correlation_pick"))
    return (
        causation.join(correlation, on=["clip_id", "window_end_frame"])
        .filter(pl.col("causation_pick") != pl.col("correlation_pick"))
        .select("session", "clip_id", "window_end_frame", "causation_pick", "correlation_pick",
                "go_baseline", "test2")
        .sort("session", "clip_id", "window_end_frame")
        .collect()
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("export_dir")
    parser.add_argument("--top", type=int, default=3, help="objects per session and class")
    parser.add_argument("--csv-dir", help="also write each answer as CSV here")
    args = parser.parse_args()
    scores = pl.scan_parquet(os.path.join(args.export_dir, "**", "*.parquet"), hive_partitioning=True)
    answers = {"top_risk_objects": top_risk_objects(scores, args.top), "disagreements": disagreements(scores)}
    for name, answer in answers.items():
        print(f"{name}:")
        print(answer)
        if args.csv_dir:
            os.makedirs(args.csv_dir, exist_ok=True)
            answer.write_csv(os.path.join(args.csv_dir, f"{name}.csv"))


if __name__ == "__main__":
    main()
