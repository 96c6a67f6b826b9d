"""Test helpers for stage unit tests: run one stage on one clip into the real store, and a SourceEnv.

Only used where a test calls a stage function directly; the end-to-end test
goes through pipeline.api.Project.  `run_stage` writes through the real store's
Writer (pipeline/store.py: schema metadata, Zarr layout, the manifest written
last) into a store rooted at ``out_dir`` and hands back its Reader, so a unit
test sees exactly what a pipeline run would have committed.
"""
from __future__ import annotations

import logging

from pipeline.executor import run_stage_once
from pipeline.fingerprint import FileIdentity
from pipeline.source import SourceEnv


class ListLog(logging.Logger):
    """A logger that keeps its warnings for assertions."""

    def __init__(self):
        super().__init__("test.stage")
        self.warnings: list[str] = []

    def warning(self, msg, *args, **kw):
        self.warnings.append(msg % args if args else msg)


def run_stage(stage, clip, params, out_dir):
    """Run stage.run on one clip into a store at ``out_dir``; returns (summary, reader, warnings)."""
    log = ListLog()
    summary, reader = run_stage_once(stage, clip, params, str(out_dir), fingerprint="test", log=log)
    return summary, reader, log.warnings


file_identity = FileIdentity()  # the orchestration's own content digests, cached by path, size, mtime


def make_env(workdir, catalog_dir, name="src", cache=None):
    return SourceEnv(name=name, workdir=str(workdir), file_identity=file_identity,
                     cache={} if cache is None else cache, catalog_dir=str(catalog_dir))
