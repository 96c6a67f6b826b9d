"""Fingerprints you can trust (docs/ORCHESTRATION.md).

fingerprint = sha256(canonical JSON of {stage, stage version, hash of the
stage's own source, normalised params, backend, schema version, sorted
upstream fingerprints}).

- Canonical JSON goes through one hasher per type; a value we cannot hash
  reproducibly is an error, never a random id.
- Source code is hashed from its AST with docstrings removed (comments never
  reach the AST), so a docstring or comment edit does not make a stage stale.
- Source files are identified by (path, size, mtime or ETag) and
  content-hashed once; the digest is cached under that identity.
"""
from __future__ import annotations

import ast
import dataclasses
import enum
import hashlib
import importlib
import importlib.util
import json
import math
import os
import sys
import threading
import typing
from pathlib import PurePath
from typing import Any, Callable, Iterable, Mapping, MutableMapping, Sequence

import fsspec

from pipeline.errors import FingerprintError
from pipeline.local_files import replace_file


# one normaliser per type: (type, fn(value, where) -> plain JSON); looked up along the MRO
_NORMALIZERS: dict[type, Callable[[Any, str], Any]] = {}
EXECUTION = "execution"  # dataclass field metadata key: a knob that does not change results (not hashed)
EXECUTION_EXACT = "exact"  # results byte-identical whatever its value (worker counts, checkpoint cadence)
EXECUTION_BATCH = "batch"  # changes batch shapes only: results equal within TOLERANCE


def register(tp: type, fn: Callable[[Any, str], Any]) -> None:
    """Teach `normalize` a type: ``fn(value, where)`` returns plain JSON types (use `normalize`
    for nested values).  Unregistered types are refused, never hashed by repr()."""
    _NORMALIZERS[tp] = fn


def normalize(value: Any, where: str = "value") -> Any:
    """Turn `value` into plain JSON types deterministically, or raise FingerprintError."""
    if value is None:
        return None
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _normalize_dataclass(value, where)
    for tp in type(value).__mro__:
        fn = _NORMALIZERS.get(tp)
        if fn is not None:
            return fn(value, where)
    raise FingerprintError(f"{where}: cannot fingerprint a value of type {type(value).__name__}: {value!r} "
                           f"(register a normaliser with pipeline.fingerprint.register)")


def _float(value: float, where: str) -> float:
    if not math.isfinite(value):
        raise FingerprintError(f"{where}: cannot fingerprint non-finite float {value!r}")
    return float(value)  # json writes repr(): shortest round-trip form, deterministic


def _mapping(value: Mapping, where: str) -> dict:
    out = {}
    for k in value:
        if not isinstance(k, str):
            raise FingerprintError(f"{where}: mapping keys must be strings, found {k!r}")
        out[k] = normalize(value[k], f"{where}.{k}")
    return dict(sorted(out.items()))


def _unordered(value, where: str) -> list:
    items = [normalize(v, where) for v in value]
    return sorted(items, key=lambda x: json.dumps(x, sort_keys=True))


for _tp, _fn in ((bool, lambda v, w: v), (str, lambda v, w: v), (int, lambda v, w: int(v)), (float, _float),
                 (enum.Enum, lambda v, w: normalize(v.value, w)), (PurePath, lambda v, w: str(v)),
                 (Mapping, _mapping), (dict, _mapping),
                 (list, lambda v, w: [normalize(x, f"{w}[{i}]") for i, x in enumerate(v)]),
                 (tuple, lambda v, w: [normalize(x, f"{w}[{i}]") for i, x in enumerate(v)]),
                 (set, _unordered), (frozenset, _unordered)):
    register(_tp, _fn)


_FLOAT_FIELDS: dict[type, frozenset] = {}


def _float_fields(cls: type) -> frozenset:
    """Names of the fields declared float (or float | None): an int there means that float."""
    if cls not in _FLOAT_FIELDS:
        try:
            hints = typing.get_type_hints(cls)
        except Exception:  # unresolvable annotations: no coercion
            hints = {}
        names = set()
        for f in dataclasses.fields(cls):
            tp = hints.get(f.name)
            args = set(typing.get_args(tp)) - {type(None)}
            if tp is float or (args == {float}):
                names.add(f.name)
        _FLOAT_FIELDS[cls] = frozenset(names)
    return _FLOAT_FIELDS[cls]


