"""Read-side API of SynthHDD ground truth (see schemas/synth.py).

SessionTruth loads one ``ground_truth/<session_id>/`` folder and answers per
frame: boxes of visible objects, dense maps (re-rendered, not stored) and 3D
agent states.  The `sim` perception backends read this.
"""
from __future__ import annotations

import pandas as pd


class SessionTruth:
    """Ground truth of one session (skeleton; implementation lands next)."""

    @classmethod
    def load(cls, ground_truth_session_dir: str) -> "SessionTruth":
        raise NotImplementedError

    @property
    def camera(self) -> dict:
        raise NotImplementedError

    def boxes(self, source_frame: int) -> pd.DataFrame:
        raise NotImplementedError

    def render(self, source_frame: int, size: tuple[int, int]) -> dict:
        raise NotImplementedError

    def agents(self, source_frame: int) -> pd.DataFrame:
        raise NotImplementedError
