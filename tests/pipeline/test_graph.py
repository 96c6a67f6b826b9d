"""`pipeline graph`: the stage graph from the stages' declarations, and the README's copy of it."""
from __future__ import annotations

import re
from pathlib import Path

from click.testing import CliRunner

from pipeline import graph as G
from pipeline.cli import cli

README = Path(__file__).resolve().parents[2] / "README.md"


def edges(text: str, arrow: str) -> set[tuple[str, str]]:
    return {tuple(part.strip().rstrip(";") for part in line.split(arrow)) for line in text.splitlines()
            if arrow in line}


def test_the_toy_projects_graph_has_exactly_its_declared_edges(toy, monkeypatch):
    monkeypatch.setenv("PIPELINE_PROJECT", toy.module)
    result = CliRunner().invoke(cli, ["graph"])
    assert result.exit_code == 0, result.output
    # tests/pipeline/toy/project.py: parse <- source; square <- parse; total <- square (fan-in over train);
    # report <- total, parse; boom <- source; tags <- the tags facet; slowwrite <- parse
    expected = {("source", "parse"), ("parse", "square"), ("square", "total"), ("total", "report"),
                ("parse", "report"), ("source", "boom"), ("source_tags", "tags"), ("parse", "slowwrite")}
    assert edges(result.output, "-->") == expected
    assert re.search(r'^\s+total\[\["total<br/><small>fan-in: train</small>"\]\]$', result.output, re.M)
    assert re.search(r'^\s+square\["square"\]$', result.output, re.M)
    assert re.search(r'^\s+source_tags\(\["source facet: tags"\]\)$', result.output, re.M)
    dot = CliRunner().invoke(cli, ["graph", "--format", "dot"]).output
    assert dot.startswith("digraph pipeline {") and edges(dot, "->") == expected
    assert 'total [label="total\\nfan-in: train", shape=box, peripheries=2];' in dot


def test_the_readme_shows_the_current_graph():
    from stages.project import stages

    text = README.read_text()
    assert G.readme_block(stages()) in text, "README graph is stale: run `pipeline graph --update README.md`"


def test_update_rewrites_only_the_block_and_refuses_a_file_without_one(toy, monkeypatch, tmp_path):
    monkeypatch.setenv("PIPELINE_PROJECT", toy.module)
    doc = tmp_path / "doc.md"
    doc.write_text(f"# title\n\n{G.GRAPH_BEGIN}\nold picture\n{G.GRAPH_END}\n\ntail\n")
    result = CliRunner().invoke(cli, ["graph", "--update", str(doc)])
    assert result.exit_code == 0 and "graph updated" in result.output
    text = doc.read_text()
    assert text.startswith("# title\n\n") and text.endswith("\n\ntail\n") and "old picture" not in text
    assert "parse --> square" in text
    assert "graph unchanged" in CliRunner().invoke(cli, ["graph", "--update", str(doc)]).output
    bare = tmp_path / "bare.md"
    bare.write_text("no markers\n")
    result = CliRunner().invoke(cli, ["graph", "--update", str(bare)])
    assert result.exit_code == 1 and "bare.md: no generated graph block" in result.output
    assert bare.read_text() == "no markers\n"
