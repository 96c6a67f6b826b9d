"""The `videos` source: any folder of dashcam videos, optionally labelled.

Design note.  Every file with a video extension (mp4, avi, mov, mkv; case
insensitive) directly in ``path`` (or below it with ``recursive: true``) is one
session whose id is the sanitised file stem (``my drive (1).MP4`` ->
``my_drive_1``; a clash gets the extension appended).  Videos are probed,
sampled and cut exactly like HDD sessions.

Optional ``labels``: a CSV/Parquet table with one row per labelled frame:
``video`` (file name) or ``session`` (id), ``frame`` or ``timestamp_ms``, and
any of ``intention`` (class index or name), ``response`` (0/1 or
go/stop/deviate), ``cause``, ``split`` (train/val/test; anything else is test).  A sampled frame takes the
label of the last labelled frame at or before it (labels hold until the next
row).  Sessions without labels are split "test" and their windows are
unlabelled (-1), so every window is scored.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

from pipeline.source import SourceEnv
from pipeline.stage import Clip
from schemas import video_labels as VL
from stages.sources import clips as C
from stages.sources.annotations import PICKLE_SUFFIXES, session_key
from stages.sources.errors import CatalogError
from stages.sources.hdd import list_video
from stages.sources.meta import VideosClipMeta
from stages.sources.video import VIDEO_EXTENSIONS

log = logging.getLogger("stages.sources")


@dataclass(frozen=True)
class VideosParams:
    path: str = field(default="", metadata={"path": "dir"})
    labels: str | None = field(default=None, metadata={"path": "file"})
    extensions: tuple[str, ...] = VIDEO_EXTENSIONS
    recursive: bool = False
    clip_seconds: float = C.DEFAULT_CLIP_SECONDS
    sample_fps: float = C.DEFAULT_SAMPLE_FPS
    window: int = C.DEFAULT_WINDOW


def _label_splits(path: str) -> tuple[set[str], dict[str, str]]:
    """(labelled session ids, session -> split) from the labels table."""
    from stages.sources.labels_table import read_labels_table

    table = read_labels_table(path)
    sessions = set(table[VL.COL_SESSION].map(session_key))
    splits = {}
    if VL.COL_SPLIT in table:
        for s, sp in zip(table[VL.COL_SESSION].map(session_key), table[VL.COL_SPLIT].astype(str)):
            name = sp.strip().lower()
            splits[s] = name if name in ("train", "val") else "test"
    return sessions, splits


class VideosSource:
    """Catalog kind ``videos``."""

    kind = "videos"
    Params = VideosParams

    def __init__(self, params: VideosParams, env: SourceEnv) -> None:
        self.p, self.env = params, env
        if not params.path:
            raise CatalogError(env.name, "path", "missing", "set `path:` to a folder of videos")
        self.folder = params.path if os.path.isabs(params.path) else os.path.join(env.catalog_dir, params.path)
        self.labels = None
        if params.labels:
            lp = params.labels
            self.labels = lp if os.path.isabs(lp) else os.path.join(env.catalog_dir, lp)

    def files(self) -> list[str]:
        if not os.path.isdir(self.folder):
            raise CatalogError(self.env.name, "path", f"folder does not exist: {self.folder}")
        exts = tuple(e.lower() if e.startswith(".") else "." + e.lower() for e in self.p.extensions)
        out = []
        walker = os.walk(self.folder) if self.p.recursive else [(self.folder, [], os.listdir(self.folder))]
        for d, _, names in walker:
            out += [os.path.join(d, n) for n in names if n.lower().endswith(exts)]
        return sorted(out)

    def clips(self) -> list[Clip]:
        env, p = self.env, self.p
        if self.labels and not os.path.isfile(self.labels):
            raise CatalogError(env.name, "labels", f"file not found: {self.labels}")
        if self.labels and self.labels.lower().endswith(PICKLE_SUFFIXES):
            raise CatalogError(env.name, "labels", "pickled labels are not supported", "use CSV or Parquet")
        labelled, splits = _label_splits(self.labels) if self.labels else (set(), {})
        files = self.files()
        if not files:
            log.warning("source %s: no videos with extensions %s in %s", env.name, p.extensions, self.folder)
        used: dict[str, str] = {}
        out: list[Clip] = []
        labels_id = env.file_identity(self.labels) if self.labels else None
        for path in files:
            stem, ext = os.path.splitext(os.path.basename(path))
            sid = C.sanitize_id(stem)
            if sid in used:
                sid = C.sanitize_id(f"{stem}_{ext.lstrip('.')}")
            used[sid] = path
            name = os.path.basename(path)
            has = sid in labelled or session_key(name) in labelled or session_key(stem) in labelled
            split = splits.get(sid, splits.get(name, splits.get(stem, "test")))
            base = VideosClipMeta(kind=self.kind, session=sid, session_dir=os.path.dirname(path),
                                  labels=self.labels if has else None, label_keys=(sid, name, stem))
            ident = {"kind": self.kind, "session": sid,
                     "params": {"sample_fps": p.sample_fps, "window": p.window, "clip_seconds": p.clip_seconds}}
            labels = {"labels": labels_id if has else None}
            out.extend(list_video(env, sid, split, path, None, base, ident, labels, clip_seconds=p.clip_seconds,
                                  sample_fps=p.sample_fps, window=p.window))
        return out


SOURCE = VideosSource
