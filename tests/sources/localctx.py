"""Test helper: a minimal local ArtifactWriter/Reader and SourceEnv for stage unit tests.

Only used where a test calls a stage function directly; the end-to-end test
goes through pipeline.api.Project.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os

import pyarrow.parquet as pq
import zarr

from pipeline.source import SourceEnv
from pipeline.stage import StageContext


class LocalWriter:
    def __init__(self, root: str):
        self.root = root
        os.makedirs(root, exist_ok=True)
        self.group = zarr.open_group(os.path.join(root, "data.zarr"), mode="w")

    def write_table(self, name, table, schema=None):
        pq.write_table(table, os.path.join(self.root, f"{name}.parquet"))

    def create_array(self, name, shape, dtype, chunks, fill_value=0, attrs=None):
        from pipeline.store import zarr_compressor  # same codec as the real store

        return self.group.create_array(name=name, shape=tuple(shape), dtype=dtype, chunks=tuple(chunks),
                                       fill_value=fill_value, compressors=zarr_compressor())

    def write_array(self, name, data, chunks=None, attrs=None):
        arr = self.create_array(name, data.shape, data.dtype, chunks or data.shape)
        arr[...] = data

    def set_attrs(self, **attrs):
        self.group.attrs.update(json.loads(json.dumps(attrs)))

    def write_json(self, name, obj):
        with open(os.path.join(self.root, f"{name}.json"), "w") as fh:
            json.dump(obj, fh)


class LocalReader:
    def __init__(self, root: str):
        self.root = root
        self.group = zarr.open_group(os.path.join(root, "data.zarr"), mode="r")

    def table(self, name, columns=None):
        return pq.read_table(os.path.join(self.root, f"{name}.parquet"), columns=columns)

    def array(self, name):
        return self.group[name]

    def attrs(self):
        return dict(self.group.attrs)

    def exists(self, name):
        return os.path.exists(os.path.join(self.root, f"{name}.parquet")) or name in self.group


class ListLog(logging.Logger):
    """A logger that keeps its warnings for assertions."""

    def __init__(self):
        super().__init__("test.stage")
        self.warnings: list[str] = []

    def warning(self, msg, *args, **kw):
        self.warnings.append(msg % args if args else msg)


def run_stage(stage, clip, params, out_dir):
    """Run stage.run on one clip; returns (summary, reader, warnings)."""
    log = ListLog()
    ctx = StageContext(stage=stage.name, fingerprint="test", params=params, backend=None, device="cpu",
                       inputs={}, out=LocalWriter(out_dir), scratch=str(out_dir) + ".scratch", clip=clip, log=log)
    summary = stage.run(ctx)
    return summary, LocalReader(out_dir), log.warnings


def file_identity(path: str) -> str:
    st = os.stat(path)
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        h.update(fh.read())
    return f"{h.hexdigest()}:{st.st_size}"


def make_env(workdir, catalog_dir, name="src", cache=None):
    return SourceEnv(name=name, workdir=str(workdir), file_identity=file_identity,
                     cache={} if cache is None else cache, catalog_dir=str(catalog_dir))
