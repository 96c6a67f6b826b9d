"""A run without a terminal prints plain progress lines and a per-stage summary."""
from __future__ import annotations

import io
import re
import time

import yaml
from click.testing import CliRunner

from pipeline.cli import cli
from pipeline.progress import RunProgress, format_seconds


def run_cli(toy, monkeypatch, *args):
    monkeypatch.setenv("PIPELINE_PROJECT", toy.module)
    path = toy.root / "catalog.yaml"
    path.write_text(yaml.safe_dump(toy.catalog()))
    return CliRunner().invoke(cli, ["run", "--catalog", str(path), "--scheduler", "sync", *args])


def progress_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("[progress] ")]


def summary_rows(text: str) -> dict[str, list[str]]:
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:2] == ["stage", "planned"])
    rows = {}
    for line in lines[start + 2:]:
        cells = line.split()
        if len(cells) != 7:
            break
        rows[cells[0]] = cells[1:]
    return rows


def test_every_result_is_a_line_at_interval_zero_and_the_summary_counts_failures(toy, monkeypatch):
    toy.write("b.txt", "boom")
    result = run_cli(toy, monkeypatch, "--only", "boom", "--log-every", "0")
    assert result.exit_code == 2, result.output  # b says boom
    lines = progress_lines(result.stderr)
    assert [re.search(r"boom: (\d+)/(\d+)", line).groups() for line in lines] == [("1", "3"), ("2", "3"), ("3", "3")]
    assert "ETA unknown" in lines[0] and re.search(r"ETA \d+s$", lines[1])
    assert lines[-1].endswith("complete") and "built 2" in lines[-1] and "failed 1" in lines[-1]
    assert summary_rows(result.stdout)["boom"][:5] == ["3", "2", "0", "1", "0"]
    assert "clip b says boom" in result.stderr  # the failure table follows


def test_a_long_interval_prints_only_each_stages_last_line(toy, monkeypatch):
    result = run_cli(toy, monkeypatch, "--until", "report", "--log-every", "3600")
    assert result.exit_code == 0, result.output
    lines = progress_lines(result.stderr)
    stages = [line.split(":")[0].removeprefix("[progress] ") for line in lines]
    # the first result of a stage prints (nothing was printed for it yet), then its last
    assert stages == ["parse", "parse", "square", "square", "total", "report", "report"]
    last_lines = {stage: line for stage, line in zip(stages, lines)}
    assert all(line.endswith("complete") for line in last_lines.values())
    rows = summary_rows(result.stdout)
    assert {stage: row[1] for stage, row in rows.items()} == {"parse": "3", "square": "3", "total": "1",
                                                              "report": "3"}
    assert "Ran 10 task(s)" in result.stdout


def test_eta_follows_the_pace_between_task_ends():
    now = [100.0]
    stream = io.StringIO()
    progress = RunProgress({"train": 5, "score": 0}, stream, every_s=0, terminal=False, clock=lambda: now[0])
    assert list(progress.stages) == ["train"]  # a stage with nothing to run has no line
    for t in (110.0, 130.0, 150.0):
        now[0] = t
        progress.update({"stage": "train", "status": "done", "manifest": {"timings": {"seconds": 19.5}}})
    lines = stream.getvalue().splitlines()
    assert lines[0].endswith("ETA unknown")
    # ends at 110, 130, 150: 20 s per task, 2 tasks left
    assert lines[2] == ("[progress] train: 3/5, built 3, reused 0, failed 0, skipped 0, elapsed 50s, ETA 40s")
    assert progress.summary() == [["train", 5, 3, 0, 0, 0, "58.5"]]


def test_a_heartbeat_repeats_the_first_unfinished_stage_while_no_task_ends():
    stream = io.StringIO()
    progress = RunProgress({"frames": 1, "train": 1}, stream, every_s=0.1, terminal=False)
    progress.update({"stage": "frames", "status": "done"})
    time.sleep(0.6)
    progress.close()
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("[progress] frames: 1/1") and lines[0].endswith("complete")
    beats = lines[1:]
    assert len(beats) >= 2 and all(line.startswith("[progress] train: 0/1") for line in beats)
    assert all(line.endswith("ETA unknown") for line in beats)
    count = len(lines)
    time.sleep(0.3)
    assert len(stream.getvalue().splitlines()) == count  # closed: the heartbeat stopped


def test_a_terminal_gets_bars_not_lines():
    stream = io.StringIO()
    progress = RunProgress({"train": 2}, stream, every_s=0, terminal=True)
    for _ in range(2):
        progress.update({"stage": "train", "status": "done"})
    progress.close()
    text = stream.getvalue()
    assert "[progress]" not in text and "2/2" in text and "train" in text


def test_format_seconds():
    assert [format_seconds(s) for s in (0, 59.4, 61, 3600, 3725)] == ["0s", "59s", "1m01s", "1h00m", "1h02m"]
