"""Risk-object scoring: DROID causal inference (droid.py) and the baselines (baselines.py).

Constants the `score` stage's params need live here, so that declaring the stage (what
`pipeline status` does) never imports torch.
"""

DEFAULT_CHUNK_SIZE = 8  # rows per forward; see bench/bench_score.py
