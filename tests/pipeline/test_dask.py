"""Real Dask: a `dask scheduler` and two `dask worker` processes on loopback."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.plan import FRESH
from tests.conftest import free_port

pytestmark = pytest.mark.slow
BIN = Path(sys.executable).parent


@pytest.fixture
def cluster(toy):
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ)
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    time.sleep(1.5)
    workers = []
    for i in range(2):
        workers.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--nthreads", "1", "--no-nanny",
                                         "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{i}"],
                                        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    from distributed import Client
    with Client(address, timeout="30s") as client:
        client.wait_for_workers(2, timeout=60)
    yield address, workers
    for p in workers + procs:
        if p.poll() is None:
            p.kill()
        p.wait()


def test_pipeline_runs_on_external_scheduler_and_survives_a_killed_worker(toy, cluster):
    address, workers = cluster
    for i in range(6):
        toy.write(f"x{i}.txt", " ".join(str(j) for j in range(i + 1)))
    catalog = toy.catalog(slowwrite={"params": {"seconds": 2.0}})
    project = toy.project(catalog)
    killed = []

    def on_result(result):
        # once the first slowwrite finishes, kill one worker while others are mid-write
        if result["stage"] == "slowwrite" and not killed:
            os.kill(workers[0].pid, signal.SIGKILL)
            killed.append(True)

    report = project.run(only=["parse", "square", "total", "report", "slowwrite"], scheduler=address,
                         on_result=on_result, lock_wait_s=60)
    assert killed
    assert report.ok, [(f["stage"], f["clip_id"], f["error"]["type"], f["error"]["message"][:300]) for f in report.failures]
    status = toy.project(catalog).status()
    for stage in ("parse", "square", "report", "slowwrite"):
        assert status[stage][FRESH] == 9
    for clip in ("a", "x5"):
        np.testing.assert_array_equal(project.reader("slowwrite", clip).array("data")[:, 0], np.arange(10.0))
    # task keys follow {stage}-{clip}-{fp[:12]}
    assert all(t.key == f"{t.stage}-{t.clip_id}-{t.fingerprint[:12]}" for t in project.plan().tasks)


def test_local_cluster_default(toy):
    project = toy.project()
    report = project.run(only=["parse", "square", "total", "report"], scheduler="local", workers=2)
    assert report.ok and len(report.executed) == 10
    assert report.dashboard and report.dashboard.startswith("http")


def _start_worker(address: str, name: str) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "dask"), "worker", address, "--nthreads", "1", "--no-nanny", "--host",
                             "127.0.0.1", "--no-dashboard", "--name", name], env=dict(os.environ),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_a_worker_running_stale_code_refuses_until_restarted(toy):
    """A long-lived worker keeps the stage modules it imported: after an edit it must refuse the
    task (nothing committed) instead of writing old-code output under the new fingerprint."""
    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    scheduler = subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [scheduler]
    try:
        time.sleep(1.5)
        procs.append(_start_worker(address, "w0"))
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
        only = ["parse", "square"]
        assert toy.project().run(only=only, scheduler=address).ok  # the worker imports square.py
        toy.edit_stage_source("square", "values ** 2 + ctx.params.offset", "values ** 2 + ctx.params.offset + 1.0")
        report = toy.project().run(only=only, scheduler=address)
        assert not report.ok and {f["stage"] for f in report.failures} == {"square"}
        error = report.failures[0]["error"]
        assert error["type"] == "StaleWorkerCode" and f"{toy.package}/square.py" in error["message"]
        assert "restart the workers" in error["message"]
        assert toy.project().status()["square"][FRESH] == 0  # nothing committed at the new fingerprint
        procs[1].kill()
        procs[1].wait()
        procs.append(_start_worker(address, "w1"))
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
        project = toy.project()
        assert project.run(only=only, scheduler=address).ok
        np.testing.assert_array_equal(project.reader("square", "a").array("squares")[:], [2.0, 5.0, 10.0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
