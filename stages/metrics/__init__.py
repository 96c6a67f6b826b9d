"""Metric functions (pure numpy; no torch, no IO).

`response` holds the driver-response and intention metrics of paper section
6.2 / docs/METRICS.md.  Other modules of this package hold the other metric families.
"""
