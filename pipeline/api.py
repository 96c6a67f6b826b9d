"""Library API: everything the CLI does, reachable from Python and tests.

    project = Project.load("data_catalog.yaml")
    project.run(until="graphs")
    project.reader("graphs", clip_id).array("node_box")
"""
from __future__ import annotations

import importlib
import json
import os
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterable, Mapping, Sequence

from pipeline.catalog import Catalog, catalog_from_dict, load_catalog
from pipeline.errors import ClipIdError, PipelineError
from pipeline.executor import DONE, FAILED, SKIPPED, TaskSpec, default_scratch_root, run_dask, run_sync
from pipeline.fingerprint import FileIdentity
from pipeline.local_files import replace_file
from pipeline.plan import FAILED as STATE_FAILED
from pipeline.plan import FRESH, MISSING, STALE, Node, Plan, StageGraph, compute_nodes, filter_clips, node_states
from pipeline.source import SourceEnv
from pipeline.stage import ALL_CLIPS, Clip
from pipeline.store import Reader, Store

# an installed package names its project module here ([project.entry-points."pipeline.projects"])
PROJECT_ENTRY_POINTS = "pipeline.projects"
PROJECT_ENV = "PIPELINE_PROJECT"


def project_module_name(name: str | None = None) -> str:
    """The project module: explicit, else $PIPELINE_PROJECT, else the one installed package that
    declares a `pipeline.projects` entry point.  None or several of them is an error saying what to set."""
    if name or os.environ.get(PROJECT_ENV):
        return name or os.environ[PROJECT_ENV]
    from importlib.metadata import entry_points
    found = sorted({ep.value for ep in entry_points(group=PROJECT_ENTRY_POINTS)})
    if len(found) == 1:
        return found[0]
    if not found:
        raise PipelineError(f"no pipeline project: set ${PROJECT_ENV} to the project's module, or install a package "
                            f"that declares a {PROJECT_ENTRY_POINTS!r} entry point")
    raise PipelineError(f"several pipeline projects are installed ({', '.join(found)}): set ${PROJECT_ENV} to one")


CLIP_ID = re.compile(r"[A-Za-z0-9_.-]+")


def validate_clip_id(clip_id: str, where: str = "") -> str:
    if not isinstance(clip_id, str) or not CLIP_ID.fullmatch(clip_id) or ".." in clip_id:
        raise ClipIdError(str(clip_id), where)
    return clip_id


@dataclass
class RunReport:
    plan: Plan
    results: list[dict] = field(default_factory=list)
    dashboard: str | None = None

    def by_status(self, status: str) -> list[dict]:
        return [r for r in self.results if r["status"] == status]

    @property
    def executed(self) -> list[dict]:
        return self.by_status(DONE)

    @property
    def failures(self) -> list[dict]:
        return [r for r in self.results if r["status"] in (FAILED, SKIPPED)]

    @property
    def ok(self) -> bool:
        return not self.failures


