"""Reading a weights file's state dict safely and checking it against a module before copying
it in (the I3D loader in i3d.py and the MobileNetV2 loader in mobilenet.py)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Union

import torch
from torch import nn


def read_tensor_dict(path: Union[str, Path], error: type[Exception], what: str) -> dict[str, torch.Tensor]:
    """name -> tensor from `path`, loaded with torch.load(weights_only=True).  Accepts a bare state
    dict, one wrapped as {"state_dict": ...}, and a DataParallel "module." prefix; anything else
    raises `error` naming the file (`what` says whose weights, e.g. "I3D weights file")."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise error(f"{what} {path} is not a torch state dict loadable with weights_only=True: {e}") from e
    if isinstance(state, Mapping) and isinstance(state.get("state_dict"), Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise error(f"{what} {path} does not hold a flat name -> tensor state dict")
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}


def expected_shapes(module: nn.Module) -> dict[str, tuple[int, ...]]:
    """Key -> shape a weights file must provide for `module` (num_batches_tracked is optional:
    older files were saved before BatchNorm had it)."""
    return {k: tuple(v.shape) for k, v in module.state_dict().items() if not k.endswith("num_batches_tracked")}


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


def copy_into(module: nn.Module, given: Mapping[str, torch.Tensor]) -> None:
    """Copy checked tensors into `module`'s parameters and buffers in place (dtype converted)."""
    with torch.no_grad():
        own = module.state_dict()
        for k, v in given.items():
            own[k].copy_(v.to(own[k].dtype))
