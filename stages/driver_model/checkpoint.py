"""Model checkpoints as data: safetensors weights + JSON config/extra in its metadata.

One file holds everything needed to rebuild the model: the `ModelConfig` (JSON), the
state dict (safetensors: no pickle, loads safely) and a caller's `extra` dict (JSON; e.g.
step, metrics, data fingerprints).  BatchNorm's running stats are part of the state dict.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Union

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from safetensors import safe_open

from .config import ModelConfig
from .model import DriverModel, build_model

FORMAT = "droid-driver-model"
FORMAT_VERSION = "1"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read back; the message names the file."""


def save_checkpoint(path: Union[str, Path], model: DriverModel, config: ModelConfig,
                    extra: dict[str, Any] | None = None) -> Path:
    path = Path(path)
    try:
        extra_json = json.dumps(extra or {}, sort_keys=True)
    except TypeError as e:
        raise CheckpointError(f"checkpoint {path}: extra must be JSON-serialisable: {e}") from e
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION,
            "config": json.dumps(config.to_dict(), sort_keys=True), "extra": extra_json}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(state, str(tmp), metadata=meta)
    tmp.replace(path)   # a kill mid-write never leaves a truncated checkpoint at `path`
    return path


def read_metadata(path: Union[str, Path]) -> tuple[ModelConfig, dict[str, Any]]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path} is not a safetensors file: {e}") from e
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {meta.get('format')!r}, expected {FORMAT!r}")
    return ModelConfig.from_dict(json.loads(meta["config"])), json.loads(meta.get("extra", "{}"))


def load_checkpoint(path: Union[str, Path], device: Union[str, torch.device] = "cpu"
                    ) -> tuple[DriverModel, ModelConfig, dict[str, Any]]:
    path = Path(path)
    config, extra = read_metadata(path)
    model = build_model(config)
    state = load_file(str(path), device="cpu")
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {path} does not fit its own config: "
                              f"missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
    return model.to(device), config, extra
