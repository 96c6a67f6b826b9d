"""The CLI is thin: each command calls the library and prints."""
from __future__ import annotations

import yaml
from click.testing import CliRunner

from pipeline.cli import cli


def invoke(toy, monkeypatch, *args, catalog=None):
    monkeypatch.setenv("PIPELINE_PROJECT", toy.module)
    path = toy.root / "catalog.yaml"
    path.write_text(yaml.safe_dump(catalog or toy.catalog()))
    return CliRunner().invoke(cli, [args[0], "--catalog", str(path), *args[1:]])


def test_run_status_dry_run_ls_show_explain_gc(toy, monkeypatch):
    result = invoke(toy, monkeypatch, "run", "--dry-run", "--until", "report")
    assert result.exit_code == 0, result.output
    assert "parse" in result.output and "report-a-" in result.output
    result = invoke(toy, monkeypatch, "run", "--until", "report", "--scheduler", "sync")
    assert result.exit_code == 0, result.output
    assert "Ran 10 task(s)" in result.output
    result = invoke(toy, monkeypatch, "run", "--until", "report", "--scheduler", "sync")
    assert "Nothing to do" in result.output
    result = invoke(toy, monkeypatch, "status")
    rows = {line.split()[0]: line.split()[1:] for line in result.output.splitlines()[2:]}
    assert rows["report"] == ["3", "0", "0", "0"] and rows["boom"] == ["0", "0", "3", "0"]
    result = invoke(toy, monkeypatch, "ls", "square")
    assert result.exit_code == 0 and "c_test" in result.output and "fresh" in result.output
    result = invoke(toy, monkeypatch, "show", "square", "a")
    assert result.exit_code == 0 and '"fingerprint"' in result.output and "squares" in result.output
    changed = toy.catalog(square={"params": {"offset": 5}})
    result = invoke(toy, monkeypatch, "explain", "report", "a", catalog=changed)
    assert "param 'offset' changed: 0.0 -> 5.0" in result.output
    result = invoke(toy, monkeypatch, "gc", "--dry-run", catalog=changed)
    assert "would remove 7 artifact(s)" in result.output  # square x3, total, report x3
    result = invoke(toy, monkeypatch, "gc", catalog=changed)
    assert "removed 7 artifact(s)" in result.output
    result = invoke(toy, monkeypatch, "status", catalog=changed)
    rows = {line.split()[0]: line.split()[1:] for line in result.output.splitlines()[2:]}
    assert rows["parse"] == ["3", "0", "0", "0"] and rows["square"] == ["0", "0", "3", "0"]


def test_user_error_is_one_red_line_and_exit_1(toy, monkeypatch):
    result = invoke(toy, monkeypatch, "explain", "nosuchstage", "a")
    assert result.exit_code == 1
    assert "unknown stage 'nosuchstage'" in result.output
    result = invoke(toy, monkeypatch, "run", "--scheduler", "nonsense")
    assert result.exit_code == 1 and "expected sync, local" in result.output
