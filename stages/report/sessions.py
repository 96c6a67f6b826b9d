"""A page per session for an analyst to browse: its scored windows, what each method picked, the scores.

`session_pages(risk, windows)` returns ``{file name: html}``: one page per session of the
risk-scores table, and `sessions_index_html` the table the main report links them from.
A window row shows its clip, end frame and time, whether it is in Test2, the model's
P(go), the labelled cause, and per method (causation, correlation, nearest) the object it
picked with its class and score; under it, the session's objects with how often each was
causation's pick and its largest Δ P(go).
"""
from __future__ import annotations

import html
import re

import numpy as np
import pandas as pd

from schemas import labels as LB
from schemas import report as RP
from schemas import scores as SC

PICK_METHODS = (SC.METHOD_CAUSATION, SC.METHOD_CORRELATION, SC.METHOD_NEAREST)
WINDOWS_TABLE_ID = "session-windows"
OBJECTS_TABLE_ID = "session-objects"
INDEX_TABLE_ID = "sessions"
PAGE_STYLE = ("body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
              "font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}")


def page_name(session: str) -> str:
    """The page's file name: the session id with anything but [A-Za-z0-9_.-] replaced."""
    return f"{RP.SESSION_PAGE_PREFIX}{re.sub(r'[^A-Za-z0-9_.-]', '_', str(session))}.html"


def _cell(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "—" if not np.isfinite(value) else f"{value:.3f}"
    return html.escape(str(value))


def _table(df: pd.DataFrame, table_id: str) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    rows = "".join("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row) + "</tr>"
                   for row in df.itertuples(index=False))
    return f'<table id="{table_id}"><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>'


def _picks(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per window: the rank-1 candidate of each pick method ("—" where it has none)."""
    window = [SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME]
    base = (rows.sort_values(window).groupby(window, sort=True)
            .agg(timestamp_ms=(SC.COL_TIMESTAMP_MS, "first"), test2=(SC.COL_TEST2, "first"),
                 go_baseline=(SC.COL_GO_BASELINE, "first")).reset_index())
    for method in PICK_METHODS:
        best = rows[(rows[SC.COL_METHOD] == method) & (rows[SC.COL_RANK] == 1) & rows[SC.COL_CANDIDATE]]
        label = best[SC.COL_TRACK_ID].astype(str) + " " + best[SC.COL_CLASS].astype(str) \
            + " (" + best[SC.COL_RISK_SCORE].map(lambda v: f"{v:.3f}") + ")"
        picked = pd.DataFrame({SC.COL_CLIP_ID: best[SC.COL_CLIP_ID], SC.COL_WINDOW_END_FRAME:
                               best[SC.COL_WINDOW_END_FRAME], method: label})
        base = base.merge(picked, on=window, how="left")
        base[method] = base[method].fillna("—")
    return base


def _objects(rows: pd.DataFrame) -> pd.DataFrame:
    causation = rows[rows[SC.COL_METHOD] == SC.METHOD_CAUSATION]
    if causation.empty:
        return pd.DataFrame(columns=[SC.COL_CLIP_ID, SC.COL_TRACK_ID, SC.COL_CLASS, "windows", "picked",  # not a column: page headings
                                     "max delta"])
    grouped = causation.groupby([SC.COL_CLIP_ID, SC.COL_TRACK_ID, SC.COL_CLASS], sort=True)
    out = grouped.agg(windows=(SC.COL_WINDOW_END_FRAME, "nunique"),
                      picked=(SC.COL_RANK, lambda r: int((r == 1).sum())),
                      max_delta=(SC.COL_DELTA, "max")).reset_index()
    return out.rename(columns={"max_delta": "max delta"}).sort_values(
        ["picked", "max delta"], ascending=False, kind="stable")


def _causes(windows: pd.DataFrame | None) -> pd.DataFrame | None:
    if windows is None or windows.empty or LB.COL_CAUSE not in windows:
        return None
    return windows[[LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME, LB.COL_CAUSE]].drop_duplicates(
        [LB.COL_CLIP_ID, LB.COL_WINDOW_END_FRAME])


def session_pages(risk: pd.DataFrame, windows: pd.DataFrame | None, title: str = "DROID report") -> dict[str, str]:
    """{page file name: html} for every session of `risk`."""
    if risk is None or risk.empty:
        return {}
    causes = _causes(windows)
    pages = {}
    for session, rows in risk.groupby(SC.COL_SESSION, sort=True):
        table = _picks(rows)
        if causes is not None:
            table = table.merge(causes.rename(columns={LB.COL_CLIP_ID: SC.COL_CLIP_ID,
                                                       LB.COL_WINDOW_END_FRAME: SC.COL_WINDOW_END_FRAME}),
                                on=[SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME], how="left")
            table[LB.COL_CAUSE] = table[LB.COL_CAUSE].fillna("")
        table.insert(2, "time (s)", table.pop(SC.COL_TIMESTAMP_MS) / 1000.0)
        table = table.rename(columns={SC.COL_GO_BASELINE: "P(go)"})
        name = f"{html.escape(str(session))}"
        body = (f"<h1>Session {name}</h1><p><a href='{RP.REPORT_FILE}'>back to {html.escape(title)}</a></p>"
                f"<h2>Windows ({len(table)})</h2><p>Each method's pick: object id, class (score); "
                f"— where the window has no candidate.</p>{_table(table, WINDOWS_TABLE_ID)}"
                f"<h2>Objects</h2><p>How often each object was causation's pick, and its largest "
                f"Δ P(go) when removed.</p>{_table(_objects(rows), OBJECTS_TABLE_ID)}")
        pages[page_name(session)] = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Session {name}"
                                     f"</title><style>{PAGE_STYLE}</style></head><body>{body}</body></html>")
    return pages


def sessions_index_html(risk: pd.DataFrame) -> str:
    """The main report's section linking every session page, with its window and Test2 counts."""
    if risk is None or risk.empty:
        return "<section id='table-sessions'><p><em>no scored window</em></p></section>"
    rows = []
    for session, group in risk.groupby(SC.COL_SESSION, sort=True):
        keys = group.drop_duplicates([SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME])
        rows.append(f"<tr><td><a href='{page_name(session)}'>{html.escape(str(session))}</a></td>"
                    f"<td>{len(keys)}</td><td>{int(keys[SC.COL_TEST2].sum())}</td>"
                    f"<td>{int((keys[SC.COL_GO_BASELINE] < 0.5).sum())}</td></tr>")
    return ("<section id='table-sessions'><h3>Sessions: a page each with its windows, picks and scores</h3>"
            f"<table id='{INDEX_TABLE_ID}'><thead><tr><th>session</th><th>scored windows</th><th>Test2</th>"
            f"<th>predicted Stop</th></tr></thead><tbody>{''.join(rows)}</tbody></table></section>")