class Project:
    def __init__(self, catalog: Catalog, project_module: str | None = None):
        self.catalog = catalog
        self.project_module = project_module = project_module_name(project_module)
        self._module = importlib.import_module(project_module)
        self.graph = StageGraph(self._module.stages(), getattr(self._module, "CODE_PACKAGES", None))
        self.store = Store(catalog.store_url, catalog.store_options)
        self._clips: list[Clip] | None = None

    # ---- construction ---------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike = "data_catalog.yaml", project_module: str | None = None) -> "Project":
        project_module = project_module_name(project_module)
        module = importlib.import_module(project_module)
        return cls(load_catalog(path, module.stages(), module.sources()), project_module)

    @classmethod
    def from_dict(cls, raw: Mapping, base_dir: str | os.PathLike | None = None,
                  project_module: str | None = None) -> "Project":
        project_module = project_module_name(project_module)
        module = importlib.import_module(project_module)
        catalog = catalog_from_dict(dict(raw), module.stages(), module.sources(),
                                    base_dir=str(base_dir) if base_dir else None)
        return cls(catalog, project_module)

    # ---- sources ----------------------------------------------------------------------
    @property
    def workdir(self) -> str:
        if self.catalog.workdir:
            return self.catalog.workdir
        if self.store.is_local:
            return self.store.path("_sources")
        return str(Path(self.catalog.base_dir, ".pipeline-sources"))

    def clips(self, refresh: bool = False) -> list[Clip]:
        """All clips of all sources (validated ids, unique across sources)."""
        if self._clips is not None and not refresh:
            return self._clips
        kinds = self._module.sources()
        os.makedirs(self.workdir, exist_ok=True)
        identity_path = os.path.join(self.workdir, "_file_identity.json")
        identity_loaded = _read_json_file(identity_path)
        identity = FileIdentity(dict(identity_loaded))
        seen: dict[str, str] = {}
        clips: list[Clip] = []
        for name, config in self.catalog.sources.items():
            workdir = os.path.join(self.workdir, name)
            os.makedirs(workdir, exist_ok=True)
            cache_path = os.path.join(workdir, "_cache.json")
            cache_loaded = _read_json_file(cache_path)
            cache = dict(cache_loaded)
            env = SourceEnv(name=name, workdir=workdir, file_identity=identity, cache=cache,
                            catalog_dir=self.catalog.base_dir)
            source = kinds[config.kind](config.params, env)
            for clip in source.clips():
                validate_clip_id(clip.clip_id, f"source {name!r}")
                if clip.clip_id in seen:
                    raise PipelineError(f"clip id {clip.clip_id!r} comes from sources {seen[clip.clip_id]!r} and "
                                        f"{name!r}; clip ids must be unique across sources")
                seen[clip.clip_id] = name
                clips.append(clip)
            if cache != cache_loaded:  # rewritten only when it changed (100,000 entries cost a second)
                _write_json_file(cache_path, cache)
        if identity.cache != identity_loaded:
            _write_json_file(identity_path, identity.cache)
        self._clips = sorted(clips, key=lambda c: c.clip_id)
        return self._clips

    # ---- fingerprints, status, plan ------------------------------------------------------
    def nodes(self, clips: str | None = None, stages: Iterable[str] | None = None) -> dict[tuple[str, str], Node]:
        clip_list = filter_clips(self.clips(), clips)
        identity_path = os.path.join(self.workdir, "_file_identity.json")
        identity_loaded = _read_json_file(identity_path)
        identity = FileIdentity(dict(identity_loaded))  # content digests cached by path, size, mtime
        nodes = compute_nodes(self.graph, self.catalog, clip_list, stages, identity)
        if identity.cache != identity_loaded:  # weights digests added: rewrite, else leave the file
            _write_json_file(identity_path, identity.cache)
        return nodes

    def status(self, clips: str | None = None) -> dict[str, dict[str, int]]:
        """stage -> {fresh, stale, missing, failed} counts (one listing per stage, no data reads)."""
        nodes = self.nodes(clips)
        states = node_states(nodes, self.store, self.graph.order)
        table = {s: {FRESH: 0, STALE: 0, MISSING: 0, STATE_FAILED: 0} for s in self.graph.order}
        for (stage, _), state in states.items():
            table[stage][state] += 1
        return table

    def plan(self, until: str | None = None, from_: str | None = None, only: Sequence[str] = (),
             clips: str | None = None, force: Sequence[str] = ()) -> Plan:
        for f in force:
            self.graph.check(f)
        stages = self.graph.select(until, from_, only)
        nodes = self.nodes(clips, stages)
        states = node_states(nodes, self.store, stages)
        by_stage: dict[str, list[Node]] = {stage: [] for stage in stages}
        for (stage, _), node in nodes.items():
            if stage in by_stage:
                by_stage[stage].append(node)
        tasks, fresh = [], []
        for stage in stages:
            for node in by_stage[stage]:
                if states[(stage, node.clip_id)] == FRESH and stage not in force:
                    fresh.append(node)
                else:
                    tasks.append(node)
        plan = Plan(stages=stages, tasks=tasks, fresh=fresh, states=states)
        plan.nodes = nodes  # type: ignore[attr-defined]
        return plan

    # ---- running ------------------------------------------------------------------------
    def run(self, until: str | None = None, from_: str | None = None, only: Sequence[str] = (),
            clips: str | None = None, force: Sequence[str] = (), scheduler: str = "local",
            workers: int | None = None, progress: bool = False, lock_wait_s: float = 3600.0,
            on_result: Callable[[dict], None] | None = None, on_start: Callable[[Plan, str | None], None] | None = None,
            ) -> RunReport:
        plan = self.plan(until, from_, only, clips, force)
        nodes: dict = plan.nodes  # type: ignore[attr-defined]
        self._drop_dead_locks(plan)
        planned = {(t.stage, t.clip_id) for t in plan.tasks}
        code_version = code_version_string(self._module)
        scratch_root = default_scratch_root(self.store)
        specs, keys, deps, resources = [], [], {}, {}
        for node in plan.tasks:
            stage = self.graph[node.stage]
            config = self.catalog.stages[node.stage]
            upstream = []  # stage artifacts only; source identities are in node.inputs
            for (up_stage, up_clip) in node.upstream:
                up = nodes[(up_stage, up_clip)]
                upstream.append((up_stage, up_clip, up.fingerprint, self.graph[up_stage].fan_in))
            specs.append(TaskSpec(
                project_module=self.project_module, stage=node.stage, clip_id=node.clip_id,
                fingerprint=node.fingerprint, inputs=node.inputs, upstream=tuple(upstream), stage_config=config,
                store=self.store, clip=node.clip, clips=node.clips, scratch_root=scratch_root,
                force=node.stage in force, lock_wait_s=lock_wait_s, show_progress=progress,
                code_version=code_version, in_process=scheduler == "sync", code_modules=node.code_modules))
            keys.append(node.key)
            deps[node.key] = [nodes[u].key for u in node.upstream if u in planned]
            if stage.gpu and config.device == "cuda":
                resources[node.key] = {"GPU": 1}
        report = RunReport(plan=plan)
        callback = on_result or (lambda r: None)
        if not specs:
            if on_start:
                on_start(plan, None)
            return report
        if scheduler == "sync":
            if on_start:
                on_start(plan, None)
            report.results = run_sync(specs, deps, keys, callback)
            return report
        from pipeline.cluster import connect
        gpu_available = getattr(self._module, "gpu_available", None)
        with connect(scheduler, workers=workers, needs_gpu=bool(resources), gpu_available=gpu_available) as client:
            report.dashboard = getattr(client, "dashboard_link", None)
            if on_start:
                on_start(plan, report.dashboard)
            report.results = run_dask(specs, deps, keys, resources, client, callback)
        return report

    def _drop_dead_locks(self, plan: Plan) -> None:
        """A run killed between a commit and the lock's release leaves the lock beside a fresh
        artifact; nothing would ever take it again, so the next run removes it."""
        committed: dict[str, dict[str, str]] = {}
        for node in plan.fresh:
            committed.setdefault(node.stage, {})[node.clip_id] = node.fingerprint
        for stage, wanted in committed.items():
            self.store.drop_dead_locks(stage, wanted)

    # ---- reading ----------------------------------------------------------------------
    def current_node(self, stage: str, clip_id: str | None = None) -> Node:
        self.graph.check(stage)
        clip_id = ALL_CLIPS if self.graph[stage].fan_in else clip_id
        if clip_id is None:
            raise PipelineError(f"stage {stage!r} is per clip: give a clip id")
        validate_clip_id(clip_id)
        nodes = self.nodes(stages=[stage])
        if (stage, clip_id) not in nodes:
            known = sorted(c for s, c in nodes if s == stage)
            raise PipelineError(f"stage {stage!r} has no clip {clip_id!r}; clips: {', '.join(known[:10])}"
                                + (" ..." if len(known) > 10 else ""))
        return nodes[(stage, clip_id)]

    def reader(self, stage: str, clip_id: str | None = None) -> Reader:
        node = self.current_node(stage, clip_id)
        return self.store.reader(stage, node.clip_id, node.fingerprint)

    def readers(self, stage: str) -> dict[str, Reader]:
        """clip_id -> reader of every current, committed artifact of `stage`."""
        nodes = self.nodes(stages=[self.graph.check(stage)])
        states = node_states(nodes, self.store, [stage])
        return {c: self.store.reader(s, c, n.fingerprint) for (s, c), n in nodes.items()
                if s == stage and states[(s, c)] == FRESH}

    # ---- explain and gc ---------------------------------------------------------------
    def explain(self, stage: str, clip_id: str | None = None) -> list[str]:
        from pipeline.explain import explain
        return explain(self, stage, clip_id)

    def garbage(self) -> list[tuple[str, str, str, int]]:
        """(stage, clip_id, fingerprint, bytes) of artifacts and failure records no longer current."""
        current = {(s, c, n.fingerprint) for (s, c), n in self.nodes().items()}
        out = []
        for stage in self.graph.order:
            for clip_id, fps in self.store.scan_stage(stage).items():
                for fp, kinds in fps.items():
                    if (stage, clip_id, fp) not in current and kinds - {"lock"}:
                        out.append((stage, clip_id, fp, self.store.size(stage, clip_id, fp)))
        return out

    def gc(self, dry_run: bool = False) -> list[tuple[str, str, str, int]]:
        garbage = self.garbage()
        if not dry_run:
            for stage, clip_id, fp, _ in garbage:
                self.store.clear(stage, clip_id, fp)
        return garbage


def code_version_string(project: ModuleType) -> str:
    """The project's version: its distribution's (the module's optional DISTRIBUTION), + `git describe`
    of the checkout the module lives in, when it is one."""
    from importlib import metadata
    try:
        version = metadata.version(getattr(project, "DISTRIBUTION", ""))
    except (metadata.PackageNotFoundError, ValueError):
        version = "0"
    try:
        root = Path(project.__file__).resolve().parent
        described = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"], capture_output=True,
                                   text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        described = ""
    return f"{version}+{described}" if described else version


def _read_json_file(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        return data if isinstance(data, dict) else {}
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def _write_json_file(path: str, data: Mapping) -> None:
    replace_file(path, json.dumps(data, sort_keys=True).encode("utf-8"))
