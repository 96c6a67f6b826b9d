"""The stage graph, fingerprints of every (stage, clip) and the plan of stale tasks.

Fingerprints are computed from the catalog and the clips alone, top-down in
topological order: a stage's fingerprint needs only its upstream
fingerprints, never their data.  Staleness is then one lookup per stage
(`Store.lookup`: a stat per node locally, one listing on object stores).  The plan holds only the stale (stage, clip) tasks of the
selected stages.
"""
from __future__ import annotations

import dataclasses
import fnmatch
import gc
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

from pipeline.catalog import Catalog
from pipeline.errors import StageGraphError, UnknownStageError
from pipeline.fingerprint import FileIdentity, FingerprintTemplate, code_digests, digest, normalize
from pipeline.errors import PipelineError
from pipeline.stage import ALL_CLIPS, SOURCE, Clip, Stage, is_source_input
from pipeline.store import Store

FRESH, STALE, MISSING, FAILED = "fresh", "stale", "missing", "failed"


class StageGraph:
    """Stages checked when the graph is built: unique names, known inputs, no cycles.

    ``code_packages``: the top-level packages whose modules are the project's own code; a
    stage's code fingerprint covers every module of them that its module imports,
    transitively (default: the package of each stage's module).
    """

    def __init__(self, stages: Sequence[Stage], code_packages: Sequence[str] | None = None):
        self.code_packages = tuple(code_packages) if code_packages else tuple(
            sorted({s.run.__module__.split(".")[0] for s in stages}))
        self.stages: dict[str, Stage] = {}
        for s in stages:
            if s.name in self.stages:
                raise StageGraphError(f"two stages are named {s.name!r}")
            if is_source_input(s.name):
                raise StageGraphError(f"{SOURCE!r} is reserved for the clip's source files")
            self.stages[s.name] = s
        for s in stages:
            for inp in s.inputs:
                if not is_source_input(inp) and inp not in self.stages:
                    raise StageGraphError(f"stage {s.name!r} needs unknown stage {inp!r}")
        self.order = self._topological()

    def _topological(self) -> list[str]:
        order, state = [], {}

        def visit(name: str, path: list[str]) -> None:
            if state.get(name) == "done":
                return
            if state.get(name) == "visiting":
                raise StageGraphError("stage graph has a cycle: " + " -> ".join(path + [name]))
            state[name] = "visiting"
            for inp in self.stages[name].inputs:
                if not is_source_input(inp):
                    visit(inp, path + [name])
            state[name] = "done"
            order.append(name)

        for name in self.stages:
            visit(name, [])
        return order

    def __getitem__(self, name: str) -> Stage:
        if name not in self.stages:
            raise UnknownStageError(name, self.stages)
        return self.stages[name]

    def check(self, name: str) -> str:
        self[name]
        return name

    def ancestors(self, name: str) -> set[str]:
        out, todo = set(), [name]
        while todo:
            for inp in self[todo.pop()].inputs:
                if not is_source_input(inp) and inp not in out:
                    out.add(inp)
                    todo.append(inp)
        return out

    def descendants(self, name: str) -> set[str]:
        self.check(name)
        out = set()
        for other in self.order:
            if name in self.ancestors(other):
                out.add(other)
        return out

    def select(self, until: str | None = None, from_: str | None = None, only: Sequence[str] = ()) -> list[str]:
        """Stages a run covers, in topological order."""
        chosen = set(self.order)
        if only:
            chosen = {self.check(n) for n in only}
        if until:
            chosen &= {self.check(until)} | self.ancestors(until)
        if from_:
            chosen &= {self.check(from_)} | self.descendants(from_)
        return [n for n in self.order if n in chosen]


@dataclass(frozen=True)
class Node:
    """One (stage, clip) with its fingerprint; fan-in nodes have clip_id == ALL_CLIPS."""

    stage: str
    clip_id: str
    fingerprint: str
    hashed_upstream: tuple  # (input, clip_id, fingerprint or source identity), sorted, as hashed
    template: FingerprintTemplate  # the stage's constant part of what is hashed
    upstream: tuple[tuple[str, str], ...]  # (stage, clip_id) nodes this one reads
    clip: Clip | None = None
    clips: tuple[Clip, ...] = ()
    code_modules: Mapping[str, str] = field(default_factory=dict)  # file -> digest (one dict per stage)

    @property
    def inputs(self) -> dict:
        """What was hashed (stored in the manifest for `explain`); built on demand, since a
        status over 100,000 clips needs only the fingerprints."""
        return self.template.inputs(self.hashed_upstream)

    @property
    def key(self) -> str:
        return f"{self.stage}-{self.clip_id}-{self.fingerprint[:12]}"


def content_digests(params: Any, backend: str | None, base_dir: str,
                    file_identity: Callable[[str], str]) -> dict[str, str]:
    """name -> content digest of the weights files / model directories a stage's params name
    (fields made with `pipeline.stage.content_path`, plus the params' ``content_paths(backend)``);
    a directory digests its files' relative paths and digests."""
    paths: dict[str, str] = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if f.metadata.get("content") and value not in (None, ""):
            paths[f.name] = str(value)
    extra = getattr(params, "content_paths", None)
    if callable(extra):
        paths.update({k: str(v) for k, v in (extra(backend) or {}).items() if v})
    out = {}
    for name, value in sorted(paths.items()):
        full = value if "://" in value else os.path.join(base_dir, value)
        if os.path.isdir(full):
            files = sorted(os.path.relpath(os.path.join(d, n), full) for d, _, ns in os.walk(full) for n in ns)
            out[name] = digest([[rel, file_identity(os.path.join(full, rel))] for rel in files])
        elif "://" in full or os.path.isfile(full):
            out[name] = file_identity(full)
        else:
            raise PipelineError(f"{name}: {full} does not exist (needed to fingerprint the stage's weights)")
    return out


