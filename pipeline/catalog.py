"""The data catalog: where the store is, which sources exist, how each stage runs.

Loaded with ``yaml.safe_load`` and validated up front so that a typo fails
with one clear message (file, key, expected, found) before any work starts.
Params are validated against each stage's (or source kind's) frozen
dataclass: unknown keys, wrong types and unknown backends are errors.  String
values may use ``${ENV_VAR}`` or ``${ENV_VAR:-default}``.

Top-level shape (docs/ORCHESTRATION.md): ``store``, ``sources``, ``stages``; optional
``store_options`` (fsspec storage options, e.g. an S3 endpoint) and
``workdir`` (local directory for generated sources; default beside a local
store).
"""
from __future__ import annotations

import dataclasses
import os
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import fsspec
import yaml

from pipeline.errors import CatalogError, did_you_mean
from pipeline.stage import Stage

TOP_LEVEL_KEYS = ("store", "store_options", "workdir", "sources", "stages")
STAGE_KEYS = ("backend", "device", "params")
DEVICES = ("cpu", "cuda")
_ENV = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


@dataclass(frozen=True)
class StageConfig:
    backend: str | None
    device: str
    params: Any  # the stage's params dataclass instance


@dataclass(frozen=True)
class SourceConfig:
    name: str
    kind: str
    params: Any  # the source kind's Params dataclass instance


@dataclass(frozen=True)
class Catalog:
    path: str  # catalog file (or "<dict>")
    base_dir: str  # relative paths resolve here
    store_url: str
    store_options: Mapping[str, Any]
    workdir: str | None
    sources: Mapping[str, SourceConfig]
    stages: Mapping[str, StageConfig]
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False)


def load_catalog(path: str | os.PathLike, stages: list[Stage], source_kinds: Mapping[str, type]) -> Catalog:
    path = str(path)
    try:
        with open(path, encoding="utf-8") as f:
            raw = yaml.safe_load(f)
    except FileNotFoundError:
        raise CatalogError(path, "<file>", "catalog file not found", "pass --catalog PATH") from None
    except yaml.YAMLError as exc:
        raise CatalogError(path, "<file>", f"not valid YAML: {exc}") from None
    return catalog_from_dict(raw, stages, source_kinds, path=path, base_dir=str(Path(path).resolve().parent))


def catalog_from_dict(raw: Any, stages: list[Stage], source_kinds: Mapping[str, type], *,
                      path: str = "<dict>", base_dir: str | None = None) -> Catalog:
    base_dir = base_dir or os.getcwd()
    if not isinstance(raw, dict):
        raise CatalogError(path, "<top level>", f"expected a mapping, found {type(raw).__name__}")
    raw = _interpolate(raw, path, "")
    for key in raw:
        if key not in TOP_LEVEL_KEYS:
            raise CatalogError(path, str(key), "unknown top-level key" + did_you_mean(key, TOP_LEVEL_KEYS),
                               f"allowed: {', '.join(TOP_LEVEL_KEYS)}")

    store_url = _store_url(raw.get("store", "./cache"), path, base_dir)
    store_options = raw.get("store_options") or {}
    if not isinstance(store_options, dict):
        raise CatalogError(path, "store_options", f"expected a mapping, found {type(store_options).__name__}")
    workdir = raw.get("workdir")
    if workdir is not None:
        workdir = str(Path(base_dir, str(workdir)).resolve())

    sources = _sources(raw.get("sources"), source_kinds, path, base_dir)
    stage_configs = _stages(raw.get("stages") or {}, stages, path, base_dir)
    return Catalog(path=path, base_dir=base_dir, store_url=store_url, store_options=store_options,
                   workdir=workdir, sources=sources, stages=stage_configs, raw=raw)


