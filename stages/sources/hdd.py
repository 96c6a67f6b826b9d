"""The `hdd` source: an HDD-style release on disk (the real HDD or SynthHDD).

Design note.  Nobody here has seen the licensed release, so every path is a
catalog key with a default from schemas/hdd_layout.py.  Listing a release:

1. find session folders (``session_glob`` under ``root``); the session id is
   the first 12 digits of the folder name (``2017-06-06-16-47-..`` ->
   ``201706061647``), else the sanitised folder name;
2. assign splits from the session lists (``splits: {train: file, val: file,
   test: file}`` or ``train_sessions`` / ``val_sessions`` / ``test_sessions``);
   the default ``<root>/splits/val.txt`` is optional (none = no validation
   split), a session in two lists is an error, sessions in no list are skipped;
3. probe each session's video once (cached in env.cache by file identity), build
   its ms timeline (timestamps.csv, else PTS, else index/fps), sample it at
   ``sample_fps`` with the shared rule and cut it into clips.

A session whose video is missing or unreadable still yields one clip whose
meta carries the error, so that one bad file fails one clip, not the listing.
Relative paths given in the catalog resolve against the catalog's folder;
defaults resolve against ``root``.  A clip's media identity hashes the source
kind, the sampling params, the video's and timestamps' identities and the clip
bounds; its "labels" facet adds the annotation files, the CAN table (the labels
read ego speed from it), event maps and split, so editing them re-runs `labels`
(and what reads it) but never the perception caches.
"""
from __future__ import annotations

import glob
import logging
import os
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

from pipeline.source import SourceEnv
from pipeline.stage import Clip
from schemas import hdd_layout as HL
from schemas import synth as SY
from stages.sources import clips as C
from stages.sources import video as V
from stages.sources.annotations import PICKLE_SUFFIXES, event_maps
from stages.sources.errors import AnnotationError, CatalogError, SourceError
from stages.sources.meta import ClipMeta, ReleaseClipMeta, event_map

log = logging.getLogger("stages.sources")


@dataclass(frozen=True)
class HddParams:
    root: str = field(default="", metadata={"path": "dir"})
    session_glob: str = HL.SESSION_GLOB
    video_glob: str = HL.VIDEO_GLOB
    timestamps_file: str = HL.TIMESTAMPS_FILE
    calibration_file: str = HL.CALIBRATION_FILE
    can_file: str = HL.CAN_FILE  # per session, optional: ego speed for the labels
    # None -> <root>/annotations/events.parquet|.csv, <root>/annotations/eaf, risk_boxes.parquet|.csv if present
    events: str | None = field(default=None, metadata={"path": "file"})
    eaf_dir: str | None = field(default=None, metadata={"path": "dir"})
    risk_boxes: str | None = field(default=None, metadata={"path": "file"})
    splits: Mapping[str, str] | None = None  # train/val/test -> session list file; None -> <root>/splits/*.txt
    train_sessions: tuple[str, ...] | None = None
    val_sessions: tuple[str, ...] | None = None
    test_sessions: tuple[str, ...] | None = None
    goal_events: Mapping[int, str] | None = None
    cause_events: Mapping[int, str] | None = None
    stimulus_events: Mapping[int, str] | None = None
    event_fps: float = HL.SOURCE_FPS  # annotation frame rate: frame = int(ms * event_fps / 1000)
    trust_pickle: bool = False
    clip_seconds: float = C.DEFAULT_CLIP_SECONDS
    sample_fps: float = C.DEFAULT_SAMPLE_FPS  # must equal the frames/labels `fps`
    window: int = C.DEFAULT_WINDOW  # T; clips overlap by window - 1 sampled frames
    sessions: tuple[str, ...] | None = None  # restrict to these session ids


def session_id(folder_name: str) -> str:
    digits = re.sub(r"\D", "", folder_name)
    return digits[:12] if len(digits) >= 12 else C.sanitize_id(folder_name)


def _read_list(path: str) -> list[str]:
    with open(path) as fh:
        return [session_id(os.path.basename(x.strip().rstrip("/"))) if not x.strip().isdigit()
                else x.strip() for x in fh if x.strip() and not x.strip().startswith("#")]


