"""Bench-only project: N files -> a chain of 8 tiny per-clip stages (for status/no-op timings)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import ClassVar

from pipeline.fingerprint import digest
from pipeline.stage import SOURCE, Clip, Stage


@dataclass(frozen=True)
class DirParams:
    path: str = field(default="", metadata={"path": "dir"})


class DirSource:
    kind: ClassVar[str] = "dir"
    Params: ClassVar[type] = DirParams

    def __init__(self, params, env):
        self.params, self.env = params, env

    def clips(self):
        root = self.params.path
        return [Clip(clip_id=n[:-4], session=n[:-4], source=self.env.name, split="train",
                     identity=digest(self.env.file_identity(os.path.join(root, n))), meta={})
                for n in sorted(os.listdir(root)) if n.endswith(".txt")]


def touch(ctx):
    ctx.out.write_json("v", {"clip": ctx.clip.clip_id})


NAMES = [f"s{i}" for i in range(int(os.environ.get("BENCH_STAGES", "8")))]
STAGES = [Stage(name, touch, inputs=(NAMES[i - 1] if i else SOURCE,)) for i, name in enumerate(NAMES)]


def stages():
    return STAGES


def sources():
    return {"dir": DirSource}


def commands():
    return []
