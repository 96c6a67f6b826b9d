"""A tiny SynthHDD release shared by the synth tests (generated once per test session)."""
from __future__ import annotations

import os

import pytest

from stages.synth import SynthParams, generate

TINY = dict(sessions=3, seed=3, size=(320, 180), fps=10.0, duration=22.0, test_fraction=0.34, workers=1)


@pytest.fixture(scope="session")
def tiny_params() -> SynthParams:
    return SynthParams(**TINY)


@pytest.fixture(scope="session")
def tiny_release(tmp_path_factory, tiny_params) -> str:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    root = str(tmp_path_factory.mktemp("synth") / "release")
    generate(root, tiny_params)
    return root
