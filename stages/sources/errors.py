"""Errors raised by the sources and the `frames` / `labels` stages.

One base class; each subclass builds a message that names the file, catalog
key or clip and what was expected, so a failure record reads on its own.
"""
from __future__ import annotations

from pipeline.errors import PipelineError


class SourceError(PipelineError):
    """Base class for every error of this package: a user-facing error (the CLI prints one red
    line and exits 1, like every pipeline error)."""


class CatalogError(SourceError):
    """A catalog key of a source is wrong (missing file, bad value)."""

    def __init__(self, source: str, key: str, problem: str, hint: str = "") -> None:
        msg = f"source {source!r}, key {key!r}: {problem}"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg)
        self.source, self.key = source, key


class VideoError(SourceError):
    """A video cannot be read (empty, not a video, no frames ...)."""


class AnnotationError(SourceError):
    """An annotation file (events table, EAF, risk boxes, labels) is malformed."""


class ClipError(SourceError):
    """A clip cannot be processed (bad id, meta inconsistent with stage params)."""
