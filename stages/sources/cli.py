"""`pipeline stats`: the paper's Table 1 (HDDS statistics) for any catalog's source.

Design note.  Counts come from the current `labels` artifacts (read through
pipeline.api.Project, never from the store's paths): one count per window,
i.e. per labelled last frame, which is how the paper counts "annotated
frames".  Rows Train, Val and Test1 (window split train / val / test1) give
intention x class counts plus Stop / Go; Test2 rows are the `test2` windows
of the test sessions, split by cause, plus All.  A line under the table gives
the totals of the three Test2 sets (schemas.labels.TEST2_SETS); a windows
table written before a set's column existed counts as holding none of it.
Windows without labels (a `videos` source without a labels table) are
counted on a separate line.
"""
from __future__ import annotations

import typing

import click

if typing.TYPE_CHECKING:  # pandas is imported where a command runs: declaring the CLI stays light
    import pandas as pd

from schemas import hdd_layout as HL
from schemas import labels as LB

ABBREV = ("BG", "IP", "LT", "RT", "LLC", "RLC", "LLB", "RLB", "CP", "RP", "MG", "UT")
COLUMNS = ABBREV + ("STP", "G")


def _counts(w: pd.DataFrame) -> list[int]:
    intent = [int((w[LB.COL_INTENTION] == i).sum()) for i in range(len(HL.INTENTION_CLASSES))]
    return intent + [int((w[LB.COL_RESPONSE] == LB.RESPONSE_STOP).sum()),
                     int((w[LB.COL_RESPONSE] == LB.RESPONSE_GO).sum())]


def _flag(w: pd.DataFrame, col: str) -> pd.Series:
    """A bool column of the windows table; absent (an older labels artifact) = all False."""
    import pandas as pd

    return w[col].fillna(False).astype(bool) if col in w else pd.Series(False, index=w.index)


def _test2_windows(labelled: pd.DataFrame, col: str = LB.COL_TEST2) -> pd.DataFrame:
    """Windows of the test sessions in one Test2 set (val windows carry the flags too)."""
    return labelled[(labelled[LB.COL_SPLIT] == LB.SPLIT_TEST1) & _flag(labelled, col)]


def stats_frame(windows: pd.DataFrame) -> pd.DataFrame:
    """Table 1 as a DataFrame indexed by (set, cause) with COLUMNS."""
    labelled = windows[windows[LB.COL_RESPONSE] >= 0]
    rows, index = [], []
    for split, name in ((LB.SPLIT_TRAIN, "Train"), (LB.SPLIT_VAL, "Val"), (LB.SPLIT_TEST1, "Test1")):
        rows.append(_counts(labelled[labelled[LB.COL_SPLIT] == split]))
        index.append((name, ""))
    t2 = _test2_windows(labelled)
    for cause in HL.TEST2_CAUSES:
        rows.append(_counts(t2[t2[LB.COL_CAUSE] == cause]))
        index.append(("Test2", cause.title()))
    rows.append(_counts(t2))
    index.append(("Test2", "All"))
    import pandas as pd

    index = pd.MultiIndex.from_tuples(index, names=["set", "cause"])  # not a column: Table 1's row labels
    return pd.DataFrame(rows, columns=list(COLUMNS), index=index)


def totals_of_test2_sets(windows: pd.DataFrame) -> dict[str, int]:
    """Test2 set name -> windows of the test sessions in it (schemas.labels.TEST2_SETS)."""
    labelled = windows[windows[LB.COL_RESPONSE] >= 0]
    return {name: len(_test2_windows(labelled, col)) for name, col in LB.TEST2_SETS.items()}


def format_stats(frame: pd.DataFrame, title: str, unlabelled: int = 0,
                 totals: dict[str, int] | None = None) -> str:
    cells = [[s, c] + ["/" if v == 0 and s == "Test2" else f"{v:,}" for v in row]
             for (s, c), row in zip(frame.index, frame.values.tolist())]
    header = ["set", "cause"] + list(COLUMNS)
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(header)]
    line = lambda r: "  ".join(x.rjust(w) if i >= 2 else x.ljust(w) for i, (x, w) in enumerate(zip(r, widths)))  # noqa: E731
    out = [title, line(header), line(["-" * w for w in widths])] + [line(r) for r in cells]
    out.append("Intention: " + ", ".join(f"({a}) {n}" for a, n in zip(ABBREV, HL.INTENTION_CLASSES))
               + ". Response: (STP) stop, (G) go. Counts are windows (their last frame).")
    if totals is not None:
        out.append("Test2 sets (test sessions): " + ", ".join(f"{n} {v:,}" for n, v in totals.items())
                   + "; Test2 rows above are `test2` (one window per stop event and risk object).")
    if unlabelled:
        out.append(f"{unlabelled:,} windows without labels (not counted).")
    return "\n".join(out)


def collect_windows(project, source: str | None = None) -> tuple[dict[str, pd.DataFrame], list[str]]:
    """source name -> windows of its clips' current labels artifacts; plus clip ids lacking one."""
    clips = {c.clip_id: c for c in project.clips() if source is None or c.source == source}
    readers = project.readers("labels")
    parts: dict[str, list[pd.DataFrame]] = {}
    missing = []
    for clip_id, clip in clips.items():
        reader = readers.get(clip_id)
        if reader is None:
            missing.append(clip_id)
            continue
        parts.setdefault(clip.source, []).append(reader.table(LB.WINDOWS_TABLE).to_pandas())
    import pandas as pd

    return {s: pd.concat(p, ignore_index=True) for s, p in parts.items()}, sorted(missing)


@click.command("stats")
@click.option("--catalog", "catalog_path", default="data_catalog.yaml", show_default=True,
              type=click.Path(dir_okay=False), help="Data catalog (YAML).")
@click.option("--source", help="Only this source of the catalog.")
def stats_command(catalog_path: str, source: str | None) -> None:
    """Print HDDS statistics (paper Table 1) from the current `labels` artifacts."""
    from pipeline.api import Project

    project = Project.load(catalog_path)
    if source is not None and source not in project.catalog.sources:
        raise click.UsageError(f"no source {source!r} in {catalog_path}; sources: "
                               f"{', '.join(project.catalog.sources)}")
    by_source, missing = collect_windows(project, source)
    for name, windows in sorted(by_source.items()):
        unl = int((windows[LB.COL_RESPONSE] < 0).sum())
        click.echo(format_stats(stats_frame(windows), f"source {name!r}: {len(windows):,} windows", unl,
                                totals_of_test2_sets(windows)))
        click.echo("")
    if missing:
        click.echo(f"{len(missing)} clip(s) have no current labels artifact (e.g. {missing[0]}); "
                   f"run `pipeline run --until labels` first.", err=True)
    if not by_source and not missing:
        click.echo("no clips", err=True)


COMMANDS = [stats_command]
