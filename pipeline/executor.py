"""Running planned tasks: in-process (`sync`) or on a dask.distributed cluster.

A task is picklable (`TaskSpec`) and returns a small result dict (its manifest
or failure record), never arrays.  Inside a task:

1. if an upstream task failed or was skipped, this one is skipped;
2. take the artifact lock (another run may be building it: wait, and reuse
   its artifact if it commits one);
3. clear leftovers of a killed attempt, run the stage, write the manifest last;
4. on an exception, write a failure record instead and return it; other
   clips go on.

Worker loss is handled by the scheduler, which reruns the task elsewhere
(``distributed.scheduler.allowed-failures``); a stage exception is not retried
(it would fail the same way).
"""
from __future__ import annotations

import importlib
import logging
import os
import platform
import shutil
import socket
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

from pipeline.catalog import StageConfig
from pipeline.fingerprint import stale_code
from pipeline.stage import ALL_CLIPS, Clip, Stage, StageContext, task_threads
from pipeline.store import Store

log = logging.getLogger("pipeline.executor")

DONE, REUSED, FAILED, SKIPPED = "done", "reused", "failed", "skipped"
# what the orchestration itself reads and writes with; a project adds its own in LIBRARIES
# (a mapping: name in the manifest -> distribution)
PIPELINE_LIBRARIES = {name: name for name in ("numpy", "pyarrow", "zarr", "dask", "distributed", "fsspec")}


@dataclass(frozen=True)
class TaskSpec:
    project_module: str
    stage: str
    clip_id: str
    fingerprint: str
    inputs: Mapping  # fingerprint inputs (for the manifest)
    upstream: tuple[tuple[str, str, str, bool], ...]  # (stage, clip_id, fingerprint, is_fan_in)
    stage_config: StageConfig
    store: Store
    clip: Clip | None
    clips: tuple[Clip, ...]
    scratch_root: str
    force: bool = False
    lock_wait_s: float = 3600.0
    show_progress: bool = False
    code_version: str = ""
    in_process: bool = False  # sync scheduler: the task may use every core
    code_modules: Mapping = field(default_factory=dict)  # source file -> digest (the manifest's)


_stage_cache: dict[tuple[str, str], Stage] = {}


def _stage(project_module: str, name: str) -> Stage:
    key = (project_module, name)
    if key not in _stage_cache:
        project = importlib.import_module(project_module)
        for s in project.stages():
            _stage_cache[(project_module, s.name)] = s
    return _stage_cache[key]


