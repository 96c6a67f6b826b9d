"""Crash safety (kill -9 mid-write) and two concurrent runs on one store."""
from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

from pipeline.errors import ArtifactMissingError
from pipeline.plan import FRESH


def wait_for(predicate, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_kill_9_while_writing_leaves_no_visible_artifact_and_rerun_completes(toy, start_run):
    markers = toy.root / "markers"
    markers.mkdir()
    catalog = toy.catalog(slowwrite={"params": {"seconds": 8.0, "marker_dir": str(markers)}})
    project = toy.project(catalog)
    project.run(only=["parse"], scheduler="sync")
    proc = start_run(toy, catalog, only=["slowwrite"], scheduler="sync", clips="a")
    assert wait_for(lambda: (markers / "a.started").exists()), proc.communicate()
    time.sleep(1.0)  # some chunks written, manifest not yet
    node = project.current_node("slowwrite", "a")
    artifact_dir = project.store.artifact_dir("slowwrite", "a", node.fingerprint)
    assert os.path.isdir(artifact_dir)  # data is there, half-written
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # no reader sees it: no manifest, status says missing
    with pytest.raises(ArtifactMissingError):
        project.reader("slowwrite", "a")
    assert project.status(clips="a")["slowwrite"]["missing"] == 1
    assert project.readers("slowwrite") == {}
    # the dead run's lock is recognised as stale; the rerun completes with correct data
    fast = toy.project(catalog)
    report = fast.run(only=["slowwrite"], scheduler="sync", clips="a", lock_wait_s=30)
    assert report.ok and len(report.executed) == 1
    data = fast.reader("slowwrite", "a").array("data")[:]
    np.testing.assert_array_equal(data[:, 0], np.arange(10.0))


def test_two_concurrent_runs_build_each_artifact_once(toy, start_run):
    catalog = toy.catalog(slowwrite={"params": {"seconds": 1.0}})
    first = start_run(toy, catalog, only=["parse", "slowwrite"], scheduler="sync")
    second = start_run(toy, catalog, only=["parse", "slowwrite"], scheduler="sync")
    out1, err1 = first.communicate(timeout=120)
    out2, err2 = second.communicate(timeout=120)
    assert first.returncode == 0, err1
    assert second.returncode == 0, err2
    results = json.loads(out1.strip().splitlines()[-1]) + json.loads(out2.strip().splitlines()[-1])
    done = [(s, c) for s, c, status in results if status == "done"]
    reused = [(s, c) for s, c, status in results if status == "reused"]
    assert sorted(done + reused) == sorted([(s, c) for s in ("parse", "slowwrite") for c in ("a", "b", "c_test")] * 2)
    assert len(done) == len(set(done)) == 6  # every artifact built exactly once
    project = toy.project(catalog)
    assert project.status()["slowwrite"][FRESH] == 3
    for clip in ("a", "b", "c_test"):
        clip_dir = os.path.dirname(project.store.artifact_dir("slowwrite", clip, "x"))
        assert [n for n in os.listdir(clip_dir) if n.endswith(".lock")] == []
        np.testing.assert_array_equal(project.reader("slowwrite", clip).array("data")[:, 0], np.arange(10.0))
