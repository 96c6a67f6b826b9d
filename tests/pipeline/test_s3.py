"""The store on S3: a moto S3 server on loopback (the `s3` fixture, tests/conftest.py), a real boto/s3fs
client, the whole toy pipeline."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline.errors import ArtifactMissingError
from pipeline.plan import FRESH

pytestmark = pytest.mark.slow


def test_pipeline_on_s3_store(toy, s3):
    catalog = toy.catalog()
    catalog["store"] = "s3://droid/cache"
    catalog["store_options"] = {"endpoint_url": s3}
    project = toy.project(catalog)
    report = project.run(only=["parse", "square", "total", "report", "boom"], scheduler="sync")
    assert report.ok, report.failures
    status = toy.project(catalog).status()
    assert status["report"][FRESH] == 3 and status["boom"][FRESH] == 3
    assert toy.project(catalog).plan(only=["parse", "square", "total", "report"]).tasks == []
    np.testing.assert_array_equal(project.reader("square", "a").array("squares")[:], [1.0, 4.0, 9.0])
    assert project.reader("report", "b").table("report").column("clip_id").to_pylist() == ["b"]
    assert project.reader("square", "a").attrs()["count"] == 3
    # the objects really are in the bucket, manifest last
    import boto3
    keys = [o["Key"] for o in boto3.client("s3", endpoint_url=s3).list_objects_v2(Bucket="droid")["Contents"]]
    assert any(k.endswith("square/a/" + project.current_node("square", "a").fingerprint + "/_manifest.json") for k in keys)
    # a change is seen, explained and rebuilt; gc removes the old artifacts
    changed = toy.catalog(square={"params": {"offset": 1.0}})
    changed.update(store=catalog["store"], store_options=catalog["store_options"])
    p2 = toy.project(changed)
    assert any("offset" in line for line in p2.explain("square", "a"))
    assert p2.run(only=["parse", "square"], scheduler="sync").ok
    assert len(p2.gc()) >= 3
    with pytest.raises(ArtifactMissingError):
        p2.store.reader("square", "a", project.current_node("square", "a").fingerprint)


def test_many_processes_racing_on_s3_build_each_artifact_once(toy, s3, start_run):
    """Conditional PUT (If-None-Match: *) makes the lock exclusive on an object store."""
    from tests.pipeline.test_crash_and_concurrency import _built_once, _race

    catalog = toy.catalog(slowwrite={"params": {"seconds": 0.5}})
    catalog["store"] = "s3://droid/race"
    catalog["store_options"] = {"endpoint_url": s3}
    _built_once(_race(toy, start_run, catalog, 5), 5)
    project = toy.project(catalog)
    assert project.status()["slowwrite"][FRESH] == 3
    assert [p for p in project.store.fs.find("droid/race") if p.endswith(".lock")] == []


def test_forced_rebuild_on_s3_replaces_only_when_complete(toy, s3, monkeypatch):
    catalog = toy.catalog()
    catalog["store"] = "s3://droid/force"
    catalog["store_options"] = {"endpoint_url": s3}
    project = toy.project(catalog)
    assert project.run(only=["parse", "square"], scheduler="sync").ok
    created = project.reader("square", "a").manifest["created"]
    monkeypatch.setenv("TOY_SQUARE_FAILS", "1")
    assert not project.run(only=["square"], force=["square"], scheduler="sync").ok
    monkeypatch.delenv("TOY_SQUARE_FAILS")
    assert toy.project(catalog).status()["square"][FRESH] == 3
    assert project.reader("square", "a").manifest["created"] == created
    assert project.run(only=["square"], force=["square"], scheduler="sync").ok
    reader = project.reader("square", "a")
    assert reader.manifest["created"] > created
    np.testing.assert_array_equal(reader.array("squares")[:], [1.0, 4.0, 9.0])
    assert [p for p in project.store.fs.find("droid/force") if "/." in p] == []  # no staging left


def test_status_on_s3_lists_the_index_not_the_chunks(toy, s3, monkeypatch):
    """List requests of `status` do not grow with the number of objects inside artifacts."""
    import s3fs

    catalog = toy.catalog()
    catalog["store"] = "s3://droid/index"
    catalog["store_options"] = {"endpoint_url": s3}
    project = toy.project(catalog)
    assert project.run(only=["parse", "square", "slowwrite"], scheduler="sync").ok
    calls = []
    real = s3fs.S3FileSystem._call_s3

    async def counting(self, method, *args, **kwargs):
        calls.append(getattr(method, "__name__", str(method)))
        return await real(self, method, *args, **kwargs)

    monkeypatch.setattr(s3fs.S3FileSystem, "_call_s3", counting)

    def lists_for_status():
        calls.clear()
        fresh = toy.project(catalog)
        fresh.store.fs.invalidate_cache()
        status = fresh.status()
        return sum("list" in c for c in calls), status

    before, status = lists_for_status()
    assert status["slowwrite"][FRESH] == 3 and status["square"][FRESH] == 3
    # 1,100 more objects inside one artifact (a big Zarr array's chunks): more than one S3 list
    # page (1,000 keys), so listing the artifact would cost more requests, not only longer ones
    store = project.store
    art = store.artifact_dir("slowwrite", "a", project.current_node("slowwrite", "a").fingerprint)
    store.fs.pipe({f"{art}/data.zarr/extra/c/{i}": b"x" for i in range(1100)})
    after, status = lists_for_status()
    assert status["slowwrite"][FRESH] == 3
    assert after == before, (before, after)
    # gc and a cleared artifact keep the index right
    store.clear("slowwrite", "a", project.current_node("slowwrite", "a").fingerprint)
    assert toy.project(catalog).status()["slowwrite"][FRESH] == 2


def test_a_run_on_s3_removes_a_dead_runs_lock_beside_a_committed_artifact(toy, s3):
    import json
    import socket

    from pipeline import store as ST

    catalog = toy.catalog()
    catalog["store"] = "s3://droid/deadlock"
    catalog["store_options"] = {"endpoint_url": s3}
    project = toy.project(catalog)
    assert project.run(only=["parse"], scheduler="sync").ok
    store = project.store
    assert not any(k.endswith(".lock") for k in store.fs.find(store.path("parse")))  # released and unindexed
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    fp = project.current_node("parse", "a").fingerprint
    lock = store.artifact_dir("parse", "a", fp) + ST.LOCK_SUFFIX
    store.fs.pipe_file(lock, json.dumps({"host": socket.gethostname(), "pid": child.pid, "token": "x",
                                         "time": time.time()}).encode())
    store.index("parse", "a", fp, "lock")
    assert toy.project(catalog).run(only=["parse"], scheduler="sync").results == []
    store.fs.invalidate_cache()
    assert not any(k.endswith(".lock") for k in store.fs.find(store.path("parse")))
    assert toy.project(catalog).status()["parse"][FRESH] == 3
