"""`report` artifact (one per run, fan-in over the val and test clips): what a person reads.

REPORT_FILE — one self-contained HTML page (figures embedded as PNG data URIs), drawn from
the `evaluate` tables (schemas/evaluation.py), the `score` tables and a few frames.
Each figure also as ``FIGURE_PREFIX<name>.png`` (names in stages/report/html.py), and a
page per session as ``SESSION_PAGE_PREFIX<session>.html`` (stages/report/sessions.py),
linked from the report's "Sessions" table.
"""
from __future__ import annotations

SCHEMA_VERSION = "1"

REPORT_FILE = "report.html"
FIGURE_PREFIX = "fig_"
SESSION_PAGE_PREFIX = "session_"