def compute_nodes(graph: StageGraph, catalog: Catalog, clips: Sequence[Clip],
                  stages: Iterable[str] | None = None,
                  file_identity: Callable[[str], str] | None = None) -> dict[tuple[str, str], Node]:
    """Fingerprint every (stage, clip); `stages` limits which stages (their ancestors are added)."""
    gc_was_enabled = gc.isenabled()
    gc.disable()  # a million small containers and no cycles: collections would only rescan them
    try:
        return _compute_nodes(graph, catalog, clips, stages, file_identity)
    finally:
        if gc_was_enabled:
            gc.enable()


def _compute_nodes(graph: StageGraph, catalog: Catalog, clips: Sequence[Clip], stages: Iterable[str] | None,
                   file_identity: Callable[[str], str] | None) -> dict[tuple[str, str], Node]:
    wanted = set(graph.order)
    if stages is not None:
        wanted = set()
        for s in stages:
            wanted |= {s} | graph.ancestors(s)
    nodes: dict[tuple[str, str], Node] = {}
    for name in graph.order:
        if name not in wanted:
            continue
        stage = graph[name]
        config = catalog.stages[name]
        modules = code_digests([stage.run.__module__, *stage.code], graph.code_packages)
        code = digest(modules)
        params = normalize(config.params, f"{name}.params")
        contents = content_digests(config.params, config.backend, catalog.base_dir,
                                   file_identity or FileIdentity())
        if contents:
            params = {**params, "@content": contents}  # replacing a weights file makes the stage stale
        selected = [c for c in clips if stage.splits is None or c.split in stage.splits]

        template = FingerprintTemplate(stage=name, version=stage.version, code=code, params=params,
                                       backend=config.backend, schema_version=stage.schema_version)

        def make(clip_id: str, upstream_fps: list[tuple[str, str, str]], upstream: list[tuple[str, str]],
                 clip: Clip | None = None, fan: tuple[Clip, ...] = ()) -> None:
            fp, hashed = template.fingerprint(upstream_fps)
            nodes[(name, clip_id)] = Node(name, clip_id, fp, hashed, template, tuple(upstream), clip, fan, modules)

        if stage.fan_in:
            if not selected:
                continue
            fps, ups = [], []
            for inp in stage.inputs:
                for c in selected:
                    if is_source_input(inp):
                        fps.append((inp, c.clip_id, source_identity(c, inp, name)))
                        continue
                    up = nodes.get((inp, ALL_CLIPS)) or nodes.get((inp, c.clip_id))
                    if up is not None:
                        fps.append((inp, up.clip_id, up.fingerprint))
                        ups.append((inp, up.clip_id))
            make(ALL_CLIPS, sorted(set(fps)), sorted(set(ups)), fan=tuple(selected))
            continue
        inputs = [(inp, is_source_input(inp), not is_source_input(inp) and graph[inp].fan_in) for inp in stage.inputs]
        for c in selected:
            fps, ups, complete = [], [], True
            for inp, from_source, from_fan_in in inputs:
                if from_source:
                    fps.append((inp, c.clip_id, source_identity(c, inp, name)))
                    continue
                up = nodes.get((inp, ALL_CLIPS)) if from_fan_in else nodes.get((inp, c.clip_id))
                if up is None:
                    complete = False  # upstream does not cover this clip (split filter)
                    break
                fps.append((inp, up.clip_id, up.fingerprint))
                ups.append((inp, up.clip_id))
            if complete:
                make(c.clip_id, fps, ups, clip=c)
    return nodes


def source_identity(clip: Clip, inp: str, stage: str) -> str:
    if inp == SOURCE:
        return clip.identity
    facet = inp.split(":", 1)[1]
    if facet not in clip.facets:
        raise PipelineError(f"stage {stage!r} needs the {facet!r} part of clip {clip.clip_id}, but source "
                            f"{clip.source!r} gives only {sorted(clip.facets) or 'its media'}")
    return clip.facets[facet]


def filter_clips(clips: Sequence[Clip], pattern: str | None) -> list[Clip]:
    if not pattern:
        return list(clips)
    return [c for c in clips if fnmatch.fnmatchcase(c.clip_id, pattern)]


def node_states(nodes: Mapping[tuple[str, str], Node], store: Store,
                stages: Iterable[str]) -> dict[tuple[str, str], str]:
    """fresh / stale / missing / failed for each node of `stages`, one listing per stage."""
    states = {}
    by_stage: dict[str, list[Node]] = {}
    for node in nodes.values():
        by_stage.setdefault(node.stage, []).append(node)
    kind_state = {"manifest": FRESH, "failure": FAILED, "other": STALE, None: MISSING}
    for stage in stages:
        stage_nodes = by_stage.get(stage, ())
        found = store.lookup(stage, {node.clip_id: node.fingerprint for node in stage_nodes})
        for node in stage_nodes:
            states[(stage, node.clip_id)] = kind_state[found[node.clip_id]]
    return states


@dataclass
class Plan:
    stages: list[str]  # selected stages, topological order
    tasks: list[Node]  # stale nodes to run, topological order
    fresh: list[Node] = field(default_factory=list)
    states: dict = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in self.stages}
        for t in self.tasks:
            out[t.stage] += 1
        return out