def _store_url(value: Any, path: str, base_dir: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise CatalogError(path, "store", f"expected an fsspec URL or a path, found {value!r}")
    protocol = value.split("://", 1)[0] if "://" in value else "file"
    try:
        fsspec.get_filesystem_class(protocol)
    except (ValueError, ImportError) as exc:
        raise CatalogError(path, "store", f"unsupported URL {value!r}: {exc}",
                           "use a local path, file://, s3://, gs:// or another fsspec protocol") from None
    if protocol == "file":
        local = value[len("file://"):] if value.startswith("file://") else value
        return str(Path(base_dir, local).resolve())
    return value.rstrip("/")


def _sources(raw: Any, source_kinds: Mapping[str, type], path: str, base_dir: str) -> dict[str, SourceConfig]:
    if not raw:
        raise CatalogError(path, "sources", "at least one source is required")
    if not isinstance(raw, dict):
        raise CatalogError(path, "sources", f"expected a mapping of name -> source, found {type(raw).__name__}")
    out = {}
    for name, entry in raw.items():
        key = f"sources.{name}"
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", str(name)):
            raise CatalogError(path, key, "source names use only letters, digits, '_', '.', '-'")
        if not isinstance(entry, dict) or "kind" not in entry:
            raise CatalogError(path, key, "expected a mapping with a 'kind'",
                               f"kinds: {', '.join(sorted(source_kinds))}")
        kind = entry["kind"]
        if kind not in source_kinds:
            raise CatalogError(path, f"{key}.kind", f"unknown source kind {kind!r}" + did_you_mean(kind, source_kinds),
                               f"kinds: {', '.join(sorted(source_kinds))}")
        cls = source_kinds[kind]
        values = {k: v for k, v in entry.items() if k != "kind"}
        params = build_params(cls.Params, values, path, key)
        _check_paths(params, path, key, base_dir)
        out[str(name)] = SourceConfig(name=str(name), kind=kind, params=params)
    return out


def _check_paths(params: Any, path: str, key: str, base_dir: str) -> None:
    """Fields marked ``metadata={"path": "dir"|"file"}`` must exist (local paths only)."""
    for f in dataclasses.fields(params):
        kind = f.metadata.get("path")
        value = getattr(params, f.name)
        if not kind or value in (None, ""):
            continue
        if "://" in str(value):
            continue  # remote: checked when the source lists it
        full = Path(base_dir, str(value))
        ok = full.is_dir() if kind == "dir" else full.is_file()
        if not ok:
            raise CatalogError(path, f"{key}.{f.name}", f"{'directory' if kind == 'dir' else 'file'} "
                               f"not found: {full}", "check the path or the environment variable it uses")


def _stages(raw: Any, stages: list[Stage], path: str, base_dir: str) -> dict[str, StageConfig]:
    if not isinstance(raw, dict):
        raise CatalogError(path, "stages", f"expected a mapping of stage -> settings, found {type(raw).__name__}")
    names = [s.name for s in stages]
    for name in raw:
        if name not in names:
            raise CatalogError(path, f"stages.{name}", "unknown stage" + did_you_mean(name, names),
                               f"stages: {', '.join(names)}")
    out = {}
    for stage in stages:
        key = f"stages.{stage.name}"
        entry = raw.get(stage.name) or {}
        if not isinstance(entry, dict):
            raise CatalogError(path, key, f"expected a mapping with {', '.join(STAGE_KEYS)}")
        for k in entry:
            if k not in STAGE_KEYS:
                raise CatalogError(path, f"{key}.{k}", "unknown key" + did_you_mean(k, STAGE_KEYS),
                                   f"a stage entry has only {', '.join(STAGE_KEYS)}")
        backend = entry.get("backend", stage.default_backend)
        if stage.backends and backend not in stage.backends:
            raise CatalogError(path, f"{key}.backend", f"unknown backend {backend!r}" + did_you_mean(backend, stage.backends),
                               f"backends of {stage.name}: {', '.join(stage.backends)}")
        if not stage.backends and "backend" in entry:
            raise CatalogError(path, f"{key}.backend", f"stage {stage.name!r} has no backends")
        device = entry.get("device", "cpu")
        if device not in DEVICES:
            raise CatalogError(path, f"{key}.device", f"expected one of {', '.join(DEVICES)}, found {device!r}")
        params = build_params(stage.params, entry.get("params") or {}, path, f"{key}.params")
        _check_paths(params, path, f"{key}.params", base_dir)
        out[stage.name] = StageConfig(backend=backend, device=device, params=params)
    return out


def build_params(cls: type, values: Any, path: str, key: str) -> Any:
    """Instantiate params dataclass `cls` from catalog values, checking keys and types."""
    if not isinstance(values, dict):
        raise CatalogError(path, key, f"expected a mapping, found {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for name, value in values.items():
        if name not in fields:
            raise CatalogError(path, f"{key}.{name}", "unknown parameter" + did_you_mean(name, fields),
                               f"parameters: {', '.join(fields) or '(none)'}")
        kwargs[name] = coerce(value, hints.get(name, Any), path, f"{key}.{name}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise CatalogError(path, key, str(exc)) from None


def coerce(value: Any, tp: Any, path: str, key: str) -> Any:
    """Check `value` against annotation `tp`; lists become tuples where a tuple is expected."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg, path, key)
            except CatalogError as exc:
                errors.append(exc.problem)
        raise CatalogError(path, key, f"expected {_type_name(tp)}, found {value!r}")
    if origin is typing.Literal:
        if value in args:
            return value
        raise CatalogError(path, key, f"expected one of {', '.join(map(repr, args))}, found {value!r}"
                           + did_you_mean(value, [str(a) for a in args]))
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise CatalogError(path, key, f"expected a list ({_type_name(tp)}), found {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], path, f"{key}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise CatalogError(path, key, f"expected {len(args)} values ({_type_name(tp)}), found {len(value)}")
        return tuple(coerce(v, a, path, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args or [Any] * len(value))))
    if origin in (list, typing.Sequence) or tp is list:
        if not isinstance(value, (list, tuple)):
            raise CatalogError(path, key, f"expected a list, found {value!r}")
        item = args[0] if args else Any
        return tuple(coerce(v, item, path, f"{key}[{i}]") for i, v in enumerate(value))
    if origin in (dict, typing.Mapping) or tp is dict:
        if not isinstance(value, dict):
            raise CatalogError(path, key, f"expected a mapping, found {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise CatalogError(path, key, f"expected true or false, found {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise CatalogError(path, key, f"expected an integer, found {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise CatalogError(path, key, f"expected a number, found {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise CatalogError(path, key, f"expected a string, found {value!r}")
    if isinstance(tp, type) and not isinstance(value, tp):
        raise CatalogError(path, key, f"expected {_type_name(tp)}, found {value!r}")
    return value


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is not None or not hasattr(tp, "__name__"):
        return str(tp).replace("typing.", "").replace("NoneType", "None")
    return tp.__name__


def _interpolate(value: Any, path: str, key: str) -> Any:
    if isinstance(value, dict):
        return {k: _interpolate(v, path, f"{key}.{k}" if key else str(k)) for k, v in value.items()}
    if isinstance(value, list):
        return [_interpolate(v, path, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, str) and "${" in value:
        def sub(m: re.Match) -> str:
            name, default = m.group(1), m.group(2)
            if name in os.environ:
                return os.environ[name]
            if default is not None:
                return default
            raise CatalogError(path, key, f"environment variable ${{{name}}} is not set",
                               f"export {name}=... or write ${{{name}:-default}}")
        return _ENV.sub(sub, value)
    return value


def catalog_reference(stages: list[Stage], source_kinds: Mapping[str, type]) -> str:
    """Markdown reference of every source kind's and stage's catalog keys, from their dataclasses."""

    def fields_table(cls: type) -> list[str]:
        hints = typing.get_type_hints(cls)
        rows = ["| key | type | default |", "|---|---|---|"]
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
                default = f.default_factory()  # type: ignore[misc]
            else:
                default = "(required)"
            doc = f.metadata.get("doc", "")
            type_name = _type_name(hints.get(f.name, Any)).replace("|", "\\|")
            default_text = json_default(default).replace("|", "\\|")
            rows.append(f"| `{f.name}` | {type_name} | `{default_text}` |" + (f" {doc}" if doc else ""))
        if len(rows) == 2:
            rows.append("| (none) | | |")
        return rows

    lines = ["# Catalog reference", "", "Generated by `pipeline params --markdown` from the params dataclasses.", "",
             "## Sources", ""]
    for kind, cls in sorted(source_kinds.items()):
        doc = (cls.__doc__ or "").strip().splitlines()
        lines += [f"### `kind: {kind}`", "", doc[0] if doc else "", "", *fields_table(cls.Params), ""]
    lines += ["## Stages", "", "Each stage entry takes `backend`, `device` (cpu | cuda) and `params`.", ""]
    for stage in stages:
        backends = f" Backends: {', '.join(f'`{b}`' for b in stage.backends)} (default `{stage.default_backend}`)." \
            if stage.backends else ""
        kind = "fan-in" if stage.fan_in else "per clip"
        needs = ", ".join(stage.inputs) or "nothing"
        lines += [f"### `{stage.name}`", "", f"{stage.description or ''} Needs: {needs}; {kind}.{backends}".strip(),
                  "", *fields_table(stage.params), ""]
    return "\n".join(lines)


def json_default(value: Any) -> str:
    import json
    try:
        return json.dumps(value)
    except TypeError:
        return repr(value)
