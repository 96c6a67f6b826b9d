"""Declaring the DROID stages and answering `pipeline status` import no heavy library:
torch, OpenCV, matplotlib and SciPy are imported where a task runs, never to plan one."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import yaml

from tests.sources.hddfix import build_release

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
HEAVY = ("torch", "torchvision", "cv2", "matplotlib", "scipy", "sklearn", "transformers")


def _heavy_after(code: str) -> list[str]:
    probe = code + f"\nimport json, sys\nprint(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))\n"
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, env={**os.environ, "PYTHONPATH": REPO},
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_registry_params_and_code_hashes_import_no_heavy_library():
    code = """
import stages.project as P
from pipeline.fingerprint import code_digests
for stage in P.stages():
    stage.params()  # the defaults are constructible
    assert code_digests([stage.run.__module__, *stage.code], ("stages", "schemas"))
P.sources(); P.commands()
from stages.train import TrainParams
assert TrainParams(config="mobile").content_paths(None)   # the wheel's MobileNetV2, located torch-free
"""
    assert _heavy_after(code) == []


def test_pipeline_status_imports_no_heavy_library(tmp_path):
    build_release(tmp_path / "hdd")
    catalog = tmp_path / "catalog.yaml"
    catalog.write_text(yaml.safe_dump({"store": str(tmp_path / "store"),
                                       "sources": {"hdd": {"kind": "hdd", "root": str(tmp_path / "hdd")}}}))
    code = f"""
import sys
from pipeline.cli import main
sys.argv = ["pipeline", "status", "--catalog", {str(catalog)!r}]
try:
    main()
except SystemExit as exc:
    assert not exc.code, exc.code
"""
    assert _heavy_after(code) == []
