"""Risk-object scoring: DROID causal inference (droid.py) and the baselines (baselines.py)."""
