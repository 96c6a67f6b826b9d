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
    every = sorted((s, c) for s in ("parse", "slowwrite") for c in ("a", "b", "c_test"))
    assert sorted(done) == every  # every artifact built exactly once, by one run or the other
    # the other run waited for it and reused it, or (started late on a busy machine) found it
    # fresh when it planned, so it was no task of its own; nothing else happened
    assert set(reused) <= set(done) and len(reused) == len(set(reused))
    assert len(done) + len(reused) == len(results)
    project = toy.project(catalog)
    assert project.status()["slowwrite"][FRESH] == 3
    for clip in ("a", "b", "c_test"):
        clip_dir = os.path.dirname(project.store.artifact_dir("slowwrite", clip, "x"))
        assert [n for n in os.listdir(clip_dir) if n.endswith(".lock")] == []
        np.testing.assert_array_equal(project.reader("slowwrite", clip).array("data")[:, 0], np.arange(10.0))


def _race(toy, start_run, catalog, n: int):
    """n processes run parse + slowwrite at once; -> every (stage, clip, status) they report."""
    procs = [start_run(toy, catalog, only=["parse", "slowwrite"], scheduler="sync", lock_wait_s=120)
             for _ in range(n)]
    per_process = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, out[-3000:] + err[-3000:]
        per_process.append(json.loads(out.strip().splitlines()[-1]))
    return per_process


def _built_once(per_process, n):
    every = {(s, c) for s in ("parse", "slowwrite") for c in ("a", "b", "c_test")}
    assert len(per_process) == n
    for results in per_process:
        # a process that started late on a busy machine finds some artifacts fresh when it plans:
        # they are no task of its own and it reports nothing for them; it never reports one twice
        pairs = [(s, c) for s, c, _ in results]
        assert set(pairs) <= every and len(pairs) == len(set(pairs))
    results = [r for rs in per_process for r in rs]
    assert {st for _, _, st in results} <= {"done", "reused"}
    done = [(s, c) for s, c, status in results if status == "done"]
    assert sorted(done) == sorted(every)  # every artifact built exactly once, by one process


@pytest.mark.slow
def test_many_processes_racing_build_each_artifact_once_local(toy, start_run):
    catalog = toy.catalog(slowwrite={"params": {"seconds": 0.5}})
    _built_once(_race(toy, start_run, catalog, 6), 6)
    project = toy.project(catalog)
    for stage in ("parse", "slowwrite"):
        assert project.status()[stage][FRESH] == 3
        for clip in ("a", "b", "c_test"):
            clip_dir = os.path.dirname(project.store.artifact_dir(stage, clip, "x"))
            assert [n for n in os.listdir(clip_dir) if ".lock" in n] == []  # no lock, no temp left


def test_a_lock_whose_heartbeat_stopped_is_broken_and_an_unreadable_one_is_held(toy):
    import socket
    import time

    from pipeline import store as ST

    project = toy.project()
    store = project.store
    node = project.current_node("parse", "a")
    path = store.artifact_dir("parse", "a", node.fingerprint) + ST.LOCK_SUFFIX
    os.makedirs(os.path.dirname(path), exist_ok=True)
    # a host that died: its process cannot be checked, its heartbeat is old
    dead = {"host": "gone-" + socket.gethostname(), "pid": 1, "token": "t0", "time": time.time() - 2 * ST.LOCK_TIMEOUT_S}
    with open(path, "w") as f:
        json.dump(dead, f)
    lock = store.acquire("parse", "a", node.fingerprint, wait_s=5)
    assert lock is not None and json.load(open(path))["token"] == lock.token["token"]
    lock.release()
    assert not os.path.exists(path)
    # the same host's live lock with a fresh heartbeat is held
    alive = {**dead, "host": "gone-" + socket.gethostname(), "time": time.time()}
    with open(path, "w") as f:
        json.dump(alive, f)
    with pytest.raises(Exception, match="being built by host"):
        store.acquire("parse", "a", node.fingerprint, wait_s=0.5, poll_s=0.1)
    # a damaged (unreadable) lock is held, never a crash ...
    with open(path, "w") as f:
        f.write("{not json")
    with pytest.raises(Exception, match="being built"):
        store.acquire("parse", "a", node.fingerprint, wait_s=0.5, poll_s=0.1)
    # ... until it is as old as a dead heartbeat
    old = time.time() - 2 * ST.LOCK_TIMEOUT_S
    os.utime(path, (old, old))
    lock = store.acquire("parse", "a", node.fingerprint, wait_s=5)
    assert lock is not None
    lock.release()


def test_the_owner_refreshes_its_heartbeat(toy, monkeypatch):
    import time

    from pipeline import store as ST

    monkeypatch.setattr(ST, "HEARTBEAT_S", 0.05)
    project = toy.project()
    node = project.current_node("parse", "a")
    lock = project.store.acquire("parse", "a", node.fingerprint, wait_s=5)
    first = json.load(open(lock.path))["time"]
    time.sleep(0.3)
    assert json.load(open(lock.path))["time"] > first
    lock.release()


def dead_pid() -> int:
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_run_removes_locks_a_dead_run_left_beside_committed_artifacts(toy):
    """Killed between its commit and its release, a run leaves a lock beside a fresh artifact;
    the next run removes it when the owner is gone, and keeps a live owner's."""
    import socket

    from pipeline import store as ST

    project = toy.project()
    assert project.run(only=["parse", "square"], scheduler="sync").ok
    here = socket.gethostname()
    locks = {}
    for clip, owner in (("a", {"host": here, "pid": dead_pid()}), ("b", {"host": here, "pid": os.getpid()}),
                        ("c_test", {"host": "elsewhere", "pid": 1})):
        node = project.current_node("square", clip)
        locks[clip] = project.store.artifact_dir("square", clip, node.fingerprint) + ST.LOCK_SUFFIX
        with open(locks[clip], "w") as f:
            json.dump({**owner, "token": clip, "time": time.time()}, f)
    report = toy.project().run(only=["parse", "square"], scheduler="sync")
    assert report.ok and report.results == []  # nothing to build ...
    assert not os.path.exists(locks["a"])  # ... and the dead owner's lock is gone
    assert os.path.exists(locks["b"]) and os.path.exists(locks["c_test"])  # live here / fresh heartbeat elsewhere
    assert toy.project().status()["square"][FRESH] == 3