def execute_task(spec: TaskSpec, *upstream_results: Mapping) -> dict:
    base = {"stage": spec.stage, "clip_id": spec.clip_id, "fingerprint": spec.fingerprint}
    for r in upstream_results:
        if r and r.get("status") in (FAILED, SKIPPED):
            cause = r.get("cause") or f"{r['stage']}/{r['clip_id']}"
            return {**base, "status": SKIPPED, "cause": cause,
                    "error": {"type": "UpstreamFailed", "message": f"skipped: upstream {cause} failed"}}
    stale = stale_code(spec.code_modules)
    if stale:  # a long-lived worker still runs code imported before an edit: never commit its output
        return {**base, "status": FAILED, "error": {
            "type": "StaleWorkerCode", "traceback": "",
            "message": (f"worker {socket.gethostname()} (pid {os.getpid()}) runs other code than the client "
                        f"planned with: {', '.join(stale[:3])}{' ...' if len(stale) > 3 else ''} changed since "
                        f"it imported them; restart the workers (dask worker processes / SLURM jobs) and rerun")}}
    store = spec.store
    stage = _stage(spec.project_module, spec.stage)
    try:
        lock = store.acquire(spec.stage, spec.clip_id, spec.fingerprint, wait_s=spec.lock_wait_s)
    except Exception as exc:  # noqa: BLE001 - a lock we cannot take fails this task, not the run
        return {**base, "status": FAILED, "error": _error_record(exc)}
    if lock is None:  # another run committed it while we waited
        return {**base, "status": REUSED, "manifest": store.manifest(spec.stage, spec.clip_id, spec.fingerprint)}
    try:
        existing = store.manifest(spec.stage, spec.clip_id, spec.fingerprint)
        if existing is not None and not spec.force:
            return {**base, "status": REUSED, "manifest": existing}
        # --force over a committed artifact builds beside it and replaces it only once complete
        staging = (store.staging_dir(spec.stage, spec.clip_id, spec.fingerprint, lock.token["token"])
                   if existing is not None else None)
        if staging is None:
            store.clear(spec.stage, spec.clip_id, spec.fingerprint)  # leftovers of a killed attempt
        scratch = os.path.join(spec.scratch_root, spec.stage, spec.clip_id, spec.fingerprint)
        os.makedirs(scratch, exist_ok=True)
        started = time.time()
        writer = store.writer(spec.stage, spec.clip_id, spec.fingerprint, stage.schema_version, directory=staging)
        try:
            ctx = StageContext(
                stage=spec.stage, fingerprint=spec.fingerprint, params=spec.stage_config.params,
                backend=spec.stage_config.backend, device=spec.stage_config.device,
                inputs=_inputs(spec, stage), out=writer, scratch=scratch, clip=spec.clip, clips=spec.clips,
                log=logging.getLogger(f"stages.{spec.stage}"), show_progress=spec.show_progress,
                # a Dask worker runs one task per core; a fan-in task usually runs alone, so it gets them
                # all (or DROID_THREADS of them, where several jobs share the machine)
                threads=task_threads() if (spec.in_process or stage.fan_in) else 1,
                code_version=spec.code_version)
            summary = stage.run(ctx) or {}
        except BaseException as exc:  # noqa: BLE001 - recorded, then the run goes on
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                raise
            record = {**base, "status": FAILED, "error": _error_record(exc), "time": time.time(),
                      "host": socket.gethostname()}
            if staging is not None:  # the previous artifact stays as it was, readable and fresh
                if store.fs.exists(staging):
                    store.fs.rm(staging, recursive=True)
                return record
            store.clear(spec.stage, spec.clip_id, spec.fingerprint)
            store.write_failure(spec.stage, spec.clip_id, spec.fingerprint, record)
            return record
        files, arrays = writer.describe()
        manifest = {
            "stage": spec.stage, "clip_id": spec.clip_id, "fingerprint": spec.fingerprint,
            "inputs": dict(spec.inputs), "stage_version": stage.version, "params": spec.inputs.get("params"),
            "backend": spec.stage_config.backend, "device": spec.stage_config.device,
            "upstream": [list(u[:3]) for u in spec.upstream],
            "files": files, "arrays": arrays, "zarr_group": writer.has_zarr_group, "summary": _jsonable(summary),
            "timings": {"started": started, "seconds": round(time.time() - started, 3)},
            "created": time.time(), "libraries": _library_versions(spec.project_module), "host": socket.gethostname(),
            "python": platform.python_version(), "code_version": spec.code_version,
            "code_modules": dict(spec.code_modules),
        }
        writer.commit(manifest)
        if staging is not None:
            store.promote(staging, spec.stage, spec.clip_id, spec.fingerprint)
        shutil.rmtree(scratch, ignore_errors=True)
        return {**base, "status": DONE, "manifest": manifest}
    finally:
        lock.release()


