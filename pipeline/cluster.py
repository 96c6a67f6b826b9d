"""Connecting to Dask: a local cluster sized to the machine, or an existing scheduler.

``local`` (default) starts a ``LocalCluster`` with one single-threaded worker
process per core (stages release the GIL poorly, processes scale), and gives
each worker a ``GPU`` resource when the project's ``gpu_available()`` hook says
this machine has one.  ``tcp://host:port`` (or
any scheduler address) connects to a running cluster, e.g. one started with
dask-jobqueue on SLURM.  Tasks that need a GPU fail fast if no worker
advertises one, instead of waiting forever.
"""
from __future__ import annotations

import contextlib
from typing import Callable, Iterator

from pipeline.errors import PipelineError
from pipeline.stage import usable_cpus

LOCAL_START_ATTEMPTS = 3


@contextlib.contextmanager
def connect(scheduler: str, workers: int | None = None, needs_gpu: bool = False,
            gpu_available: Callable[[], bool] | None = None) -> Iterator["object"]:
    from distributed import Client, LocalCluster

    if scheduler == "local":
        n = workers or usable_cpus()
        resources = {"GPU": 1} if gpu_available is not None and gpu_available() else None
        cluster = None
        for attempt in range(LOCAL_START_ATTEMPTS):
            try:  # a worker process that dies while the cluster starts fails the whole start: retry
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                                       resources=resources, silence_logs=40)
                break
            except RuntimeError as exc:
                failure = exc
        if cluster is None:
            raise PipelineError(f"the local Dask cluster failed to start {LOCAL_START_ATTEMPTS} times: {failure}")
        with cluster, Client(cluster) as client:
            _check_gpu(client, needs_gpu)
            yield client
        return
    if "://" not in scheduler:
        raise PipelineError(f"--scheduler {scheduler!r}: expected sync, local or a scheduler address like tcp://host:8786")
    try:
        client = Client(scheduler, timeout="20s")
    except OSError as exc:
        raise PipelineError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    try:
        _check_gpu(client, needs_gpu)
        yield client
    finally:
        client.close()


def _check_gpu(client, needs_gpu: bool) -> None:
    if not needs_gpu:
        return
    workers = client.scheduler_info().get("workers", {})
    if not any((w.get("resources") or {}).get("GPU") for w in workers.values()):
        raise PipelineError("the catalog puts a stage on device cuda, but no Dask worker advertises a GPU; "
                            "start GPU workers with `dask worker ... --resources GPU=1` or set device: cpu")

