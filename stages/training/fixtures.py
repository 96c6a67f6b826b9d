"""Store-backed artifacts and fabricated inputs, for tests and benchmarks.

`DirArtifact` is one artifact of the real store (pipeline/store.py) at a given
directory, written through the store's Writer and read through its Reader, so
the window loader, the train and the score stage are exercised on exactly what
the orchestration writes (schema metadata, Zarr layout, manifest).  It pickles
as its path, like the real readers must.

`fabricate_clip` writes frames/graphs/labels artifacts whose content encodes
where it came from (pixel value = sampled index, track id = 1000 * frame +
slot), so a test can check which frames and nodes a window holds.
"""
from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from pipeline.store import Store

from schemas import frames as FR
from schemas import graphs as GR
from schemas import labels as LB
from schemas.labelspace import STUFF_CLASSES, THING_INDEX


class DirArtifact:
    """One artifact of the real store (pipeline.store) whose directory is exactly ``path``: tests
    write it through the store's Writer (schema metadata, Zarr layout, manifest, the checks the
    orchestration applies) and read it back through the store's Reader.  Reading commits what
    has been written so far; writing again re-commits.  Files put straight into
    ``local_path(name)`` (a checkpoint saved by a test) are listed at commit too.

    The store root and the (stage, clip, fingerprint) of the store's layout are the last three
    folders of ``path``; ``stage`` and ``clip_id`` are what messages name.
    """

    def __init__(self, path: str, stage: str = "?", clip_id: str = "?", fingerprint: str = "fixture",
                 schema_version: str = "1"):
        self.path, self.stage, self.clip_id, self.fingerprint = str(path), stage, clip_id, fingerprint
        os.makedirs(self.path, exist_ok=True)
        parts = os.path.abspath(self.path).split(os.sep)
        self._root, self._key = os.sep.join(parts[:-3]) or os.sep, tuple(parts[-3:])
        self._store = Store(self._root)
        self._schema_version = schema_version
        self._writer = self._reader = None
        if self._store.manifest(*self._key) is not None:  # an artifact committed before: read it
            self._reader = self._store.reader(*self._key)
        else:
            self._writer = self._store.writer(*self._key, schema_version)

    # ---- writer (the store's) ---------------------------------------------------------
    def _write(self, method: str, *args, **kwargs):
        if self._writer is None:  # writing over a committed artifact: build it again from scratch
            self._store.clear(*self._key)
            self._writer = self._store.writer(*self._key, self._schema_version)
        self._reader = None
        return getattr(self._writer, method)(*args, **kwargs)

    def write_table(self, name, table, schema=None):
        return self._write("write_table", name, table, schema)

    def write_array(self, name, data, chunks=None, attrs=None):
        return self._write("write_array", name, data, chunks, attrs)

    def create_array(self, name, shape, dtype, chunks, fill_value=0, attrs=None):
        return self._write("create_array", name, shape, dtype, chunks, fill_value, attrs)

    def set_attrs(self, **attrs):
        return self._write("set_attrs", **attrs)

    def write_json(self, name, obj):
        return self._write("write_json", name, obj)

    def write_bytes(self, name, data):
        return self._write("write_bytes", name, data)

    def write_file(self, name, local_path):
        return self._write("write_file", name, local_path)

    # ---- reader (the store's, over what is committed) ----------------------------------
    def _read(self):
        if self._reader is None:
            files, arrays = self._writer.describe()
            for name in os.listdir(self.path):  # files a test put there directly
                full = os.path.join(self.path, name)
                if os.path.isfile(full) and not name.startswith("_") and name not in files:
                    files[name] = {"bytes": os.path.getsize(full)}
            self._writer.commit({"stage": self.stage, "clip_id": self.clip_id, "fingerprint": self.fingerprint,
                                 "files": files, "arrays": arrays, "zarr_group": self._writer.has_zarr_group})
            self._reader = self._store.reader(*self._key)
        return self._reader

    @property
    def manifest(self) -> dict:
        return self._read().manifest

    def table(self, name: str, columns: Sequence[str] | None = None):
        return self._read().table(name, columns)

    def array(self, name: str):
        try:
            return self._read().array(name)
        except (KeyError, FileNotFoundError) as exc:
            raise KeyError(f"{self.stage}/{self.clip_id}: no array {name!r}") from exc

    def attrs(self):
        return self._read().attrs()

    def json(self, name: str) -> Any:
        return self._read().json(name)

    def open(self, name: str):
        return self._read().open(name)

    def exists(self, name: str) -> bool:
        return self._read().exists(name)

    def local_path(self, name: str) -> str:
        return os.path.join(self.path, name)  # writable before commit: fixtures save checkpoints here

    def __reduce__(self):  # DataLoader workers: reopen the committed artifact (read-only)
        self._read()
        return (DirArtifact, (self.path, self.stage, self.clip_id, self.fingerprint))


TRUTH_OBJECT_BASE = 100   # fabricate_clip(truth=True): node slot j is object TRUTH_OBJECT_BASE + j
TRUTH_SOURCE_SCALE = 2    # ... and the source video is this many times the model size


