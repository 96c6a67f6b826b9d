"""Errors of the orchestration: one base class, small subclasses that build their own message.

Messages say what was expected, what was found, where (file, key, clip) and,
when we can guess, how to fix it ("did you mean ...").
"""
from __future__ import annotations

import difflib
from typing import Iterable


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(word), list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


class PipelineError(Exception):
    """Base class: a user-facing error with a complete message."""


class CatalogError(PipelineError):
    def __init__(self, file: str, key: str, problem: str, hint: str = ""):
        self.file, self.key, self.problem = file, key, problem
        msg = f"{file}: {key}: {problem}"
        if hint:
            msg += f" — {hint}"
        super().__init__(msg)


class ClipIdError(PipelineError):
    def __init__(self, clip_id: str, where: str = ""):
        where = f" ({where})" if where else ""
        super().__init__(
            f"invalid clip id {clip_id!r}{where}: clip ids use only letters, digits, '_', '.', '-' "
            "and never contain '..'"
        )


class StageGraphError(PipelineError):
    """The stage graph is malformed (unknown input, duplicate name, cycle)."""


class UnknownStageError(PipelineError):
    def __init__(self, name: str, known: Iterable[str]):
        known = list(known)
        super().__init__(f"unknown stage {name!r}{did_you_mean(name, known)}; stages are: {', '.join(known)}")


class ArtifactMissingError(PipelineError):
    def __init__(self, stage: str, clip_id: str, fingerprint: str | None = None):
        at = f" at fingerprint {fingerprint[:12]}" if fingerprint else ""
        super().__init__(
            f"no artifact for stage {stage!r}, clip {clip_id!r}{at}; run `pipeline run --until {stage}` first"
        )


class FingerprintError(PipelineError):
    """A value cannot be hashed reproducibly."""


class LockError(PipelineError):
    """An artifact is locked by another run for longer than we were told to wait."""


class StageInputError(PipelineError):
    """A stage's input is unusable (raised by stages for bad source files)."""