class ReleaseReader:
    """Lists clips of an HDD-layout release; shared by the hdd and synth sources."""

    def __init__(self, params: HddParams, env: SourceEnv, kind: str, root: str,
                 extra_identity: Mapping[str, Any] | None = None,
                 ground_truth: bool = False) -> None:
        self.p, self.env, self.kind = params, env, kind
        self.root = root
        self.extra_identity = dict(extra_identity or {})
        self.ground_truth = ground_truth

    # -- paths ---------------------------------------------------------
    def _given(self, key: str, value: str) -> str:
        path = value if os.path.isabs(value) else os.path.join(self.env.catalog_dir, value)
        if not os.path.exists(path):
            raise CatalogError(self.env.name, key, f"path does not exist: {path}")
        return path

    def _default(self, *candidates: str) -> str | None:
        for c in candidates:
            path = os.path.join(self.root, c)
            if os.path.exists(path):
                return path
        return None

    def _table_path(self, key: str, value: str | None, default: str) -> str | None:
        if value is not None:
            path = self._given(key, value)
        else:
            stem = os.path.splitext(default)[0]
            path = self._default(default, stem + ".csv")
        if path and path.lower().endswith(PICKLE_SUFFIXES) and not self.p.trust_pickle:
            raise CatalogError(self.env.name, key, f"{path} is a pickle",
                               "unpickling can run code; set `trust_pickle: true` if you trust it")
        return path

    def splits(self) -> dict[str, str]:
        """session id -> 'train' | 'val' | 'test'."""
        p = self.p
        if p.train_sessions is not None or p.val_sessions is not None or p.test_sessions is not None:
            key = "train_sessions/val_sessions/test_sessions"
            lists = {split: [C.validate_id(str(s), "session id") for s in ids or ()]
                     for split, ids in (("train", p.train_sessions), ("val", p.val_sessions),
                                        ("test", p.test_sessions))}
            where = {split: f"{split}_sessions" for split in lists}
        else:
            key = "splits"
            if p.splits is None:
                files = {}
                for split, rel in HL.SPLIT_FILES.items():
                    path = os.path.join(self.root, rel)
                    if os.path.isfile(path):
                        files[split] = path
                    elif split not in HL.OPTIONAL_SPLITS:
                        raise CatalogError(self.env.name, "splits", f"session list for {split!r} not found: {path}",
                                           "give `splits: {train: FILE, val: FILE, test: FILE}` (val optional) "
                                           "or train_sessions/val_sessions/test_sessions")
            else:
                unknown = sorted(str(k) for k in p.splits if k not in HL.SPLIT_FILES)
                if unknown:
                    raise CatalogError(self.env.name, "splits", f"unknown split {unknown[0]!r}",
                                       "use train, val and test")
                files = {k: self._given(f"splits.{k}", v) for k, v in p.splits.items()}
            lists = {split: _read_list(path) for split, path in files.items()}
            where = dict(files)
        out: dict[str, str] = {}
        for split in HL.SPLIT_FILES:  # train, val, test
            for s in lists.get(split, ()):
                if out.get(s, split) != split:
                    raise CatalogError(self.env.name, key,
                                       f"session {s} is in two splits, {out[s]!r} ({where[out[s]]}) and "
                                       f"{split!r} ({where[split]})", "a session belongs to one split only")
                out[s] = split
        return out

    # -- listing -------------------------------------------------------
    def clips(self) -> list[Clip]:
        p = self.p
        if not os.path.isdir(self.root):
            raise CatalogError(self.env.name, "root", f"release folder does not exist: {self.root}")
        split_of = self.splits()
        events = self._table_path("events", p.events, HL.EVENTS_FILE)
        risk = self._table_path("risk_boxes", p.risk_boxes, HL.RISK_BOXES_FILE)
        eaf_dir = self._given("eaf_dir", p.eaf_dir) if p.eaf_dir is not None else self._default(HL.EAF_DIR)
        try:
            maps = event_maps(p.goal_events, p.cause_events, p.stimulus_events)
        except AnnotationError as exc:
            key = str(exc).split(":")[0]
            raise CatalogError(self.env.name, key, str(exc).split(": ", 1)[1]) from None
        wanted = set(str(s) for s in p.sessions) if p.sessions is not None else None
        found = {}
        for folder in sorted(glob.glob(os.path.join(self.root, p.session_glob))):
            if os.path.isdir(folder):
                found.setdefault(session_id(os.path.basename(folder)), folder)
        if not found:
            raise CatalogError(self.env.name, "session_glob",
                               f"no session folders match {os.path.join(self.root, p.session_glob)}")
        if wanted is not None:
            missing = sorted(wanted - set(found))
            if missing:
                raise CatalogError(self.env.name, "sessions", f"sessions not found under {self.root}: {missing}")
        fid = self.env.file_identity
        shared_ids = {"events": fid(events) if events else None, "risk_boxes": fid(risk) if risk else None}
        out: list[Clip] = []
        for sid, folder in found.items():
            if wanted is not None and sid not in wanted:
                continue
            if sid not in split_of:
                log.info("source %s: session %s is in no split list; skipped", self.env.name, sid)
                continue
            out.extend(self._session(sid, folder, split_of[sid], events, risk, eaf_dir, maps, shared_ids))
        return out

    def _session(self, sid, folder, split, events, risk, eaf_dir, maps, shared_ids) -> list[Clip]:
        p, env = self.p, self.env
        eaf = os.path.join(eaf_dir, f"{sid}.eaf") if eaf_dir else None
        eaf = eaf if eaf and os.path.isfile(eaf) else None
        ts_file = os.path.join(folder, p.timestamps_file)
        ts_file = ts_file if os.path.isfile(ts_file) else None
        calib = os.path.join(folder, p.calibration_file)
        gt = os.path.join(self.root, HL.GROUND_TRUTH_DIR, sid) if self.ground_truth else None
        gt = gt if gt and os.path.isdir(gt) else None
        cf = os.path.join(gt, SY.COUNTERFACTUAL_TABLE) if gt else None
        can = os.path.join(folder, p.can_file)
        can = can if os.path.isfile(can) else None
        base = ReleaseClipMeta(
            kind=self.kind, session=sid, session_dir=folder, timestamps=ts_file,
            calibration=calib if os.path.isfile(calib) else None, can=can, ground_truth_dir=gt,
            events=events, eaf=eaf, risk_boxes=risk, counterfactual=cf if cf and os.path.isfile(cf) else None,
            trust_pickle=bool(p.trust_pickle), goal_events=event_map(maps[HL.LAYER_GOAL]),
            cause_events=event_map(maps[HL.LAYER_CAUSE]), stimulus_events=event_map(maps[HL.LAYER_STIMULUS]),
            event_fps=float(p.event_fps))
        json_maps = {layer: {str(k): v for k, v in m.items()} for layer, m in maps.items()}
        ident = {"kind": self.kind, **self.extra_identity, "session": sid,
                 "params": {"sample_fps": p.sample_fps, "window": p.window, "clip_seconds": p.clip_seconds},
                 "timestamps": env.file_identity(ts_file) if ts_file else None}
        labels = {**shared_ids, "eaf": env.file_identity(eaf) if eaf else None,
                  "can": env.file_identity(can) if can else None,
                  "event_fps": p.event_fps, "maps": json_maps}
        videos = sorted(glob.glob(os.path.join(folder, p.video_glob)))
        if not videos:
            msg = f"no video matching {p.video_glob!r} in {folder}"
            log.warning("source %s: %s", env.name, msg)
            return [C.error_clip(source=env.name, session=sid, split=split, message=msg,
                                 base_meta=base, identity_parts=ident, label_parts=labels)]
        if len(videos) > 1:
            log.warning("source %s: session %s has %d videos; using %s", env.name, sid, len(videos), videos[0])
        return list_video(env, sid, split, videos[0], ts_file, base, ident, labels,
                          clip_seconds=p.clip_seconds, sample_fps=p.sample_fps, window=p.window)