def fabricate_clip(root: str, clip_id: str, n_frames: int = 40, size: int = 224, top_k: int = 4,
                   split: str = "train", T: int = LB.WINDOW_LENGTH, seed: int = 0, truth: bool = False):
    """Write frames, graphs and labels artifacts of one fake clip under `root`.

    Returns (frames, graphs, labels) DirArtifacts.  Content:
      RGB_MODEL[f] = f % 256 everywhere; node slot j of frame f: track id
      1000*f + j for j >= 1 (ego slot 0 = EGO_TRACK_ID), the last slot empty on
      odd frames, class car on odd slots and person on even ones; boxes derived from j;
      labels alternate by window (Stop causes cycle congestion, crossing pedestrian, sign).
    With ``truth`` also what SynthHDD clips carry for counterfactual supervision: objects
    (slot j = object TRUTH_OBJECT_BASE + j in every frame, its node box), source size =
    TRUTH_SOURCE_SCALE x model size, window end frames (10 x end idx) and a labels
    counterfactual table: for every Stop window, the objects of slots 1 .. top_k - 1 at the
    window's last frame in source px, slot 1 causal and the others not (the last slot, empty on
    odd frames, has no truth).
    """
    rng = np.random.default_rng(seed)
    n = top_k + 1
    S = len(STUFF_CLASSES)
    frames = DirArtifact(os.path.join(root, "frames", clip_id), "frames", clip_id)
    graphs = DirArtifact(os.path.join(root, "graphs", clip_id), "graphs", clip_id)
    labels = DirArtifact(os.path.join(root, "labels", clip_id), "labels", clip_id)

    rgb = np.broadcast_to((np.arange(n_frames) % 256).astype(np.uint8)[:, None, None, None],
                          (n_frames, size, size, 3))
    frames.write_array(FR.RGB_MODEL, np.ascontiguousarray(rgb), chunks=(FR.WINDOW_CHUNK, size, size, 3))

    f_idx = np.arange(n_frames)[:, None]
    slot = np.arange(n)[None, :]
    track = (1000 * f_idx + slot).astype(np.int64)
    track[:, 0] = GR.EGO_TRACK_ID
    valid = np.ones((n_frames, n), np.uint8)
    track[1::2, -1] = GR.EMPTY_TRACK_ID
    valid[1::2, -1] = 0
    box = np.zeros((n_frames, n, 4), np.float32)
    box[:, 0] = (0, 0, size, size)
    for j in range(1, n):
        box[:, j] = (10 * j, 5 * j, 10 * j + 30, 5 * j + 40)
    box[:, 1:, 0] += f_idx  # boxes drift with the frame so frames are distinguishable
    adj = (rng.random((n_frames, n, n)) < 0.5).astype(np.uint8)
    stuff_mask = (rng.random((n_frames, S, GR.MASK_SIZE, GR.MASK_SIZE)) < 0.3).astype(np.uint8)
    stuff_adj = (rng.random((n_frames, S)) < 0.5).astype(np.uint8)
    graphs.write_array(GR.NODE_TRACK_ID, track)
    graphs.write_array(GR.NODE_VALID, valid)
    graphs.write_array(GR.NODE_BOX, box)
    node_class = np.where(slot % 2 == 1, THING_INDEX["car"], THING_INDEX["person"]).astype(np.int8)
    node_class = np.where(valid.astype(bool) & (slot > 0), node_class, -1).astype(np.int8)
    graphs.write_array(GR.NODE_CLASS, node_class)
    graphs.write_array(GR.NODE_POS, np.broadcast_to(np.arange(n, dtype=np.float32)[None, :, None],
                                                    (n_frames, n, 3)).copy())
    graphs.write_array(GR.THING_ADJ, adj)
    graphs.write_array(GR.STUFF_MASK, stuff_mask)
    graphs.write_array(GR.STUFF_ADJ, stuff_adj)
    graphs.set_attrs(**{GR.ATTR_TOP_K: top_k, GR.ATTR_MODEL_SIZE: [size, size]})
    if truth:
        obj = np.where(valid.astype(bool) & (slot > 0), TRUTH_OBJECT_BASE + slot, GR.EMPTY_TRACK_ID).astype(np.int64)
        graphs.write_array(GR.NODE_OBJECT_ID, obj)
        graphs.write_array(GR.OBJECT_ID, obj[:, 1:])
        graphs.write_array(GR.OBJECT_BOX, box[:, 1:])
        frames.set_attrs(**{FR.ATTR_SOURCE_SIZE: [TRUTH_SOURCE_SCALE * size] * 2, FR.ATTR_MODEL_SIZE: [size, size]})

    ends = np.arange(T - 1, n_frames)
    windows = pa.table({
        LB.COL_SESSION: [clip_id.split("_")[0]] * len(ends),
        LB.COL_CLIP_ID: [clip_id] * len(ends),
        LB.COL_WINDOW_END_IDX: ends.astype(np.int32),
        LB.COL_INTENTION: (ends % 12).astype(np.int8),
        LB.COL_RESPONSE: (ends % 2).astype(np.int8),
        LB.COL_SPLIT: [split] * len(ends),
        # Stop windows cycle through an object cause of each kind and a sign; Go has none
        LB.COL_CAUSE: [("congestion", "crossing pedestrian", "sign")[(e // 2) % 3] if e % 2 else "none" for e in ends],
    })
    if truth:
        windows = windows.append_column(LB.COL_WINDOW_END_FRAME, pa.array(10 * ends.astype(np.int64)))
        rows = [(10 * int(e), TRUTH_OBJECT_BASE + j, *(TRUTH_SOURCE_SCALE * box[e, j]), j == 1)
                for e in ends if e % 2 == LB.RESPONSE_STOP for j in range(1, top_k)]
        cols = list(zip(*rows))
        labels.write_table(LB.COUNTERFACTUAL_TABLE, pa.table({
            LB.COL_WINDOW_END_FRAME: pa.array(cols[0], pa.int64()), LB.COL_INSTANCE_ID: pa.array(cols[1], pa.int64()),
            LB.COL_CLASS: ["car"] * len(rows), **{c: pa.array(cols[2 + i], pa.float32()) for i, c in enumerate(LB.BOX)},
            LB.COL_CAUSAL: pa.array(cols[6], pa.bool_())}))
    labels.write_table(LB.WINDOWS_TABLE, windows)
    return frames, graphs, labels
