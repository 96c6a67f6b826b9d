"""Fixtures for the orchestration tests: a private copy of the toy project per test.

Each test gets the toy package under a unique module name in its own tmp
directory, so a test may edit a stage's source without affecting others, and
Dask worker processes can import it (PYTHONPATH).
"""
from __future__ import annotations

import importlib
import os
import shutil
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.api import Project

TOY = Path(__file__).parent / "toy"


@dataclass
class Toy:
    root: Path  # tmp dir: data/, store/, the package
    package: str
    package_dir: Path
    data: Path

    @property
    def module(self) -> str:
        return f"{self.package}.project"

    def catalog(self, **stages) -> dict:
        return {"store": str(self.root / "store"), "sources": {"txt": {"kind": "files", "path": str(self.data)}},
                "stages": stages}

    def project(self, catalog: dict | None = None, **stages) -> Project:
        return Project.from_dict(catalog or self.catalog(**stages), base_dir=self.root, project_module=self.module)

    def write(self, name: str, text: str) -> Path:
        path = self.data / name
        path.write_text(text)
        return path

    def edit_stage_source(self, module: str, old: str, new: str) -> None:
        path = self.package_dir / f"{module}.py"
        path.write_text(path.read_text().replace(old, new))
        from pipeline import executor, fingerprint
        fingerprint.forget_code()
        executor._stage_cache.clear()
        importlib.reload(importlib.import_module(f"{self.package}.{module}"))
        importlib.reload(importlib.import_module(self.module))


@pytest.fixture
def toy(tmp_path, monkeypatch) -> Toy:
    package = f"toy_{uuid.uuid4().hex[:8]}"
    pkg_root = tmp_path / "pkgs"
    shutil.copytree(TOY, pkg_root / package, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.syspath_prepend(str(pkg_root))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(pkg_root), os.environ.get("PYTHONPATH", "")]))
    data = tmp_path / "data"
    data.mkdir()
    (data / "a.txt").write_text("1 2 3")
    (data / "b.txt").write_text("4 5")
    (data / "c_test.txt").write_text("6")
    yield Toy(root=tmp_path, package=package, package_dir=pkg_root / package, data=data)
    for name in [m for m in sys.modules if m.startswith(package)]:
        del sys.modules[name]


RUNNER = """
import json, sys
from pipeline.api import Project
catalog, module, kwargs = json.loads(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
report = Project.from_dict(catalog, project_module=module).run(**kwargs)
print(json.dumps([[r["stage"], r["clip_id"], r["status"]] for r in report.results]))
sys.exit(0 if report.ok else 2)
"""


@pytest.fixture
def start_run():
    """start_run(toy, catalog, **run_kwargs): a `Project.run` in a child process (to kill or race it)."""
    import json
    import subprocess

    def start(toy: Toy, catalog: dict, **kwargs):
        # cwd: the catalog's base directory (an S3 store keeps its generated sources under it, never the repo)
        return subprocess.Popen([sys.executable, "-c", RUNNER, json.dumps(catalog), toy.module, json.dumps(kwargs)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ),
                                cwd=str(toy.root))
    return start