def cached_probe(env: SourceEnv, path: str) -> tuple[V.Probe, str]:
    """Probe a video once per content identity (env.cache); returns (probe, identity)."""
    ident = env.file_identity(path)
    key = f"video_probe:v1:{ident}"
    hit = env.cache.get(key) if env.cache is not None else None
    if hit is not None:
        pr = V.Probe.from_json(hit)
        return V.Probe(**{**pr.__dict__, "path": path}), ident
    pr = V.probe(path)
    if env.cache is not None:
        env.cache[key] = pr.to_json()
    return pr, ident


def list_video(env: SourceEnv, sid: str, split: str, path: str, ts_file: str | None,
               base: ClipMeta, ident: Mapping[str, Any], labels: Mapping[str, Any] | None, *,
               clip_seconds: float, sample_fps: float, window: int) -> list[Clip]:
    """Probe, sample and cut one video into clips (errors -> one error clip)."""
    try:
        V.check_file(path)
        pr, vid = cached_probe(env, path)
        ts = V.timeline_ms(pr, ts_file)
    except SourceError as exc:
        log.warning("source %s: %s", env.name, exc)
        return [C.error_clip(source=env.name, session=sid, split=split, message=str(exc),
                             base_meta=base.replace(video=path), identity_parts={**ident, "video": path},
                             label_parts=labels)]
    sampled = V.sample_indices(ts, sample_fps)
    meta = base.replace(video=path, source_fps=pr.fps, source_size=(pr.width, pr.height), n_frames=pr.n_frames,
                        declared_frames=pr.declared_frames, pts_step=pr.pts_step)
    return C.session_clips(source=env.name, session=sid, split=split, sampled=sampled,
                           sampled_ms=ts[sampled], clip_seconds=clip_seconds, sample_fps=sample_fps,
                           window=window, base_meta=meta, identity_parts={**ident, "video": vid}, label_parts=labels,
                           frame_pts=pr.frame_pts)


class HddSource:
    """Catalog kind ``hdd``."""

    kind = "hdd"
    Params = HddParams

    def __init__(self, params: HddParams, env: SourceEnv) -> None:
        if not params.root:
            raise CatalogError(env.name, "root", "missing", "set `root:` to the HDD release folder")
        root = params.root if os.path.isabs(params.root) else os.path.join(env.catalog_dir, params.root)
        self.reader = ReleaseReader(params, env, self.kind, root)

    def clips(self) -> list[Clip]:
        return self.reader.clips()


SOURCE = HddSource
