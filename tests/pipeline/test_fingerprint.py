"""Code fingerprints complete by construction: every project-local module a stage imports,
transitively, found without importing anything."""
from __future__ import annotations

import sys
import textwrap

import pytest

from pipeline import fingerprint as F


@pytest.fixture
def pkg(tmp_path, monkeypatch):
    """proj/{__init__, stage, helper, deep/{__init__, leaf}, heavy}: stage imports helper at module
    level and deep.leaf inside a function (relative), helper imports nothing local; heavy would
    fail to import (it is never imported, only read)."""
    root = tmp_path / "src"
    files = {
        "proj/__init__.py": "",
        "proj/stage.py": """
            import json
            from proj import helper
            from . import deep

            def run(ctx):
                from .deep.leaf import value
                return value() + helper.x
            """,
        "proj/helper.py": "x = 1\n",
        "proj/deep/__init__.py": "",
        "proj/deep/leaf.py": '"""Leaf."""\nimport proj.heavy  # noqa\n\ndef value():\n    return 2\n',
        "proj/heavy.py": "raise ImportError('planning must never import me')\n",
        "proj/unused.py": "y = 3\n",
    }
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    monkeypatch.syspath_prepend(str(root))
    F.forget_code()
    yield root
    F.forget_code()
    for name in [m for m in sys.modules if m == "proj" or m.startswith("proj.")]:
        del sys.modules[name]


def test_closure_follows_function_level_relative_and_from_imports(pkg):
    closure = F.module_closure(["proj.stage"], ("proj",))
    assert closure == ["proj", "proj.deep", "proj.deep.leaf", "proj.heavy", "proj.helper", "proj.stage"]
    assert "proj.heavy" not in sys.modules  # read, never imported
    assert F.module_closure(["proj.stage"], ("other",)) == ["proj.stage"]


def test_digests_name_files_and_change_with_any_module_in_the_closure(pkg):
    before = F.code_digests(["proj.stage"], ("proj",))
    assert sorted(before) == ["proj/__init__.py", "proj/deep/__init__.py", "proj/deep/leaf.py", "proj/heavy.py",
                              "proj/helper.py", "proj/stage.py"]
    (pkg / "proj/deep/leaf.py").write_text('"""Leaf, documented again."""\nimport proj.heavy  # a comment\n\n'
                                           "def value():\n    return 2\n")
    F.forget_code()
    assert F.code_digests(["proj.stage"], ("proj",)) == before  # docstrings and comments do not count
    (pkg / "proj/deep/leaf.py").write_text("import proj.heavy\n\ndef value():\n    return 3\n")
    (pkg / "proj/unused.py").write_text("y = 4\n")
    F.forget_code()
    after = F.code_digests(["proj.stage"], ("proj",))
    assert [k for k in after if after[k] != before[k]] == ["proj/deep/leaf.py"]


def test_a_missing_module_is_a_clear_error(pkg):
    with pytest.raises(F.FingerprintError, match="proj.nope"):
        F.code_digests(["proj.nope"], ("proj",))


# ---------------------------------------------------------------- the normaliser ----

def test_unregistered_types_are_refused_and_registered_ones_normalised():
    class Point:
        def __init__(self, x, y):
            self.x, self.y = x, y

    with pytest.raises(F.FingerprintError, match="cannot fingerprint a value of type Point"):
        F.normalize({"p": Point(1, 2)}, "stage.params")
    F.register(Point, lambda v, where: [F.normalize(v.x, where), F.normalize(v.y, where)])
    try:
        assert F.normalize({"p": Point(1, 2.5)}) == {"p": [1, 2.5]}
    finally:
        del F._NORMALIZERS[Point]
    with pytest.raises(F.FingerprintError, match="non-finite"):
        F.normalize(float("nan"))


def test_an_int_in_a_float_field_hashes_like_the_float():
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class P:
        mu: float = 1.0
        maybe: float | None = None
        count: int = 1

    assert F.digest(P(mu=1, maybe=2)) == F.digest(P(mu=1.0, maybe=2.0))
    assert F.normalize(P(count=3)) == {"mu": 1.0, "maybe": None, "count": 3}
    assert F.digest(P(mu=1.5)) != F.digest(P(mu=1))


def test_execution_knobs_are_left_out_of_the_fingerprint():
    import dataclasses

    from pipeline.stage import execution_knob

    @dataclasses.dataclass(frozen=True)
    class P:
        lr: float = 1e-3
        workers: int = execution_knob(2)
        chunk: int = execution_knob(8, "batch")

    assert F.digest(P()) == F.digest(P(workers=0, chunk=1)) != F.digest(P(lr=1e-4))
    assert F.execution_fields(P) == {"workers": "exact", "chunk": "batch"}
    with pytest.raises(ValueError, match="kind"):
        execution_knob(1, "fast")


def test_droid_knobs_are_declared():
    from stages.score import ScoreParams
    from stages.train import TrainParams

    assert F.execution_fields(TrainParams) == {"num_workers": "exact", "checkpoint_every": "exact",
                                               "val_batch_size": "batch"}
    assert F.execution_fields(ScoreParams) == {"chunk_size": "batch", "intervention_path": "batch"}


def test_the_per_stage_template_gives_the_fingerprint_of_the_full_inputs():
    fields = dict(stage="graphs", version="2", code="c0de", params={"mu": 1.5, "k": [1, 2], "z": {"b": 1, "a": None}},
                  backend=None, schema_version="1")
    template = F.FingerprintTemplate(**fields)
    for upstream in ([], [("unproject", "c1", "ab"), ("tracks", "c1", "cd")], [("source", "x", "é")], [("source", "a\"b\\c", "\u0001")]):
        fp, inputs = template(upstream)
        expected = F.fingerprint_inputs(**fields, upstream=upstream)
        assert inputs == expected and fp == F.fingerprint_of(expected)


SOURCE = '''"""Module docstring."""
from . import sibling
import stages.graphs as g


def f():
    """Function docstring."""
    from schemas import labels  # a comment
    return 1
'''


def test_source_analysis_is_cached_on_disk_by_the_exact_source(tmp_path):
    path = tmp_path / "cache" / "source-analysis.json"
    first = F.SourceAnalysis(str(path))
    digest, imports = first(SOURCE)
    assert sorted((lvl, str(mod), tuple(names)) for lvl, mod, names in imports) == \
        [(0, "None", ("stages.graphs",)), (0, "schemas", ("labels",)), (1, "None", ("sibling",))]
    first.save()
    assert path.exists()
    again = F.SourceAnalysis(str(path))
    assert again(SOURCE) == (digest, imports)
    assert not again._dirty  # answered from the file
    # docstrings and comments do not change the digest; code does
    assert again(SOURCE.replace("Function docstring.", "Other words.").replace("# a comment", ""))[0] == digest
    assert again(SOURCE.replace("return 1", "return 2"))[0] != digest
    # a damaged cache file is ignored, never trusted
    path.write_text('{"version": 1, "entries": {"x": 3}}')
    damaged = F.SourceAnalysis(str(path))
    assert damaged(SOURCE) == (digest, imports)
    path.write_text("not json")
    assert F.SourceAnalysis(str(path))(SOURCE) == (digest, imports)
