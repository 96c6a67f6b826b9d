"""The docs are self-contained: no reference resolves only outside a fresh clone."""
from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SEARCHED = ("pipeline", "stages", "schemas", "tests", "bench", "examples", "docs")


def repository_texts():
    files = [REPO / "README.md", REPO / "Makefile", *(REPO / "docs").glob("*.md")]
    for folder in SEARCHED:
        files += sorted((REPO / folder).rglob("*.py"))
    return [(path, path.read_text(encoding="utf-8")) for path in sorted(set(files))]


def test_nothing_points_at_the_specification_outside_the_repository():
    outside = re.compile(r"\bSPEC\b|\.\./shared|shared/SPEC")
    hits = [f"{path.relative_to(REPO)}:{n}" for path, text in repository_texts() if path != Path(__file__)
            for n, line in enumerate(text.splitlines(), 1) if outside.search(line)]
    assert hits == [], f"references outside the repository: {hits}"


def test_every_docs_page_a_file_names_exists():
    named = re.compile(r"\bdocs/([A-Za-z_]+\.md)\b")
    missing = sorted({f"{path.relative_to(REPO)}: docs/{name}" for path, text in repository_texts()
                      for name in named.findall(text) if not (REPO / "docs" / name).is_file()})
    assert missing == []


def test_every_relative_link_of_the_markdown_resolves():
    link = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
    broken = []
    for path in [REPO / "README.md", *(REPO / "docs").glob("*.md")]:
        for target in link.findall(path.read_text(encoding="utf-8")):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (path.parent / target).exists():
                broken.append(f"{path.relative_to(REPO)} -> {target}")
    assert broken == []


def test_the_catalog_reference_is_current():
    import stages.project as P
    from pipeline.catalog import catalog_reference

    text = (REPO / "docs" / "CATALOG.md").read_text(encoding="utf-8")
    assert text == catalog_reference(P.stages(), P.sources()) + "\n", \
        "docs/CATALOG.md is stale: run `pipeline params --markdown > docs/CATALOG.md`"
