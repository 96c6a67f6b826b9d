"""One vocabulary: a schema module has one import alias across the code and the tests, and no
other import takes an alias that a schema module uses."""
from __future__ import annotations

import ast
from pathlib import Path

from schemas import ALIASES

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("pipeline", "stages", "schemas", "tests", "bench", "examples")


def python_files():
    return sorted(p for folder in FOLDERS for p in (REPO / folder).rglob("*.py"))


def imports(path: Path):
    """(module imported, alias) of every aliased import of the file."""
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            yield from ((a.name, a.asname) for a in node.names if a.asname)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield from ((f"{node.module}.{a.name}", a.asname) for a in node.names if a.asname)


def test_every_schema_module_is_listed_with_a_distinct_alias():
    modules = {p.stem for p in (REPO / "schemas").glob("*.py") if p.stem != "__init__"}
    assert set(ALIASES) == modules
    assert len(set(ALIASES.values())) == len(ALIASES)


def test_a_schema_alias_means_one_module_everywhere():
    wrong = []
    for path in python_files():
        for module, alias in imports(path):
            schema = module.removeprefix("schemas.") if module.startswith("schemas.") else None
            if schema in ALIASES and alias != ALIASES[schema]:
                wrong.append(f"{path.relative_to(REPO)}: {module} as {alias} (use {ALIASES[schema]})")
            elif schema is None and alias in ALIASES.values():
                wrong.append(f"{path.relative_to(REPO)}: {module} as {alias}, the alias of a schema module")
    assert wrong == []