def _normalize_dataclass(value: Any, where: str) -> dict:
    floats = _float_fields(type(value))
    out = {}
    for f in dataclasses.fields(value):
        if EXECUTION in f.metadata:
            continue  # an execution knob: changing it must not make anything stale
        v = getattr(value, f.name)
        if f.name in floats and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)  # 1 and 1.0 in a float field are the same setting
        out[f.name] = normalize(v, f"{where}.{f.name}")
    return out


def execution_fields(cls: type) -> dict[str, str]:
    """field name -> EXECUTION_EXACT / EXECUTION_BATCH of a params dataclass."""
    return {f.name: f.metadata[EXECUTION] for f in dataclasses.fields(cls) if EXECUTION in f.metadata}


def canonical_json(value: Any) -> str:
    return json.dumps(normalize(value), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def digest(value: Any) -> str:
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()


_code_cache: dict[str, str] = {}   # module name -> digest of its source (docstrings/comments excluded)
_imports_cache: dict[tuple, tuple[str, ...]] = {}  # (module, packages) -> project-local modules it imports


def module_file(name: str) -> str | None:
    """The source file of module ``name``, found without importing it or its parent packages
    (planning must not run stage code: it may import heavy libraries)."""
    parts = name.split(".")
    try:
        spec = importlib.util.find_spec(parts[0])
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    if len(parts) == 1:
        return spec.origin if spec.origin and spec.origin.endswith(".py") else None
    for root in spec.submodule_search_locations or ():
        for candidate in (os.path.join(root, *parts[1:]) + ".py", os.path.join(root, *parts[1:], "__init__.py")):
            if os.path.isfile(candidate):
                return candidate
    return None


def _source(name: str) -> str:
    path = module_file(name)
    if path is None:
        raise FingerprintError(f"cannot find the source of module {name!r}")
    try:
        with open(path, encoding="utf-8") as f:  # the file itself, not a stale linecache
            return f.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise FingerprintError(f"cannot read the source of module {name!r}: {exc}") from None


class SourceAnalysis:
    """What planning needs from a module's source -- its digest (docstrings and comments
    excluded) and its import statements -- kept on disk by the source's bytes, so a fresh
    `pipeline status` does not parse ~80 modules twice (3 s of a 4 s status on the demo).
    The cache is plain JSON keyed by a hash of the exact source text and the Python version
    (the AST dump differs between versions); an entry of the wrong shape is recomputed."""

    VERSION = 1

    def __init__(self, path: str | None = None):
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        self.path = path or os.path.join(base, "pipeline", "source-analysis.json")
        self._entries: dict | None = None
        self._dirty = False
        self._lock = threading.Lock()

    def _load(self) -> dict:
        if self._entries is None:
            try:
                with open(self.path, encoding="utf-8") as f:
                    data = json.load(f)
                ok = isinstance(data, dict) and data.get("version") == self.VERSION \
                    and isinstance(data.get("entries"), dict)
                self._entries = data["entries"] if ok else {}
            except (OSError, ValueError):
                self._entries = {}
        return self._entries

    def __call__(self, source: str) -> tuple[str, list]:
        """(digest, [[level, module, [names]], ...]) of one module's source."""
        key = hashlib.sha256(f"{sys.version_info[:2]}\0{source}".encode()).hexdigest()
        with self._lock:
            entry = self._load().get(key)
        if isinstance(entry, list) and len(entry) == 2 and isinstance(entry[0], str) and isinstance(entry[1], list):
            return entry[0], entry[1]
        tree = ast.parse(source)
        imports = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imports.append([0, None, [alias.name for alias in node.names]])
            elif isinstance(node, ast.ImportFrom):
                imports.append([node.level, node.module, [alias.name for alias in node.names]])
        digest_ = hashlib.sha256(_strip_docstrings_tree(tree).encode()).hexdigest()
        with self._lock:
            self._load()[key] = [digest_, imports]
            self._dirty = True
        return digest_, imports

    def save(self) -> None:
        """Write new entries (atomically; a cache that cannot be written is only slower)."""
        with self._lock:
            if not self._dirty or self._entries is None:
                return
            entries = dict(list(self._entries.items())[-4000:])  # bounded: the newest entries
            self._dirty = False
        try:
            replace_file(self.path, json.dumps({"version": self.VERSION, "entries": entries}).encode("utf-8"))
        except OSError:
            pass


source_analysis = SourceAnalysis()


def module_digest(name: str) -> str:
    if name not in _code_cache:
        _code_cache[name] = source_analysis(_source(name))[0]
    return _code_cache[name]


def _is_package(name: str) -> bool:
    path = module_file(name)
    return bool(path) and os.path.basename(path) == "__init__.py"


def local_imports(name: str, packages: Sequence[str]) -> tuple[str, ...]:
    """Modules of ``packages`` that module ``name`` imports anywhere in its body (imports inside
    functions included: that is where stages import what only a running task needs), with the
    parent packages of each (their ``__init__`` runs too)."""
    key = (name, tuple(packages))
    if key in _imports_cache:
        return _imports_cache[key]
    _, statements = source_analysis(_source(name))
    here = name if _is_package(name) else name.rpartition(".")[0]
    found: set[str] = set()
    for level, from_module, names in statements:
        if level == 0 and from_module is None:  # import a, b.c
            targets = list(names)
        else:
            if level:
                base = here.split(".")[: len(here.split(".")) - level + 1]
                module = ".".join(base + ([from_module] if from_module else []))
            else:
                module = from_module or ""
            # `from pkg import sub` names a submodule when such a file exists
            targets = [module] + [f"{module}.{alias}" for alias in names
                                  if module.split(".")[0] in packages and module_file(f"{module}.{alias}")]
        for target in targets:
            parts = target.split(".")
            if parts[0] in packages:
                found.update(".".join(parts[:k]) for k in range(1, len(parts) + 1))
    out = tuple(sorted(m for m in found if module_file(m) and m != name))
    _imports_cache[key] = out
    return out


def module_closure(roots: Iterable[str], packages: Sequence[str]) -> list[str]:
    """``roots`` and every project-local module they import, transitively, sorted."""
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo.extend(local_imports(name, packages))
    return sorted(seen)


def code_digests(roots: Iterable[str], packages: Sequence[str]) -> dict[str, str]:
    """Source file (relative to its package root, e.g. ``stages/graphs.py``) -> digest, for the
    closure of ``roots``: what `explain` names when a stage's code changed."""
    out = {}
    for name in module_closure(roots, packages):
        path = module_file(name)
        rel = "/".join(name.split(".")) + ("/__init__.py" if os.path.basename(path) == "__init__.py" else ".py")
        out[rel] = module_digest(name)
    source_analysis.save()
    return out


def module_name(path: str) -> str:
    """``stages/perception/__init__.py`` -> ``stages.perception`` (the inverse of code_digests' keys)."""
    rel = path[: -len("/__init__.py")] if path.endswith("/__init__.py") else path[: -len(".py")]
    return rel.replace("/", ".")


def stale_code(expected: Mapping[str, str]) -> list[str]:
    """The files of ``expected`` (code_digests of the planning process) whose code differs from
    what this process runs.  A process hashes a module the first time it is asked and keeps
    that digest: in a long-lived worker that is the code it imported, so a module edited on
    disk afterwards is reported here although the file itself now matches."""
    out = []
    for path, want in sorted(expected.items()):
        try:
            have = module_digest(module_name(path))
        except FingerprintError:
            have = None
        if have != want:
            out.append(path)
    return out


def code_hash(module_names: Iterable[str]) -> str:
    """Hash of the named modules' source, docstrings and comments excluded."""
    parts = [f"{name}:{module_digest(name)}" for name in sorted(set(module_names))]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def forget_code(module_names: Iterable[str] | None = None) -> None:
    """Drop cached code hashes (after editing a module in a running process, e.g. in tests)."""
    if module_names is None:
        _code_cache.clear()
        _imports_cache.clear()
    for name in module_names or ():
        _code_cache.pop(name, None)
        for key in [k for k in _imports_cache if k[0] == name]:
            _imports_cache.pop(key, None)


def _strip_docstrings_tree(tree: ast.AST) -> str:
    """The AST dump without docstrings (modifies ``tree``)."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, annotate_fields=False, include_attributes=False)


def fingerprint_inputs(*, stage: str, version: str, code: str, params: Any, backend: str | None,
                       schema_version: str, upstream: Iterable[tuple[str, str, str]],
                       params_normalized: bool = False) -> dict:
    """The dict that is hashed (plain JSON types); stored in the manifest so `explain` can diff it."""
    return {
        "stage": stage,
        "version": version,
        "code": code,
        "params": params if params_normalized else normalize(params, f"{stage}.params"),
        "backend": backend,
        "schema_version": schema_version,
        "upstream": sorted([list(u) for u in upstream]),
    }


# json's own quoting of one string with ensure_ascii (the C implementation when available)
_quote = json.encoder.encode_basestring_ascii


class FingerprintTemplate:
    """`fingerprint_of` for many nodes of one stage: everything but ``upstream`` is the same, so
    its canonical JSON is built once and only the upstream list is encoded per node (the same
    string, hence the same fingerprint, as `fingerprint_of(fingerprint_inputs(...))`)."""

    def __init__(self, *, stage: str, version: str, code: str, params: Any, backend: str | None,
                 schema_version: str):
        dump = lambda v: json.dumps(v, sort_keys=True, separators=(",", ":"), ensure_ascii=True)  # noqa: E731
        self._head = (f'{{"backend":{dump(backend)},"code":{dump(code)},"params":{dump(params)},'
                      f'"schema_version":{dump(schema_version)},"stage":{dump(stage)},"upstream":')
        self._tail = f',"version":{dump(version)}}}'
        self._fields = dict(stage=stage, version=version, code=code, params=params, backend=backend,
                            schema_version=schema_version)

    def fingerprint(self, upstream: Sequence[tuple[str, str, str]]) -> tuple[str, tuple]:
        """(fingerprint, the sorted upstream that was hashed) of one node."""
        ups = tuple(sorted(upstream)) if len(upstream) > 1 else tuple(upstream)
        # json.dumps of a list of string triples, written out: the C string encoder gives the
        # same bytes as the generic encoder at a fraction of the cost per node
        body = ",".join(["[" + _quote(a) + "," + _quote(b) + "," + _quote(c) + "]" for a, b, c in ups])
        blob = self._head + "[" + body + "]" + self._tail
        return hashlib.sha256(blob.encode()).hexdigest(), ups

    def inputs(self, hashed_upstream: Sequence[tuple[str, str, str]]) -> dict:
        """`fingerprint_inputs(...)` of a node, from the upstream `fingerprint` returned."""
        return {**self._fields, "upstream": [list(u) for u in hashed_upstream]}

    def __call__(self, upstream: Sequence[tuple[str, str, str]]) -> tuple[str, dict]:
        """(fingerprint, inputs) of one node."""
        fp, ups = self.fingerprint(upstream)
        return fp, self.inputs(ups)


def fingerprint_of(inputs: Mapping[str, Any]) -> str:
    """sha256 of `fingerprint_inputs(...)`, which is already plain JSON (no second normalisation:
    this runs once per (stage, clip), 16,000 times for 2,000 clips)."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, separators=(",", ":"),
                                     ensure_ascii=True).encode()).hexdigest()


