"""The `square` toy stage, in its own module so tests can edit its source."""
import os
from dataclasses import dataclass

from pipeline.stage import content_path, execution_knob


@dataclass(frozen=True)
class SquareParams:
    offset: float = 0.0
    chunk: int = execution_knob(4)  # Zarr chunking: storage layout, the same values
    weights: str | None = content_path()  # a "weights file": hashed by content, not read


def square(ctx):
    from .units import as_float  # imported where the task runs: still part of the fingerprint

    if os.environ.get("TOY_SQUARE_FAILS"):  # lets tests make a forced rebuild fail
        raise RuntimeError("square: asked to fail")
    values = as_float(ctx.inputs["parse"].table("values").column("value").to_numpy())
    ctx.out.write_array("squares", values ** 2 + ctx.params.offset, chunks=(ctx.params.chunk,))
    ctx.out.set_attrs(count=len(values))
