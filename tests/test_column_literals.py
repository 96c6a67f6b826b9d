"""One vocabulary: no stage spells a schema column as a string literal where it addresses a column.

A column is addressed by a subscript (``df["frame"]``, ``df[["x1", "y1"]]``), a column keyword
(``sort_values(by=...)``, ``read_parquet(columns=...)``, ``merge(on=...)``), the first argument
of a column method (``groupby``, ``sort_values``, ``set_index``, ``pa.field`` ...) or a key of
the dict that builds a table (``pd.DataFrame({...})``, ``pa.table({...})``).  The names are
every ``COL_*`` string, ``*_COLUMNS``/``BOX`` tuple and pyarrow schema of ``schemas/``.  Words
that are columns only by coincidence in a common place are not flagged: ``ctx.inputs[...]``
(stage names) and a line that says ``# not a column``.
"""
from __future__ import annotations

import ast
import importlib
import pkgutil
from pathlib import Path

import pyarrow as pa

import schemas

REPO = Path(__file__).resolve().parents[1]
PRAGMA = "# not a column"

COLUMN_KEYWORDS = {"on", "by", "columns", "subset", "left_on", "right_on", "index", "values", "column",
                   "names", "id_vars", "value_vars", "sort_keys"}
COLUMN_METHODS = {"groupby", "sort_values", "drop", "set_index", "column", "field", "drop_duplicates",
                  "pivot", "pivot_table", "select", "get_field_index", "append_column", "set_column",
                  "drop_columns", "nlargest", "nsmallest", "explode", "value_counts", "get", "pop"}
TABLE_BUILDERS = {"table", "DataFrame", "from_pydict", "RecordBatch", "from_arrays"}


def schema_columns() -> set[str]:
    names: set[str] = set()
    for info in pkgutil.iter_modules(schemas.__path__):
        module = importlib.import_module(f"schemas.{info.name}")
        for name, value in vars(module).items():
            if name.startswith("COL_") and isinstance(value, str):
                names.add(value)
            elif (name.endswith("_COLUMNS") or name in ("BOX", "RISK_BOX")) and isinstance(value, tuple):
                names.update(v for v in value if isinstance(v, str))
            elif isinstance(value, pa.Schema):
                names.update(value.names)
    return names


def _strings(node: ast.AST):
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        yield node
    elif isinstance(node, (ast.List, ast.Tuple, ast.Set)):
        for element in node.elts:
            yield from _strings(element)


def _called(func: ast.AST) -> str | None:
    return func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None


def _is_stage_inputs(node: ast.AST) -> bool:
    return isinstance(node, ast.Attribute) and node.attr == "inputs"


def addressed_literals(tree: ast.AST):
    """(string node, how it addresses a column) for every literal in a column position."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript) and not _is_stage_inputs(node.value):
            yield from ((s, "subscript") for s in _strings(node.slice))
        elif isinstance(node, ast.Call):
            name = _called(node.func)
            for kw in node.keywords:
                if kw.arg in COLUMN_KEYWORDS:
                    yield from ((s, f"{name}({kw.arg}=...)") for s in _strings(kw.value))
            if name in COLUMN_METHODS and node.args:
                yield from ((s, f"{name}(...)") for s in _strings(node.args[0]))
            if name in TABLE_BUILDERS and node.args and isinstance(node.args[0], ast.Dict):
                for key in node.args[0].keys:
                    if key is not None:
                        yield from ((s, f"{name}({{key: ...}})") for s in _strings(key))


def literal_columns(source: str, columns: set[str]) -> list[tuple[int, str, str]]:
    lines = source.splitlines()
    return sorted({(s.lineno, s.value, how) for s, how in addressed_literals(ast.parse(source))
                   if s.value in columns and PRAGMA not in lines[s.lineno - 1]})


def test_the_scan_flags_a_literal_column_and_passes_a_constant():
    columns = {"frame", "x1"}
    source = ("df = df.sort_values('frame')\n"
              "a = df[TK.COL_FRAME]\n"
              "b = df[['x1', 'y9']]\n"
              "c = ctx.inputs['frame']\n"
              "d = pd.DataFrame({'frame': [1]})\n"
              "e = meta['frame']  # not a column: a clip's meta key\n"
              "f = 'frame'\n")
    assert literal_columns(source, columns) == [
        (1, "frame", "sort_values(...)"), (3, "x1", "subscript"), (5, "frame", "DataFrame({key: ...})")]


def test_the_schemas_name_the_columns_the_scan_looks_for():
    columns = schema_columns()
    assert {"frame", "session", "clip_id", "x1", "instance_id", "start_ms", "cam_pitch_rad", "risk_score"} <= columns


def test_no_stage_spells_a_schema_column_as_a_literal():
    columns = schema_columns()
    found = []
    for path in sorted((REPO / "stages").rglob("*.py")):
        for line, name, how in literal_columns(path.read_text(encoding="utf-8"), columns):
            found.append(f"{path.relative_to(REPO)}:{line}: {name!r} in {how}")
    assert found == [], "use the schemas/ constant instead of the literal:\n" + "\n".join(found)
