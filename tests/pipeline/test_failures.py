"""Failure isolation: a failing clip records its error, others go on, downstream is skipped."""
from __future__ import annotations

from click.testing import CliRunner
import yaml

from pipeline.plan import FAILED


def test_failure_is_recorded_others_continue_downstream_skipped(toy):
    toy.write("b.txt", "4 five")  # parse fails for b
    project = toy.project()
    report = project.run(only=["parse", "square", "total", "report"], scheduler="sync")
    assert not report.ok
    by = {(r["stage"], r["clip_id"]): r for r in report.results}
    assert by[("parse", "b")]["status"] == "failed"
    assert "b.txt: not a list of numbers" in by[("parse", "b")]["error"]["message"]
    assert by[("square", "b")]["status"] == "skipped"
    assert by[("total", "_all")]["status"] == "skipped"  # fan-in needs every train clip
    assert by[("parse", "a")]["status"] == "done" and by[("square", "a")]["status"] == "done"
    assert project.status()["parse"][FAILED] == 1
    record = project.store.failure("parse", "b", project.current_node("parse", "b").fingerprint)
    assert record["error"]["type"] == "StageInputError" and "Traceback" in record["error"]["traceback"]
    assert "failed" in project.explain("parse", "b")[0]
    # fixing the input recovers; the good clips are not rerun
    toy.write("b.txt", "4 5")
    again = toy.project().run(only=["parse", "square", "total", "report"], scheduler="sync")
    assert again.ok and ("parse", "a") not in {(r["stage"], r["clip_id"]) for r in again.executed}


def test_cli_run_exits_nonzero_with_failure_table(toy, monkeypatch):
    from pipeline.cli import cli
    monkeypatch.setenv("PIPELINE_PROJECT", toy.module)
    toy.write("b.txt", "boom")
    path = toy.root / "catalog.yaml"
    path.write_text(yaml.safe_dump(toy.catalog()))
    result = CliRunner().invoke(cli, ["run", "--catalog", str(path), "--only", "boom", "--scheduler", "sync"])
    assert result.exit_code == 2
    assert "clip b says boom" in result.output and "RuntimeError" in result.output
