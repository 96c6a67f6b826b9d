"""The `synth` source: SynthHDD generated on demand, read like HDD.

Design note.  The catalog keys mirror ``stages.synth.SynthParams`` (sessions,
seed, size, fps, duration ...) plus this package's clip/sampling keys
(``sample_fps``, ``window``, ``clip_seconds``).  The release is generated into
``env.workdir/<sha256 of the SynthParams, 16 hex>/`` the first time it is
listed (``stages.synth.generate`` is idempotent; a release whose
``_SUCCESS`` marker exists is not touched) and then listed by the same
:class:`stages.sources.hdd.ReleaseReader` as real HDD data, so SynthHDD
exercises the real reader.  Its clips also carry ``ground_truth_dir`` for the
`sim` perception backends and the counterfactual table for `labels`.

The params dataclass is built from SynthParams' own fields at import time, so
a flag added to the generator is a catalog key here without an edit.  While
``stages.synth`` has no SynthParams yet, a fallback with the documented synth keys (docs/CATALOG.md) keeps
the catalog loadable and listing raises a clear error.
"""
from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import typing

from pipeline.fingerprint import execution_fields
from pipeline.source import SourceEnv
from pipeline.stage import Clip
from schemas import synth as SY
from stages.sources import clips as C
from stages.sources.errors import SourceError
from stages.sources.hdd import HddParams, ReleaseReader

try:
    from stages.synth import SynthParams, generate  # type: ignore[attr-defined]
except ImportError:  # generator not merged yet
    SynthParams = generate = None

# generator keys that change how fast a release is built, not what it contains
_NOT_CONTENT = tuple(execution_fields(SynthParams)) if SynthParams is not None else ("workers",)

_OWN_FIELDS = (
    ("sample_fps", float, C.DEFAULT_SAMPLE_FPS),
    ("window", int, C.DEFAULT_WINDOW),
    ("clip_seconds", float, C.DEFAULT_CLIP_SECONDS),
)


@dataclasses.dataclass(frozen=True)
class _FallbackSynthParams:
    sessions: int = 24
    seed: int = 0
    size: tuple[int, int] = (640, 360)
    fps: float = 10.0
    duration: float = 40.0
    test_fraction: float = 0.25


def _build_params() -> type:
    base = SynthParams if SynthParams is not None else _FallbackSynthParams
    hints = typing.get_type_hints(base)
    fields = []
    for f in dataclasses.fields(base):
        default = (dataclasses.field(default_factory=f.default_factory, metadata=f.metadata) if f.default_factory
                   is not dataclasses.MISSING else dataclasses.field(default=f.default, metadata=f.metadata))
        fields.append((f.name, hints[f.name], default))
    names = {f[0] for f in fields}
    fields += [(n, t, dataclasses.field(default=d)) for n, t, d in _OWN_FIELDS if n not in names]
    return dataclasses.make_dataclass("SynthSourceParams", fields, frozen=True)


Params = _build_params()
Params.__module__ = __name__


def synth_params(params) -> object:
    """The generator's own params (the source keys minus the clip/sampling keys)."""
    base = SynthParams if SynthParams is not None else _FallbackSynthParams
    names = [f.name for f in dataclasses.fields(base)]
    return base(**{n: getattr(params, n) for n in names})


def content_params(params) -> dict:
    """The generator params that determine the release's content (JSON-able)."""
    sp = dataclasses.asdict(synth_params(params))
    if sp.get("recipe") == "v1":   # v1 is the world from before recipes: its releases keep their hash
        del sp["recipe"]
    return {k: v for k, v in sp.items() if k not in _NOT_CONTENT}


def release_hash(params) -> str:
    sp = content_params(params)
    blob = json.dumps(sp, sort_keys=True, separators=(",", ":"), default=list)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class SynthSource:
    """Catalog kind ``synth``."""

    kind = "synth"
    Params = Params

    def __init__(self, params, env: SourceEnv) -> None:
        self.params, self.env = params, env
        self.root = os.path.join(env.workdir, release_hash(params))

    def ensure_release(self) -> str:
        if os.path.isfile(os.path.join(self.root, SY.SUCCESS_MARKER)):
            return self.root
        if generate is None:
            raise SourceError(f"source {self.env.name!r}: stages.synth.generate is not available, "
                              f"cannot build SynthHDD into {self.root}")
        os.makedirs(os.path.dirname(self.root), exist_ok=True)
        # one generator per release: two runs on a fresh store wait for each other, not race
        with open(f"{self.root}.lock", "a+") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                if not os.path.isfile(os.path.join(self.root, SY.SUCCESS_MARKER)):
                    generate(self.root, synth_params(self.params))
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
        return self.root

    def clips(self) -> list[Clip]:
        root = self.ensure_release()
        p = self.params
        hdd = HddParams(root=root, sample_fps=p.sample_fps, window=p.window, clip_seconds=p.clip_seconds)
        extra = {"synth": content_params(p)}
        return ReleaseReader(hdd, self.env, self.kind, root, extra_identity=extra, ground_truth=True).clips()


SOURCE = SynthSource
