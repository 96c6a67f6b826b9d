"""The contract between the orchestration and a stage.

A stage is a plain function of a :class:`StageContext` plus a declaration
(:class:`Stage`) of what it needs: upstream stage names, a frozen params
dataclass, its backends, a version.  The orchestration decides where the
inputs and outputs live, whether the artifact is stale and where the task runs;
the stage only sees readers and a writer, never a storage path or Dask.

Why a writer object instead of returning outputs: the `frames` stage streams a
long video into Zarr chunk by chunk, and a return value would have to hold the
whole clip in memory.
"""
from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, Sequence

SOURCE = "source"  # pseudo-upstream: the clip's source media (root of every DAG)


def source_facet(name: str) -> str:
    """Pseudo-upstream for one named part of the clip's source, e.g. ``source_facet("labels")``:
    a stage that reads only annotations depends on them, not on the video."""
    return f"{SOURCE}:{name}"


def is_source_input(name: str) -> bool:
    return name == SOURCE or name.startswith(SOURCE + ":")
ALL_CLIPS = "_all"  # clip id under which a fan-in stage stores its one artifact


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity set (taskset, a batch system's cpuset), which
    ``os.cpu_count()`` ignores; the count of all CPUs where affinity is not exposed."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


# Several jobs sharing one machine (two pipelines side by side, the test suite's xdist workers)
# each see every core; a task that then runs a thread per core oversubscribes them, and torch's
# threads spin-wait: two 2-thread trainings on 2 cores did half the steps of two 1-thread ones
# (bench/bench_threads.py).  This variable caps a task's threads; it never raises them.
THREADS_ENV = "DROID_THREADS"


def task_threads() -> int:
    """CPU threads an in-process or fan-in task may use: usable_cpus(), or fewer where the
    environment variable DROID_THREADS (a positive integer) says so."""
    cpus = usable_cpus()
    raw = os.environ.get(THREADS_ENV, "").strip()
    if not raw:
        return cpus
    try:
        cap = int(raw)
    except ValueError:
        cap = 0
    if cap < 1:
        raise ValueError(f"environment variable {THREADS_ENV}={raw!r}: expected a positive integer "
                         "(the most CPU threads one task may use), or leave it unset for all usable CPUs")
    return min(cpus, cap)

# Results-neutral params ("execution knobs") are declared in the params dataclass and left out
# of the fingerprint, so tuning them never rebuilds a cache.  Policy (tested per knob):
# EXACT knobs (worker counts, checkpoint cadence, storage chunking) give byte-identical
# results; BATCH knobs (rows per forward) may change float kernels, and results agree within
# TOLERANCE (absolute, on probabilities and scores).
TOLERANCE = 1e-5


def content_path(default: str | None = None, kind: str = "file") -> Any:
    """A params field naming a weights file or model directory (``kind`` "file" / "dir"): the
    catalog checks it exists and the fingerprint hashes its *content* (cached by path, size and
    mtime), so replacing the file in place makes the stage stale.  A params class may also
    define ``content_paths(backend) -> {name: path}`` for files it loads by default (a torch hub
    cache file)."""
    if kind not in ("file", "dir"):
        raise ValueError(f"content_path kind must be 'file' or 'dir', got {kind!r}")
    return field(default=default, metadata={"path": kind, "content": kind})


def execution_knob(default: Any, kind: str = "exact") -> Any:
    """A params field that does not change results: ``kind`` "exact" or "batch" (see above)."""
    from pipeline.fingerprint import EXECUTION, EXECUTION_BATCH, EXECUTION_EXACT

    if kind not in (EXECUTION_EXACT, EXECUTION_BATCH):
        raise ValueError(f"execution_knob kind must be {EXECUTION_EXACT!r} or {EXECUTION_BATCH!r}, got {kind!r}")
    return field(default=default, metadata={EXECUTION: kind})


@dataclass(frozen=True)
class NoParams:
    """Params for stages that take none."""


@dataclass(frozen=True)
class Clip:
    """One caching unit: a contiguous piece of a session.

    ``identity`` is the root fingerprint of everything computed from the clip's
    media (content hashes of the video and its timing, clip bounds, source
    params).  ``facets`` holds identities of other parts of the source that
    only some stages read (``"labels"``: annotation files, splits), so that a
    label edit never invalidates perception caches.  ``meta`` is the
    project's own record of what its stages need (paths, first/last source
    frame, fps ...); it must pickle, since clips travel to the workers.
    """

    clip_id: str
    session: str
    source: str
    split: str
    identity: str
    meta: Any = None
    facets: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    """Declaration of one stage; see module docstring."""

    name: str
    run: Callable[["StageContext"], Mapping[str, Any] | None]
    version: str = "1"
    inputs: tuple[str, ...] = ()
    params: type = NoParams
    backends: tuple[str, ...] = ()  # allowed backend names, first is the default
    fan_in: bool = False  # one task over every clip selected by `splits`
    splits: tuple[str, ...] | None = None  # clip splits this stage runs on; None = all
    schema_version: str = "1"
    # extra modules whose source is part of the fingerprint; every module of the project's
    # code packages that the stage's module imports (anywhere, transitively) already is --
    # this is for modules reached only by name (importlib)
    code: tuple[str, ...] = ()
    gpu: bool = False  # honours `device: cuda` in the catalog
    description: str = ""

    def __post_init__(self) -> None:
        if not dataclasses.is_dataclass(self.params):
            raise TypeError(f"stage {self.name!r}: params must be a dataclass, got {self.params!r}")

    @property
    def default_backend(self) -> str | None:
        return self.backends[0] if self.backends else None


class ArtifactReader(Protocol):
    """Read access to one committed artifact (never a path)."""

    stage: str
    clip_id: str
    fingerprint: str
    manifest: Mapping[str, Any]

    def table(self, name: str, columns: Sequence[str] | None = None): ...  # -> pyarrow.Table
    def array(self, name: str): ...  # -> zarr.Array (lazy)
    def attrs(self) -> Mapping[str, Any]: ...  # Zarr group attributes
    def json(self, name: str) -> Any: ...
    def open(self, name: str): ...  # binary file object
    def local_path(self, name: str) -> str: ...  # a local copy of a file (e.g. a checkpoint)
    def exists(self, name: str) -> bool: ...


class ArtifactWriter(Protocol):
    """Write access to the artifact being built; committed only when the stage returns."""

    def write_table(self, name: str, table, schema=None) -> None: ...
    def write_array(self, name: str, data, chunks=None, attrs: Mapping | None = None) -> None: ...
    def create_array(self, name: str, shape, dtype, chunks, fill_value=0, attrs: Mapping | None = None): ...
    def set_attrs(self, **attrs: Any) -> None: ...
    def write_json(self, name: str, obj: Any) -> None: ...
    def write_bytes(self, name: str, data: bytes) -> None: ...
    def write_file(self, name: str, local_path: str) -> None: ...


@dataclass
class StageContext:
    """Everything a stage function sees.

    For a per-clip stage ``clip`` is set and ``inputs[name]`` is one reader
    (for a fan-in upstream: its single artifact).  For a fan-in stage ``clip``
    is None, ``clips`` lists the selected clips and ``inputs[name]`` maps
    clip_id -> reader.
    """

    stage: str
    fingerprint: str
    params: Any
    backend: str | None
    device: str
    inputs: Mapping[str, Any]
    out: ArtifactWriter
    scratch: str  # local directory that survives a failed attempt (checkpoints); removed on success
    clip: Clip | None = None
    clips: tuple[Clip, ...] = ()
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("pipeline.stage"))
    show_progress: bool = True
    threads: int = 1  # CPU threads this task may use (task_threads() in-process or for a fan-in task)
    code_version: str = ""  # package version + git describe, computed once per run (for provenance columns)