class FileIdentity:
    """Content digests of source files, cached by (path, size, mtime or ETag).

    The cache is a dict persisted by the caller (JSON-able); identity lookups
    are thread-safe so Dask threads can share one instance.
    """

    BLOCK = 8 << 20

    def __init__(self, cache: MutableMapping[str, str] | None = None, storage_options: Mapping | None = None):
        self.cache = cache if cache is not None else {}
        self.storage_options = dict(storage_options or {})
        self._lock = threading.Lock()

    def __call__(self, path: str) -> str:
        path = str(path)
        if "://" not in path:  # local file: one stat, the same key as fsspec's info() gives
            try:
                st = os.stat(path)
            except FileNotFoundError:
                raise FileNotFoundError(f"source file not found: {path}") from None
            key = f"{path}|{st.st_size}|{st.st_mtime}"
            with self._lock:
                cached = self.cache.get(key)
            if cached:
                return cached
        fs, p = fsspec.core.url_to_fs(path, **self.storage_options)
        try:
            info = fs.info(p)
        except FileNotFoundError:
            raise FileNotFoundError(f"source file not found: {path}") from None
        stamp = info.get("ETag") or info.get("mtime") or info.get("LastModified") or info.get("created")
        key = f"{path}|{info.get('size')}|{stamp}"
        with self._lock:
            cached = self.cache.get(key)
        if cached:
            return cached
        h = hashlib.sha256()
        with fs.open(p, "rb") as f:
            while chunk := f.read(self.BLOCK):
                h.update(chunk)
        value = h.hexdigest()
        with self._lock:
            self.cache[key] = value
        return value


def stable_seed(*parts: Any) -> int:
    """A 32-bit seed from values (never Python's randomised hash())."""
    return int(hashlib.sha256(canonical_json(list(parts)).encode()).hexdigest()[:8], 16)


def host_identity() -> dict:
    import platform
    import socket
    return {"host": socket.gethostname(), "pid": os.getpid(), "python": platform.python_version()}
