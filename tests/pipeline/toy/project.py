"""A tiny test-only project: text files in, numbers through four stages.

parse (source) -> square -> total (fan-in over train clips) -> report (per clip, also needs parse)
plus `boom` (fails on files that say so) and `slowwrite` (writes slowly, for crash tests).
"""
from __future__ import annotations

import importlib
import os
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import pyarrow as pa

from pipeline.errors import StageInputError
from pipeline.fingerprint import digest
from pipeline.stage import SOURCE, Clip, Stage, source_facet

# found by name, as a project registry does (stages/project.py): so project.py's own stages do
# not import square.py, and editing it stales `square` and its downstream only
_square = importlib.import_module(f"{__package__}.square")
SquareParams, square = _square.SquareParams, _square.square


@dataclass(frozen=True)
class FilesParams:
    path: str = field(default="", metadata={"path": "dir"})
    pattern: str = ".txt"


class FilesSource:
    """Every `*.txt` file of a folder is a clip; `*_test.txt` files are test clips."""

    kind: ClassVar[str] = "files"
    Params: ClassVar[type] = FilesParams

    def __init__(self, params: FilesParams, env):
        self.params, self.env = params, env

    def clips(self):
        root = os.path.join(self.env.catalog_dir, self.params.path)
        out = []
        for name in sorted(os.listdir(root)):
            if not name.endswith(self.params.pattern):
                continue
            path = os.path.join(root, name)
            stem = name[: -len(self.params.pattern)]
            identity = digest({"file": self.env.file_identity(path)})
            tags = os.path.join(root, stem + ".tags")  # optional side file: the clip's "labels"
            tag_id = self.env.file_identity(tags) if os.path.exists(tags) else None
            out.append(Clip(clip_id=stem, session=stem.split("_")[0], source=self.env.name,
                            split="test" if stem.endswith("_test") else "train", identity=identity,
                            meta={"path": path, "tags": tags}, facets={"tags": digest([identity, tag_id])}))
        return out


@dataclass(frozen=True)
class ParseParams:
    scale: float = 1.0


def parse(ctx):
    with open(ctx.clip.meta["path"]) as f:
        text = f.read()
    try:
        values = [float(v) * ctx.params.scale for v in text.split()]
    except ValueError:
        raise StageInputError(f"{ctx.clip.meta['path']}: not a list of numbers") from None
    ctx.out.write_table("values", pa.table({"value": pa.array(values, pa.float64())}))
    return {"n": len(values)}


def total(ctx):
    s = sum(float(np.asarray(r.array("squares")[:]).sum()) for r in ctx.inputs["square"].values())
    ctx.out.write_json("total", {"total": s, "clips": sorted(ctx.inputs["square"]), "threads": ctx.threads})


def report(ctx):
    t = ctx.inputs["total"].json("total")["total"]
    n = ctx.inputs["parse"].table("values").num_rows
    ctx.out.write_table("report", pa.table({"clip_id": [ctx.clip.clip_id], "share": [n / max(t, 1e-9)]}))


def tags(ctx):
    path = ctx.clip.meta["tags"]
    text = open(path).read() if os.path.exists(path) else ""
    ctx.out.write_json("tags", {"tags": text.split()})


def boom(ctx):
    if "boom" in open(ctx.clip.meta["path"]).read():
        raise RuntimeError(f"clip {ctx.clip.clip_id} says boom")
    ctx.out.write_json("ok", {"ok": True})


@dataclass(frozen=True)
class SlowParams:
    seconds: float = 0.0
    marker_dir: str = ""


def slowwrite(ctx):
    """Writes an array chunk by chunk with pauses (crash-safety tests kill it half-way)."""
    arr = ctx.out.create_array("data", shape=(10, 1000), dtype="float64", chunks=(1, 1000))
    if ctx.params.marker_dir:
        with open(os.path.join(ctx.params.marker_dir, f"{ctx.clip.clip_id}.started"), "w") as f:
            f.write(str(os.getpid()))
    for i in range(10):
        arr[i] = np.full(1000, float(i))
        time.sleep(ctx.params.seconds / 10)
    ctx.out.write_json("done", {"rows": 10})


STAGES = [
    Stage("parse", parse, version="1", inputs=(SOURCE,), params=ParseParams),
    Stage("square", square, version="1", inputs=("parse",), params=SquareParams),
    Stage("total", total, version="1", inputs=("square",), fan_in=True, splits=("train",)),
    Stage("report", report, version="1", inputs=("total", "parse")),
    Stage("boom", boom, inputs=(SOURCE,)),
    Stage("tags", tags, inputs=(source_facet("tags"),)),
    Stage("slowwrite", slowwrite, inputs=("parse",), params=SlowParams),
]


def stages():
    return list(STAGES)


def sources():
    return {FilesSource.kind: FilesSource}


def commands():
    return []
