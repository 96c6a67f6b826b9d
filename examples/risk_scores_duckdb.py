"""Two questions an analyst asks of a risk-scores export, in DuckDB SQL.

    python examples/risk_scores_duckdb.py EXPORT_DIR [--top 3] [--csv-dir OUT]

EXPORT_DIR is what `pipeline export risk-scores --to EXPORT_DIR` wrote (its _README.md is the
data dictionary), e.g. an export of the demo's store:

    pipeline export risk-scores --to risk_export && python examples/risk_scores_duckdb.py risk_export

Prints, and with --csv-dir also writes as CSV:

1. top_risk_objects: per session and object class, the objects with the highest causation
   risk score (P(go) with the object removed) in windows where the model predicts Stop,
   with the number of those windows in which the object was causation's pick;
2. disagreements: the windows where causation and correlation pick different objects.

examples/risk_scores_polars.py answers the same two questions with polars.
"""
import argparse
import os

import duckdb

TOP_RISK_OBJECTS = """
WITH per_object AS (
    SELECT session, class, clip_id, track_id,
           max(risk_score) AS max_risk,
           count(*) FILTER (WHERE rank = 1) AS windows_picked
    FROM scores
    WHERE method = 'causation' AND candidate AND predicted_stop
    GROUP BY session, class, clip_id, track_id
)
SELECT session, class, clip_id, track_id, max_risk, windows_picked
FROM per_object
QUALIFY row_number() OVER (PARTITION BY session, class ORDER BY max_risk DESC, clip_id, track_id) <= $top
ORDER BY session, class, max_risk DESC, clip_id, track_id
"""

DISAGREEMENTS = """
WITH picks AS (
    SELECT session, clip_id, window_end_frame, method, track_id, go_baseline, test2
    FROM scores
    WHERE rank = 1 AND candidate AND method IN ('causation', 'correlation')
)
SELECT c.session, c.clip_id, c.window_end_frame, c.track_id AS causation_pick,
       r.track_id AS correlation_pick, c.go_baseline, c.test2
FROM picks c JOIN picks r USING (clip_id, window_end_frame)
WHERE c.method = 'causation' AND r.method = 'correlation' AND c.track_id <> r.track_id
ORDER BY c.session, c.clip_id, c.window_end_frame
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("export_dir")
    parser.add_argument("--top", type=int, default=3, help="objects per session and class")
    parser.add_argument("--csv-dir", help="also write each answer as CSV here")
    args = parser.parse_args()
    con = duckdb.connect()
    pattern = os.path.join(args.export_dir, "**", "*.parquet")
    con.execute(f"CREATE VIEW scores AS SELECT * FROM read_parquet('{pattern}', hive_partitioning = true)")
    for name, query in (("top_risk_objects", TOP_RISK_OBJECTS), ("disagreements", DISAGREEMENTS)):
        answer = con.sql(query, params={"top": args.top} if "$top" in query else None)
        print(f"{name}:")
        answer.show(max_rows=20)
        if args.csv_dir:
            os.makedirs(args.csv_dir, exist_ok=True)
            answer.write_csv(os.path.join(args.csv_dir, f"{name}.csv"))


if __name__ == "__main__":
    main()
