"""Checking a weights file's state dict against a module before copying it in (i3d.py, mobilenet.py)."""
from __future__ import annotations

from typing import Mapping

import torch


def mismatch(expected: Mapping[str, tuple[int, ...]], given: Mapping[str, torch.Tensor]) -> str:
    """'' when `given` has exactly the keys and shapes of `expected`, else what differs:
    'N missing [...]; N unexpected [...]; N mis-shaped [key: file (..) vs model (..)]'."""
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    bad_shape = sorted(f"{k}: file {tuple(given[k].shape)} vs model {expected[k]}"
                       for k in set(expected) & set(given) if tuple(given[k].shape) != tuple(expected[k]))

    def head(xs: list[str]) -> str:
        return ", ".join(xs[:5]) + (f" ... (+{len(xs) - 5})" if len(xs) > 5 else "")
    parts = [f"{len(missing)} missing [{head(missing)}]" if missing else "",
             f"{len(unexpected)} unexpected [{head(unexpected)}]" if unexpected else "",
             f"{len(bad_shape)} mis-shaped [{head(bad_shape)}]" if bad_shape else ""]
    return "; ".join(p for p in parts if p)