def run_stage_once(stage: Stage, clip: Clip | None, params: Any, store_root: str, *, inputs: Mapping | None = None,
                   backend: str | None = None, device: str = "cpu", fingerprint: str = "adhoc",
                   log: logging.Logger | None = None) -> tuple[Mapping, Any]:
    """Run one stage function on one clip into the real store at ``store_root``, outside any
    plan (unit tests, benchmarks): the store's Writer, a manifest committed last, its Reader.
    Returns (summary, reader)."""
    store = Store(store_root)
    clip_id = clip.clip_id if clip is not None else ALL_CLIPS
    writer = store.writer(stage.name, clip_id, fingerprint, stage.schema_version)
    ctx = StageContext(stage=stage.name, fingerprint=fingerprint, params=params, backend=backend, device=device,
                       inputs=dict(inputs or {}), out=writer, scratch=f"{store_root}.scratch", clip=clip,
                       log=log or logging.getLogger(f"stages.{stage.name}"))
    summary = stage.run(ctx) or {}
    files, arrays = writer.describe()
    writer.commit({"stage": stage.name, "clip_id": clip_id, "fingerprint": fingerprint, "files": files,
                   "arrays": arrays, "zarr_group": writer.has_zarr_group, "summary": _jsonable(summary)})
    return summary, store.reader(stage.name, clip_id, fingerprint)


def _inputs(spec: TaskSpec, stage: Stage) -> dict[str, Any]:
    store = spec.store
    out: dict[str, Any] = {}
    for name, clip_id, fp, fan_in in spec.upstream:
        reader = store.reader(name, clip_id, fp)
        if stage.fan_in and not fan_in:
            out.setdefault(name, {})[clip_id] = reader
        else:
            out[name] = reader
    return out


def _error_record(exc: BaseException) -> dict:
    tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
    return {"type": type(exc).__name__, "message": str(exc), "traceback": "".join(tb)[-4000:]}


def _jsonable(value: Any) -> Any:
    import json
    from pipeline.store import _json_default
    return json.loads(json.dumps(value, default=_json_default))


_versions: dict[str, dict] = {}


def _library_versions(project_module: str) -> dict:
    """Versions of the orchestration's libraries and of the project's (its module's LIBRARIES)."""
    if project_module not in _versions:
        from importlib import metadata
        project = importlib.import_module(project_module)
        names = {**PIPELINE_LIBRARIES, **dict(getattr(project, "LIBRARIES", {}))}
        found = {}
        for name, distribution in names.items():
            try:
                found[name] = metadata.version(distribution)
            except metadata.PackageNotFoundError:
                continue
        _versions[project_module] = found
    return _versions[project_module]


# ---- schedulers ----------------------------------------------------------------------------

def run_sync(specs: Sequence[TaskSpec], deps: Mapping[str, Sequence[str]], keys: Sequence[str],
             on_result: Callable[[dict], None]) -> list[dict]:
    results: dict[str, dict] = {}
    for key, spec in zip(keys, specs):
        result = execute_task(spec, *[results[d] for d in deps[key]])
        results[key] = result
        on_result(result)
    return [results[k] for k in keys]


def run_dask(specs: Sequence[TaskSpec], deps: Mapping[str, Sequence[str]], keys: Sequence[str],
             resources: Mapping[str, Mapping], client, on_result: Callable[[dict], None]) -> list[dict]:
    from distributed import as_completed

    futures = {}
    for key, spec in zip(keys, specs):
        futures[key] = client.submit(execute_task, spec, *[futures[d] for d in deps[key]], key=key, pure=False,
                                     resources=resources.get(key) or None)
    by_future = {f.key: k for k, f in futures.items()}
    results = {}
    for future in as_completed(list(futures.values())):
        key = by_future[future.key]
        try:
            result = future.result()
        except Exception as exc:  # worker lost too often, or a scheduler error
            stage, clip = _split_key(key)
            result = {"stage": stage, "clip_id": clip, "fingerprint": "", "status": FAILED,
                      "error": _error_record(exc)}
        results[key] = result
        on_result(result)
    return [results[k] for k in keys]


def _split_key(key: str) -> tuple[str, str]:
    stage, rest = key.split("-", 1)
    return stage, rest.rsplit("-", 1)[0]


def default_scratch_root(store: Store) -> str:
    if store.is_local:
        return store.path("_scratch")
    return os.path.join(tempfile.gettempdir(), "pipeline-scratch")
