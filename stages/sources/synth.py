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
from schemas import hdd_layout as HL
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
    # rendered counterfactual windows (stages/synth/counterfactual_release.py): the kinds to render
    # (none: no counterfactual clips) for `counterfactual_frames` evenly spread Test2 frames
    ("counterfactual_video", tuple[str, ...], ()),
    ("counterfactual_frames", int, 24),
    # the `removed` windows of this many evenly spread risk-box frames of the train sessions, as clips
    # of split SY.CF_TRAIN_SPLIT (0: none): what training on rendered counterfactuals fits
    ("counterfactual_train_frames", int, 0),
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
        clips = ReleaseReader(hdd, self.env, self.kind, root, extra_identity=extra, ground_truth=True).clips()
        if p.counterfactual_video:
            clips += self.counterfactual_clips(root)
        if p.counterfactual_train_frames:
            clips += self.counterfactual_clips(root, "train")
        return clips

    # -- rendered counterfactual windows -------------------------------
    def counterfactual_request(self, split: str = "test") -> dict:
        """What the counterfactual release of the test sessions (or the train sessions) renders."""
        p = self.params
        if split == "train":
            return {"kinds": [SY.CF_VIDEO_REMOVED], "frames": int(p.counterfactual_train_frames),
                    "sample_fps": float(p.sample_fps), "window": int(p.window), "split": "train"}
        return {"kinds": sorted(set(p.counterfactual_video)), "frames": int(p.counterfactual_frames),
                "sample_fps": float(p.sample_fps), "window": int(p.window)}

    def ensure_counterfactual_release(self, root: str, split: str = "test") -> str:
        """The counterfactual release beside the release, built once (under the same kind of lock)."""
        from stages.synth.counterfactual_release import VERSION, build_counterfactual_release

        req = self.counterfactual_request(split)
        blob = json.dumps({**req, "version": VERSION}, sort_keys=True, separators=(",", ":"))
        out = f"{root}-cf-{hashlib.sha256(blob.encode()).hexdigest()[:12]}"
        bad = [k for k in req["kinds"] if k not in SY.CF_VIDEO_KINDS]
        if bad or req["frames"] < 1:
            raise SourceError(f"source {self.env.name!r}: counterfactual_video takes kinds from {SY.CF_VIDEO_KINDS} "
                              f"and counterfactual_frames / counterfactual_train_frames >= 1; got "
                              f"{list(self.params.counterfactual_video)}, {req['frames']}")
        with open(f"{out}.lock", "a+") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                build_counterfactual_release(root, out, tuple(req["kinds"]), req["frames"], req["sample_fps"],
                                             req["window"], workers=self.params.workers, split=split)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
        return out

    def counterfactual_clips(self, root: str, split: str = "test") -> list[Clip]:
        """One clip per counterfactual session, in split SY.CF_SPLIT (only perception stages and
        `fidelity` take them), or for the train sessions' release SY.CF_TRAIN_SPLIT (`train`)."""
        import pandas as pd

        from stages.sources.hdd import list_video
        from stages.sources.meta import ReleaseClipMeta

        cf_root = self.ensure_counterfactual_release(root, split)
        p, env = self.params, self.env
        clip_split = SY.CF_TRAIN_SPLIT if split == "train" else SY.CF_SPLIT
        index = pd.read_parquet(os.path.join(cf_root, SY.CF_WINDOWS_TABLE))
        extra = {"synth": content_params(p), "counterfactual": self.counterfactual_request(split)}
        out: list[Clip] = []
        for cf_id in index[SY.COL_CF_SESSION_ID]:
            folder = os.path.join(cf_root, cf_id)
            ts_file = os.path.join(folder, HL.TIMESTAMPS_FILE)
            video = os.path.join(folder, os.path.dirname(HL.TIMESTAMPS_FILE), f"{cf_id}.mp4")
            base = ReleaseClipMeta(kind=self.kind, session=cf_id, session_dir=folder, timestamps=ts_file,
                                   calibration=os.path.join(folder, HL.CALIBRATION_FILE),
                                   can=os.path.join(folder, HL.CAN_FILE),
                                   ground_truth_dir=os.path.join(cf_root, HL.GROUND_TRUTH_DIR, cf_id))
            ident = {"kind": self.kind, **extra, "session": cf_id,
                     "params": {"sample_fps": p.sample_fps, "window": p.window, "clip_seconds": p.clip_seconds},
                     "timestamps": env.file_identity(ts_file)}
            out += list_video(env, cf_id, clip_split, video, ts_file, base, ident, None,
                              clip_seconds=p.clip_seconds, sample_fps=p.sample_fps, window=p.window)
        return out


SOURCE = SynthSource
