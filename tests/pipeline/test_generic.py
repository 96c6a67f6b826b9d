"""`pipeline` is generic: it runs the toy project with the DROID packages (`stages`, `schemas`) and
the model libraries (torch, OpenCV, PyAV) impossible to import, and finds a project only where it
is told (an argument, $PIPELINE_PROJECT, or an installed `pipeline.projects` entry point)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import yaml

from pipeline.api import PROJECT_ENTRY_POINTS, PROJECT_ENV, project_module_name
from pipeline.errors import PipelineError

BLOCKED = ("stages", "schemas", "torch", "torchvision", "cv2", "av")

# a finder first on sys.meta_path that refuses the blocked packages, so an import of any of them
# anywhere under `pipeline` fails the run
CHILD = """
import json, sys
BLOCKED = {blocked!r}

class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked in this test: {{name}}")
        return None

sys.meta_path.insert(0, Refuse())
from pipeline.cli import main
for argv in {commands!r}:
    sys.argv = ["pipeline", *argv]
    try:
        main()
    except SystemExit as exc:
        assert not exc.code, (argv, exc.code)
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)))
"""


def test_pipeline_runs_the_toy_project_without_stages_schemas_or_model_libraries(toy):
    catalog = toy.root / "catalog.yaml"
    catalog.write_text(yaml.safe_dump(toy.catalog()))
    commands = [["run", "--catalog", str(catalog), "--until", "report", "--scheduler", "sync"],
                ["status", "--catalog", str(catalog)], ["graph"], ["explain", "--catalog", str(catalog), "report", "a"]]
    env = {**os.environ, PROJECT_ENV: toy.module}
    out = subprocess.run([sys.executable, "-c", CHILD.format(blocked=BLOCKED, commands=commands)],
                         cwd=toy.root, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
    assert "Ran 10 task(s)" in out.stdout and "square --> total" in out.stdout
    assert toy.project().reader("report", "a").table("report").column("clip_id").to_pylist() == ["a"]
    # the manifest records the orchestration's libraries, none of the DROID project's
    libraries = toy.project().store.manifest("square", "a", toy.project().current_node("square", "a").fingerprint)[
        "libraries"]
    assert {"pyarrow", "zarr", "dask"} <= set(libraries) and not {"torch", "cv2", "av"} & set(libraries)


def test_the_project_comes_from_the_argument_the_environment_or_the_one_entry_point(monkeypatch):
    from importlib.metadata import entry_points

    monkeypatch.setenv(PROJECT_ENV, "somewhere.project")
    assert project_module_name("given.project") == "given.project"
    assert project_module_name() == "somewhere.project"
    monkeypatch.delenv(PROJECT_ENV)
    installed = sorted({ep.value for ep in entry_points(group=PROJECT_ENTRY_POINTS)})
    assert installed == ["stages.project"]  # this repository's pyproject.toml declares it
    assert project_module_name() == "stages.project"


def test_two_installed_projects_are_an_error_naming_both(tmp_path, monkeypatch):
    # a second installed distribution, as pip would leave it: a dist-info folder on the path
    info = tmp_path / "other_project-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: other-project\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{PROJECT_ENTRY_POINTS}]\nother = other_project.project\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv(PROJECT_ENV, raising=False)
    with pytest.raises(PipelineError, match=r"several pipeline projects are installed "
                                            r"\(other_project.project, stages.project\): set \$PIPELINE_PROJECT"):
        project_module_name()
    monkeypatch.setenv(PROJECT_ENV, "other_project.project")
    assert project_module_name() == "other_project.project"
