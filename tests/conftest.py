"""Shared test fixtures."""
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

# Under pytest-xdist every worker sees all the cores, and an in-process pipeline stage sizes its
# torch threads by them (pipeline.stage.task_threads): two workers training with 2 threads each on
# 2 cores did half the steps of two with 1 thread each (bench/bench_threads.py).  So each worker
# gets its share, through the variable the pipeline honours; its subprocesses inherit it.
_XDIST_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT") or 1)
if _XDIST_WORKERS > 1:
    from pipeline.stage import THREADS_ENV, usable_cpus
    os.environ.setdefault(THREADS_ENV, str(max(1, usable_cpus() // _XDIST_WORKERS)))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def s3(monkeypatch):
    """A moto S3 server on loopback with the bucket `droid`; yields its endpoint URL."""
    port = free_port()
    proc = subprocess.Popen([str(Path(sys.executable).parent / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    import boto3
    deadline = time.monotonic() + 30
    while True:
        try:
            boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="droid")
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    yield endpoint
    proc.kill()
    proc.wait()
