"""Directory-backed artifacts and fabricated inputs, for tests and benchmarks.

`DirArtifact` implements the ArtifactReader/ArtifactWriter protocols of
pipeline/stage.py on a plain local directory (Parquet tables as
`<name>.parquet`, Zarr arrays as `<name>.zarr`, attrs in `attrs.json`), so the
window loader and the train stage can be exercised on real files before (or
without) the orchestration's store.  It pickles as its path, like the real
readers must.

`fabricate_clip` writes frames/graphs/labels artifacts whose content encodes
where it came from (pixel value = sampled index, track id = 1000 * frame +
slot), so a test can check which frames and nodes a window holds.
"""
from __future__ import annotations

import json
import os
import shutil
from typing import Any, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from schemas import frames as FS
from schemas import graphs as GS
from schemas import labels as LS
from schemas.labelspace import STUFF_CLASSES


class DirArtifact:
    """Reader and writer of one artifact stored in a local directory."""

    def __init__(self, path: str, stage: str = "?", clip_id: str = "?", fingerprint: str = "fixture"):
        self.path, self.stage, self.clip_id, self.fingerprint = str(path), stage, clip_id, fingerprint
        self.manifest: dict = {}
        os.makedirs(self.path, exist_ok=True)

    def _p(self, name: str) -> str:
        return os.path.join(self.path, name)

    # reader
    def table(self, name: str, columns: Sequence[str] | None = None):
        return pq.read_table(self._p(f"{name}.parquet"), columns=list(columns) if columns else None)

    def array(self, name: str):
        path = self._p(f"{name}.zarr")
        if not os.path.exists(path):
            raise KeyError(f"{self.stage}/{self.clip_id}: no array {name!r}")
        return zarr.open_array(path, mode="r")

    def attrs(self):
        path = self._p("attrs.json")
        return json.load(open(path)) if os.path.exists(path) else {}

    def json(self, name: str) -> Any:
        with open(self._p(name)) as f:
            return json.load(f)

    def open(self, name: str):
        return open(self._p(name), "rb")

    def local_path(self, name: str) -> str:
        return self._p(name)

    def exists(self, name: str) -> bool:
        return any(os.path.exists(self._p(n)) for n in (name, f"{name}.parquet", f"{name}.zarr"))

    # writer
    def write_table(self, name: str, table, schema=None) -> None:
        if schema is not None:
            table = table.cast(schema)
        pq.write_table(table, self._p(f"{name}.parquet"))

    def write_array(self, name: str, data, chunks=None, attrs=None) -> None:
        arr = zarr.create_array(self._p(f"{name}.zarr"), data=np.asarray(data), chunks=chunks or "auto",
                                overwrite=True)
        if attrs:
            arr.attrs.update(dict(attrs))

    def create_array(self, name, shape, dtype, chunks, fill_value=0, attrs=None):
        arr = zarr.create_array(self._p(f"{name}.zarr"), shape=shape, dtype=dtype, chunks=chunks,
                                fill_value=fill_value, overwrite=True)
        if attrs:
            arr.attrs.update(dict(attrs))
        return arr

    def set_attrs(self, **attrs) -> None:
        merged = {**self.attrs(), **attrs}
        with open(self._p("attrs.json"), "w") as f:
            json.dump(merged, f)

    def write_json(self, name: str, obj) -> None:
        with open(self._p(name), "w") as f:
            json.dump(obj, f)

    def write_bytes(self, name: str, data: bytes) -> None:
        with open(self._p(name), "wb") as f:
            f.write(data)

    def write_file(self, name: str, local_path: str) -> None:
        shutil.copyfile(local_path, self._p(name))

    def __reduce__(self):
        return (DirArtifact, (self.path, self.stage, self.clip_id, self.fingerprint))


def fabricate_clip(root: str, clip_id: str, n_frames: int = 40, size: int = 224, top_k: int = 4,
                   split: str = "train", T: int = LS.WINDOW_LENGTH, seed: int = 0):
    """Write frames, graphs and labels artifacts of one fake clip under `root`.

    Returns (frames, graphs, labels) DirArtifacts.  Content:
      RGB_MODEL[f] = f % 256 everywhere; node slot j of frame f: track id
      1000*f + j for j >= 1 (ego slot 0 = EGO_TRACK_ID), the last slot empty on
      odd frames; boxes derived from j; labels alternate by window.
    """
    rng = np.random.default_rng(seed)
    n = top_k + 1
    S = len(STUFF_CLASSES)
    frames = DirArtifact(os.path.join(root, "frames", clip_id), "frames", clip_id)
    graphs = DirArtifact(os.path.join(root, "graphs", clip_id), "graphs", clip_id)
    labels = DirArtifact(os.path.join(root, "labels", clip_id), "labels", clip_id)

    rgb = np.broadcast_to((np.arange(n_frames) % 256).astype(np.uint8)[:, None, None, None],
                          (n_frames, size, size, 3))
    frames.write_array(FS.RGB_MODEL, np.ascontiguousarray(rgb), chunks=(FS.WINDOW_CHUNK, size, size, 3))

    f_idx = np.arange(n_frames)[:, None]
    slot = np.arange(n)[None, :]
    track = (1000 * f_idx + slot).astype(np.int64)
    track[:, 0] = GS.EGO_TRACK_ID
    valid = np.ones((n_frames, n), np.uint8)
    track[1::2, -1] = GS.EMPTY_TRACK_ID
    valid[1::2, -1] = 0
    box = np.zeros((n_frames, n, 4), np.float32)
    box[:, 0] = (0, 0, size, size)
    for j in range(1, n):
        box[:, j] = (10 * j, 5 * j, 10 * j + 30, 5 * j + 40)
    box[:, 1:, 0] += f_idx  # boxes drift with the frame so frames are distinguishable
    adj = (rng.random((n_frames, n, n)) < 0.5).astype(np.uint8)
    stuff_mask = (rng.random((n_frames, S, GS.MASK_SIZE, GS.MASK_SIZE)) < 0.3).astype(np.uint8)
    stuff_adj = (rng.random((n_frames, S)) < 0.5).astype(np.uint8)
    graphs.write_array(GS.NODE_TRACK_ID, track)
    graphs.write_array(GS.NODE_VALID, valid)
    graphs.write_array(GS.NODE_BOX, box)
    graphs.write_array(GS.NODE_POS, np.broadcast_to(np.arange(n, dtype=np.float32)[None, :, None],
                                                    (n_frames, n, 3)).copy())
    graphs.write_array(GS.THING_ADJ, adj)
    graphs.write_array(GS.STUFF_MASK, stuff_mask)
    graphs.write_array(GS.STUFF_ADJ, stuff_adj)
    graphs.set_attrs(**{GS.ATTR_TOP_K: top_k, GS.ATTR_MODEL_SIZE: [size, size]})

    ends = np.arange(T - 1, n_frames)
    windows = pa.table({
        LS.COL_SESSION: [clip_id.split("_")[0]] * len(ends),
        LS.COL_CLIP_ID: [clip_id] * len(ends),
        LS.COL_WINDOW_END_IDX: ends.astype(np.int32),
        LS.COL_INTENTION: (ends % 12).astype(np.int8),
        LS.COL_RESPONSE: (ends % 2).astype(np.int8),
        LS.COL_SPLIT: [split] * len(ends),
    })
    labels.write_table(LS.WINDOWS_TABLE, windows)
    return frames, graphs, labels
