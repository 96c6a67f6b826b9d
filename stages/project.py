"""The DROID project as the orchestration sees it: stages, source kinds, CLI commands.

`pipeline` is generic; it loads this module (``PROJECT_MODULE``) to learn what
to run.  Order of STAGE_MODULES is the natural pipeline order (used for
display only; the DAG comes from each stage's declared inputs).
"""
from __future__ import annotations

import importlib

# the project's own code: a stage's fingerprint covers every module of these packages that
# its module imports, transitively (schemas included: a layout change changes what is written)
CODE_PACKAGES = ("stages", "schemas")

STAGE_MODULES = (
    "stages.frames",
    "stages.labels",
    "stages.tracks",
    "stages.segmentation",
    "stages.depth",
    "stages.unproject",
    "stages.graphs",
    "stages.train",
    "stages.score",
    "stages.evaluate",
    "stages.fidelity",
    "stages.report.stage",
)
SOURCE_MODULES = (
    "stages.sources.synth",
    "stages.sources.hdd",
    "stages.sources.videos",
)
# the project's distribution (its version is the manifests' code_version) and the libraries whose
# versions every manifest records beside the orchestration's own (name -> distribution)
DISTRIBUTION = "droid-pipeline"
LIBRARIES = {"torch": "torch", "torchvision": "torchvision", "cv2": "opencv-python-headless", "av": "av"}

COMMAND_MODULES = (
    "stages.synth.cli",
    "stages.sources.cli",
    "stages.report.cli",
    "stages.report.export",
    "stages.results",
)


def _import_all(names, attr):
    return [getattr(importlib.import_module(name), attr) for name in names]


def stages():
    """Every registered stage (pipeline.stage.Stage)."""
    return _import_all(STAGE_MODULES, "STAGE")


def sources():
    """Source kinds: kind -> class (pipeline.source.Source)."""
    return {cls.kind: cls for cls in _import_all(SOURCE_MODULES, "SOURCE")}


def gpu_available() -> bool:
    """Whether this machine can run the CUDA stages (a local Dask cluster then gives its workers a GPU)."""
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())


def commands():
    """Extra click commands added to the `pipeline` CLI."""
    return [cmd for cmds in _import_all(COMMAND_MODULES, "COMMANDS") for cmd in cmds]
