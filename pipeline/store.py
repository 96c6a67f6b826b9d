"""The artifact store: ``{root}/{stage}/{clip_id}/{fingerprint}/`` on any fsspec filesystem.

Layout of one artifact::

    {fingerprint}/
      <name>.parquet ...      tables (schema metadata: fingerprint, stage, schema_version)
      data.zarr/              one Zarr v3 group: arrays with explicit chunks + zstd, group attrs
      <name>.json, files ...  small JSON documents and opaque files (checkpoints)
      _manifest.json          written LAST: the commit marker
      _failure.json           instead of a manifest when the stage raised
    {fingerprint}.lock        held while an artifact is being built

No manifest = no artifact: readers refuse to open an artifact without one, so
a writer killed half-way is invisible.  Manifests are written atomically
(rename on local disk, one PUT on object stores).  A lock file per artifact
keeps two concurrent runs from building the same artifact (see `Store.acquire`):
created exclusively, refreshed by a heartbeat, broken when its owner process is
gone (same host) or its heartbeat is older than ``LOCK_TIMEOUT_S``.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Mapping

import fsspec
import pyarrow as pa
import pyarrow.parquet as pq
from fsspec.implementations.local import LocalFileSystem

from pipeline.errors import ArtifactMissingError, LockError, PipelineError

MANIFEST = "_manifest.json"
FAILURE = "_failure.json"
ZARR_GROUP = "data.zarr"
LOCK_SUFFIX = ".lock"
# object stores: `{stage}/@index/{clip_id}/{fingerprint}.{manifest|failure}`, one empty object per
# committed artifact or failure record, so `status` lists these and never the Zarr chunks ('@' is
# not allowed in clip ids, so the name cannot clash)
INDEX = "@index"
HEARTBEAT_S = 5.0        # how often a lock's owner refreshes it
LOCK_TIMEOUT_S = 180.0   # a lock not refreshed for this long is broken (its host died)


def zarr_compressor(dtype="uint8") -> "object":
    """zstd via Blosc.  Single-byte data (images, label maps, masks) gains nothing from
    shuffling and zstd level 1 is ~2x faster there than level 3 with bit-shuffle while
    compressing as well (measured on 640x360 frames); wider types get byte shuffle."""
    import numpy as np
    import zarr
    if np.dtype(dtype).itemsize == 1:
        return zarr.codecs.BloscCodec(cname="zstd", clevel=1, shuffle="noshuffle")
    return zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")


class Store:
    """Root of the artifact store.  Picklable (the filesystem is re-created on unpickle)."""

    def __init__(self, url: str, options: Mapping[str, Any] | None = None):
        self.url = url.rstrip("/")
        self.options = dict(options or {})
        self._connect()

    def _connect(self) -> None:
        self.fs, self.root = fsspec.core.url_to_fs(self.url, **self.options)
        self.root = self.root.rstrip("/")
        self.is_local = isinstance(self.fs, LocalFileSystem)

    def __getstate__(self):
        return {"url": self.url, "options": self.options}

    def __setstate__(self, state):
        self.url, self.options = state["url"], state["options"]
        self._connect()

    # ---- paths (private to pipeline/) -------------------------------------------------
    def path(self, *parts: str) -> str:
        return "/".join([self.root, *parts])

    def full_url(self, path: str) -> str:
        if self.is_local:
            return path
        protocol = self.url.split("://", 1)[0]
        return f"{protocol}://{path}"

    def artifact_dir(self, stage: str, clip_id: str, fingerprint: str) -> str:
        return self.path(stage, clip_id, fingerprint)

    # ---- JSON helpers ---------------------------------------------------------------
    def read_json(self, path: str) -> Any | None:
        try:
            with self.fs.open(path, "rb") as f:
                return json.loads(f.read().decode())
        except FileNotFoundError:
            return None
        except json.JSONDecodeError as exc:
            raise PipelineError(f"{self.full_url(path)}: corrupt JSON ({exc})") from None

    def write_json(self, path: str, obj: Any) -> None:
        try:  # numpy scalars and tuples are JSON; anything else is an error, never its str()
            data = json.dumps(obj, indent=1, sort_keys=True, default=_json_default, allow_nan=True).encode()
        except (TypeError, ValueError) as exc:
            raise PipelineError(f"{self.full_url(path)}: cannot write JSON: {exc}") from None
        if self.is_local:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            tmp = f"{path}.tmp-{uuid.uuid4().hex}"
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)  # atomic: a reader sees the old file or the new one
        else:
            self.fs.pipe_file(path, data)  # one PUT: atomic on object stores

    # ---- listing (never reads data) ---------------------------------------------------
    def scan_stage(self, stage: str) -> dict[str, dict[str, set[str]]]:
        """clip_id -> fingerprint -> {"manifest", "failure", "lock"} from one listing of the stage."""
        out: dict[str, dict[str, set[str]]] = {}
        base = self.path(stage)
        if self.is_local:
            try:
                clips = list(os.scandir(base))
            except FileNotFoundError:
                return out
            for clip in clips:
                if not clip.is_dir():
                    continue
                entries = out.setdefault(clip.name, {})
                for entry in os.scandir(clip.path):
                    if entry.name.endswith(LOCK_SUFFIX):
                        entries.setdefault(entry.name[: -len(LOCK_SUFFIX)], set()).add("lock")
                    elif not entry.name.startswith("."):
                        try:
                            names = os.listdir(entry.path)  # one call answers both questions
                        except NotADirectoryError:
                            continue
                        kinds = entries.setdefault(entry.name, set())
                        if MANIFEST in names:
                            kinds.add("manifest")
                        if FAILURE in names:
                            kinds.add("failure")
            return out
        indexed = self._scan_index(stage)
        if indexed is not None:
            return indexed
        try:  # a store written before the index existed: list everything once
            paths = self.fs.find(base)
        except FileNotFoundError:
            return out
        prefix = base.rstrip("/") + "/"
        for p in paths:
            rel = p[len(prefix):] if p.startswith(prefix) else p
            parts = rel.split("/")
            if len(parts) == 2 and parts[1].endswith(LOCK_SUFFIX):
                out.setdefault(parts[0], {}).setdefault(parts[1][: -len(LOCK_SUFFIX)], set()).add("lock")
            elif len(parts) == 3 and parts[2] in (MANIFEST, FAILURE) and not parts[1].startswith("."):
                kind = "manifest" if parts[2] == MANIFEST else "failure"
                out.setdefault(parts[0], {}).setdefault(parts[1], set()).add(kind)
        return out

    def lookup(self, stage: str, wanted: Mapping[str, str]) -> dict[str, str | None]:
        """For each clip_id -> fingerprint in ``wanted``: "manifest" or "failure" at that fingerprint,
        "other" when only another fingerprint has a manifest, or None.

        Locally this probes the wanted paths (one stat for a fresh artifact) instead of listing
        every fingerprint folder of every clip: at 100,000 clips the listing was most of `status`.
        Object stores answer from one listing of the stage (`scan_stage`)."""
        out: dict[str, str | None] = {}
        if not self.is_local:
            listing = self.scan_stage(stage)
            for clip_id, fingerprint in wanted.items():
                found = listing.get(clip_id, {})
                kinds = found.get(fingerprint, ())
                if "manifest" in kinds:
                    out[clip_id] = "manifest"
                elif "failure" in kinds:
                    out[clip_id] = "failure"
                elif any("manifest" in k for k in found.values()):
                    out[clip_id] = "other"
                else:
                    out[clip_id] = None
            return out
        base = self.path(stage) + os.sep
        exists, sep = os.path.exists, os.sep
        for clip_id, fingerprint in wanted.items():
            folder = base + clip_id + sep
            if exists(folder + fingerprint + sep + MANIFEST):
                out[clip_id] = "manifest"
            elif exists(folder + fingerprint + sep + FAILURE):
                out[clip_id] = "failure"
            else:
                out[clip_id] = self._other_manifest(folder, fingerprint)
        return out

    @staticmethod
    def _other_manifest(folder: str, fingerprint: str) -> str | None:
        try:
            names = os.listdir(folder)
        except (FileNotFoundError, NotADirectoryError):
            return None
        for name in names:
            if name != fingerprint and not name.startswith(".") and not name.endswith(LOCK_SUFFIX) \
                    and os.path.exists(os.path.join(folder, name, MANIFEST)):
                return "other"
        return None

    def _index_key(self, stage: str, clip_id: str, fingerprint: str, kind: str) -> str:
        return self.path(stage, INDEX, clip_id, f"{fingerprint}.{kind}")

    def index(self, stage: str, clip_id: str, fingerprint: str, kind: str, present: bool = True) -> None:
        """Record (or drop) a manifest / failure in the object-store index; nothing locally."""
        if self.is_local:
            return
        key = self._index_key(stage, clip_id, fingerprint, kind)
        if present:
            self.fs.pipe_file(key, b"")
        else:
            try:
                self.fs.rm(key)
            except FileNotFoundError:
                pass

    def _scan_index(self, stage: str) -> dict[str, dict[str, set[str]]] | None:
        """scan_stage from the index (one listing of small keys), or None if the stage has none."""
        base = self.path(stage, INDEX)
        try:
            keys = self.fs.find(base)
        except FileNotFoundError:
            return None
        if not keys:
            return None
        out: dict[str, dict[str, set[str]]] = {}
        prefix = base.rstrip("/") + "/"
        for key in keys:
            rel = key[len(prefix):] if key.startswith(prefix) else key
            parts = rel.split("/")
            if len(parts) != 2 or "." not in parts[1]:
                continue
            fp, kind = parts[1].rsplit(".", 1)
            if kind in ("manifest", "failure", "lock"):
                out.setdefault(parts[0], {}).setdefault(fp, set()).add(kind)
        return out

    def manifest(self, stage: str, clip_id: str, fingerprint: str) -> dict | None:
        return self.read_json(f"{self.artifact_dir(stage, clip_id, fingerprint)}/{MANIFEST}")

    def failure(self, stage: str, clip_id: str, fingerprint: str) -> dict | None:
        return self.read_json(f"{self.artifact_dir(stage, clip_id, fingerprint)}/{FAILURE}")

    def manifests(self, stage: str, clip_id: str) -> list[dict]:
        """Every committed manifest of (stage, clip), newest first."""
        found = []
        for fp, kinds in self.scan_stage_clip(stage, clip_id).items():
            if "manifest" in kinds:
                m = self.manifest(stage, clip_id, fp)
                if m:
                    found.append(m)
        return sorted(found, key=lambda m: m.get("created", 0), reverse=True)

    def scan_stage_clip(self, stage: str, clip_id: str) -> dict[str, set[str]]:
        base = self.path(stage, clip_id)
        out: dict[str, set[str]] = {}
        try:
            names = self.fs.ls(base, detail=False)
        except FileNotFoundError:
            return out
        for p in names:
            name = p.rstrip("/").rsplit("/", 1)[-1]
            if name.endswith(LOCK_SUFFIX) or name.startswith("."):
                continue
            kinds = out.setdefault(name, set())
            if self.fs.exists(f"{base}/{name}/{MANIFEST}"):
                kinds.add("manifest")
            if self.fs.exists(f"{base}/{name}/{FAILURE}"):
                kinds.add("failure")
        return out

    # ---- artifacts ------------------------------------------------------------------
    def reader(self, stage: str, clip_id: str, fingerprint: str) -> "Reader":
        manifest = self.manifest(stage, clip_id, fingerprint)
        if manifest is None:
            raise ArtifactMissingError(stage, clip_id, fingerprint)
        return Reader(self, stage, clip_id, fingerprint, manifest)

    def writer(self, stage: str, clip_id: str, fingerprint: str, schema_version: str,
               directory: str | None = None) -> "Writer":
        """A writer into the artifact's directory, or into ``directory`` (a staging folder)."""
        return Writer(self, stage, clip_id, fingerprint, schema_version, directory)

    def staging_dir(self, stage: str, clip_id: str, fingerprint: str, token: str) -> str:
        """Where a forced rebuild is written before it replaces the committed artifact (listings
        skip names starting with a dot, so it is never mistaken for an artifact)."""
        return self.path(stage, clip_id, f".staging-{fingerprint}-{token}")

    def promote(self, staging: str, stage: str, clip_id: str, fingerprint: str) -> None:
        """Replace the committed artifact by the complete one in ``staging`` (committed there).

        Locally two renames swap the folders, so a reader finds the old artifact or the new
        one; the old files go last.  On object stores the old manifest is removed first (the
        artifact reads as missing, never as half old and half new), the new files are copied in,
        the manifest last, then the old files the new artifact does not have are removed."""
        final = self.artifact_dir(stage, clip_id, fingerprint)
        if self.is_local:
            old = self.path(stage, clip_id, f".replaced-{fingerprint}-{uuid.uuid4().hex}")
            if os.path.exists(final):
                os.rename(final, old)
            os.rename(staging, final)
            shutil.rmtree(old, ignore_errors=True)
            return
        new_files = [p for p in self.fs.find(staging)]
        rel = {p: p[len(staging.rstrip("/")) + 1:] for p in new_files}
        try:
            self.fs.rm(f"{final}/{MANIFEST}")
        except FileNotFoundError:
            pass
        for p in new_files:
            if rel[p] != MANIFEST:
                self.fs.copy(p, f"{final}/{rel[p]}")
        self.fs.copy(f"{staging}/{MANIFEST}", f"{final}/{MANIFEST}")
        self.index(stage, clip_id, fingerprint, "manifest")
        keep = set(rel.values())
        for p in self.fs.find(final):
            if p[len(final.rstrip("/")) + 1:] not in keep:
                self.fs.rm(p)
        self.fs.rm(staging, recursive=True)

    def clear(self, stage: str, clip_id: str, fingerprint: str) -> None:
        """Remove an artifact directory (leftovers of a killed attempt, or gc)."""
        d = self.artifact_dir(stage, clip_id, fingerprint)
        for kind in ("manifest", "failure"):  # first: the index never names a half-deleted artifact
            self.index(stage, clip_id, fingerprint, kind, present=False)
        if self.fs.exists(d):
            self.fs.rm(d, recursive=True)

    def size(self, stage: str, clip_id: str, fingerprint: str) -> int:
        try:
            return int(self.fs.du(self.artifact_dir(stage, clip_id, fingerprint)))
        except FileNotFoundError:
            return 0

    def write_failure(self, stage: str, clip_id: str, fingerprint: str, record: Mapping) -> None:
        self.write_json(f"{self.artifact_dir(stage, clip_id, fingerprint)}/{FAILURE}", dict(record))
        self.index(stage, clip_id, fingerprint, "failure")

    # ---- locks ------------------------------------------------------------------------
    # A lock is a small JSON file beside the artifact (host, pid, token, heartbeat time).  It is
    # created exclusively -- a hard link of a complete temp file locally (never visible empty),
    # a conditional PUT (If-None-Match: *) on object stores -- and its owner refreshes the
    # heartbeat every HEARTBEAT_S.  A lock whose heartbeat is older than `timeout_s`, or whose
    # owner process on this host is gone, is broken; one that cannot be read is held.
    def acquire(self, stage: str, clip_id: str, fingerprint: str, *, wait_s: float = 3600.0,
                timeout_s: float = LOCK_TIMEOUT_S, poll_s: float = 0.25) -> "ArtifactLock | None":
        """Lock the artifact for building.  Returns None if it got committed while we waited."""
        path = f"{self.artifact_dir(stage, clip_id, fingerprint)}{LOCK_SUFFIX}"
        token = {"host": socket.gethostname(), "pid": os.getpid(), "time": time.time(), "token": uuid.uuid4().hex}
        deadline = time.monotonic() + wait_s
        holder = None
        while True:
            token["time"] = time.time()
            if self._try_create(path, token):
                self.index(stage, clip_id, fingerprint, "lock")  # object stores: found by drop_dead_locks
                return ArtifactLock(self, path, token, (stage, clip_id, fingerprint)).start()
            if self.manifest(stage, clip_id, fingerprint) is not None:
                return None
            holder = self._read_lock(path)
            if holder is not None and _lock_is_stale(holder, timeout_s):
                self._remove_if_same(path, holder, (stage, clip_id, fingerprint))
                continue
            if time.monotonic() > deadline:
                who = f"host {holder.get('host')} pid {holder.get('pid')}" if holder else "another run"
                raise LockError(f"{stage}/{clip_id}: artifact {fingerprint[:12]} is being built by {who} "
                                f"for more than {wait_s:.0f} s; if that run is dead, delete {self.full_url(path)}")
            time.sleep(poll_s)

    def _read_lock(self, path: str) -> dict | None:
        """The lock's holder; a lock being written or unreadable counts as held (None = gone)."""
        try:
            # one GET: open() + read() on s3fs fails with FileExpired when the lock is replaced between
            # its HEAD and its GET (another run took it over), which racing runs do
            data = self.fs.cat_file(path)
        except FileNotFoundError:
            return None
        except OSError:  # changed or unreachable while read: held, look again at the next poll
            return {"unreadable": True, "time": time.time()}
        try:
            holder = json.loads(data.decode())
            if isinstance(holder, dict):
                return holder
        except (UnicodeDecodeError, json.JSONDecodeError):
            pass
        try:  # damaged: held until it is as old as a dead heartbeat
            written = self.fs.modified(path).timestamp()
        except (OSError, NotImplementedError, AttributeError, ValueError):
            written = time.time()
        return {"unreadable": True, "time": written}

    def _try_create(self, path: str, token: dict) -> bool:
        data = json.dumps(token).encode()
        if self.is_local:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            tmp = f"{path}.tmp-{token['token']}"
            with open(tmp, "wb") as f:
                f.write(data)
            try:
                os.link(tmp, path)  # atomic and exclusive: the lock appears complete or not at all
                return True
            except FileExistsError:
                return False
            finally:
                os.unlink(tmp)
        try:
            with self.fs.open(path, "xb") as f:  # conditional PUT: fails if the object exists
                f.write(data)
            return True
        except FileExistsError:
            return False
        except OSError as exc:  # s3fs reports a lost precondition as an OSError with 412
            if "412" in str(exc) or "PreconditionFailed" in str(exc):
                return False
            raise

    def _heartbeat(self, path: str, token: dict) -> bool:
        """Refresh our lock's time; False if it is no longer ours."""
        current = self._read_lock(path)
        if not current or current.get("token") != token["token"]:
            return False
        data = json.dumps({**token, "time": time.time()}).encode()
        if self.is_local:
            tmp = f"{path}.hb-{token['token']}"
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)  # atomic: a reader sees the old heartbeat or the new one
        else:
            self.fs.pipe_file(path, data)
        return True

    def _remove_if_same(self, path: str, holder: dict, artifact: tuple[str, str, str] | None = None) -> None:
        current = self._read_lock(path)
        if current and current.get("token") == holder.get("token"):
            try:
                self.fs.rm(path)
            except FileNotFoundError:
                pass
            if artifact is not None:
                self.index(*artifact, "lock", present=False)

    def drop_dead_locks(self, stage: str, committed: Mapping[str, str],
                        timeout_s: float = LOCK_TIMEOUT_S) -> int:
        """Remove the locks left beside committed artifacts (clip_id -> fingerprint) by a run that
        died between its commit and its release; a live owner's lock stays.  Returns how many."""
        if self.is_local:
            base, sep = self.path(stage) + os.sep, os.sep
            candidates = [cid for cid, fp in committed.items()
                          if os.path.exists(base + cid + sep + fp + LOCK_SUFFIX)]
        else:
            listing = self._scan_index(stage) or {}
            candidates = [cid for cid, fp in committed.items() if "lock" in listing.get(cid, {}).get(fp, ())]
        dropped = 0
        for clip_id in candidates:
            fingerprint = committed[clip_id]
            path = f"{self.artifact_dir(stage, clip_id, fingerprint)}{LOCK_SUFFIX}"
            holder = self._read_lock(path)
            if holder is None:
                self.index(stage, clip_id, fingerprint, "lock", present=False)
            elif _lock_is_stale(holder, timeout_s):
                self._remove_if_same(path, holder, (stage, clip_id, fingerprint))
                dropped += 1
        return dropped


def _lock_is_stale(holder: Mapping, timeout_s: float) -> bool:
    if time.time() - float(holder.get("time", 0)) > timeout_s:
        return True  # heartbeat stopped: its host died, or the process hangs
    if not holder.get("unreadable") and holder.get("host") == socket.gethostname():
        return not _process_alive(int(holder.get("pid", -1)))
    return False


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False  # owner died (e.g. a killed worker)
    except (PermissionError, ValueError, OverflowError):
        return True
    try:  # a killed child that nobody reaped yet is a zombie: dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


@dataclass
class ArtifactLock:
    store: Store
    path: str
    token: dict
    artifact: tuple[str, str, str] | None = None  # (stage, clip_id, fingerprint): its index key
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> "ArtifactLock":
        def beat():
            while not self._stop.wait(HEARTBEAT_S):
                try:
                    if not self.store._heartbeat(self.path, self.token):
                        return
                except Exception:  # a missed beat is retried; the lock only ages
                    continue
        self._thread = threading.Thread(target=beat, name=f"lock-heartbeat {self.path}", daemon=True)
        self._thread.start()
        return self

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.store._remove_if_same(self.path, self.token, self.artifact)


class Reader:
    """ArtifactReader over a committed artifact.  Picklable."""

    def __init__(self, store: Store, stage: str, clip_id: str, fingerprint: str, manifest: Mapping):
        self.store, self.stage, self.clip_id, self.fingerprint = store, stage, clip_id, fingerprint
        self.manifest = dict(manifest)
        self._group = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_group"] = None
        return state

    def __repr__(self) -> str:
        return f"Reader({self.stage}/{self.clip_id}/{self.fingerprint[:12]})"

    @property
    def _dir(self) -> str:
        return self.store.artifact_dir(self.stage, self.clip_id, self.fingerprint)

    def _file(self, name: str) -> str:
        return f"{self._dir}/{name}"

    def exists(self, name: str) -> bool:
        files = self.manifest.get("files", {})
        return name in files or f"{name}.parquet" in files or name in self.manifest.get("arrays", {}) \
            or f"{name}.json" in files

    def table(self, name: str, columns=None) -> pa.Table:
        path = self._file(f"{name}.parquet")
        if self.store.is_local:
            return pq.read_table(path, columns=columns)
        return pq.read_table(path, columns=columns, filesystem=self.store.fs)

    def _zarr(self):
        if self._group is None:
            import zarr
            self._group = zarr.open_group(_zarr_store(self.store, self._file(ZARR_GROUP), read_only=True), mode="r")
        return self._group

    def array(self, name: str):
        try:
            return self._zarr()[name]
        except KeyError:
            raise PipelineError(f"{self!r}: no array {name!r}; arrays: {sorted(self.manifest.get('arrays', {}))}") from None

    def attrs(self) -> dict:
        m = self.manifest
        if not (m.get("zarr_group") or m.get("arrays") or m.get("attrs")):
            return {}  # the manifest says there is no Zarr group: no need to ask the store
        return dict(self._zarr().attrs)

    def json(self, name: str) -> Any:
        return self.store.read_json(self._file(f"{name}.json"))

    def open(self, name: str):
        return self.store.fs.open(self._file(name), "rb")

    def local_path(self, name: str) -> str:
        if self.store.is_local:
            return self._file(name)
        cache = os.path.join(tempfile.gettempdir(), "pipeline-artifacts", self.stage, self.clip_id, self.fingerprint)
        target = os.path.join(cache, name)
        if not os.path.exists(target):
            os.makedirs(os.path.dirname(target), exist_ok=True)
            self.store.fs.get_file(self._file(name), target + ".part")
            os.replace(target + ".part", target)
        return target


class Writer:
    """ArtifactWriter into the artifact directory; `commit` writes the manifest last."""

    def __init__(self, store: Store, stage: str, clip_id: str, fingerprint: str, schema_version: str,
                 directory: str | None = None):
        self.store, self.stage, self.clip_id, self.fingerprint = store, stage, clip_id, fingerprint
        self.schema_version = schema_version
        self.dir = directory or store.artifact_dir(stage, clip_id, fingerprint)
        self.files: dict[str, dict] = {}
        self.arrays: dict[str, Any] = {}
        self._group = None
        if store.is_local:
            os.makedirs(self.dir, exist_ok=True)

    def _meta(self) -> dict[bytes, bytes]:
        return {b"fingerprint": self.fingerprint.encode(), b"stage": self.stage.encode(),
                b"clip_id": self.clip_id.encode(), b"schema_version": self.schema_version.encode()}

    def write_table(self, name: str, table: pa.Table, schema: pa.Schema | None = None) -> None:
        if schema is not None:
            missing = [n for n in schema.names if n not in table.column_names]
            if missing:
                raise PipelineError(f"{self.stage}/{self.clip_id}: table {name!r} lacks columns {missing} "
                                    f"required by its schema")
            extra = [n for n in table.column_names if n not in schema.names]
            table = table.select(schema.names + extra)
            try:
                table = table.cast(pa.schema(list(schema) + [table.schema.field(n) for n in extra],
                                             metadata=schema.metadata))
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                raise PipelineError(f"{self.stage}/{self.clip_id}: table {name!r} does not match its schema: {exc}") from None
        metadata = dict(table.schema.metadata or {})
        metadata.update(self._meta())
        table = table.replace_schema_metadata(metadata)
        path = f"{self.dir}/{name}.parquet"
        with self.store.fs.open(path, "wb") as f:
            pq.write_table(table, f, compression="zstd")
        self.files[f"{name}.parquet"] = {"rows": table.num_rows, "columns": table.column_names}

    def _zarr(self):
        if self._group is None:
            import zarr
            self._group = zarr.open_group(_zarr_store(self.store, f"{self.dir}/{ZARR_GROUP}"), mode="w")
            self._group.attrs.update({"fingerprint": self.fingerprint, "stage": self.stage,
                                      "schema_version": self.schema_version})
        return self._group

    def create_array(self, name: str, shape, dtype, chunks, fill_value=0, attrs: Mapping | None = None):
        arr = self._zarr().create_array(name=name, shape=tuple(int(s) for s in shape), dtype=dtype,
                                        chunks=tuple(int(c) for c in chunks), fill_value=fill_value,
                                        compressors=zarr_compressor(dtype))
        if attrs:
            arr.attrs.update(dict(attrs))
        self.arrays[name] = arr
        return arr

    def write_array(self, name: str, data, chunks=None, attrs: Mapping | None = None) -> None:
        import numpy as np
        data = np.asarray(data)
        if chunks is None:
            chunks = data.shape if data.ndim else ()
        if len(tuple(chunks)) != data.ndim:  # zip() would silently drop the extra axes
            raise PipelineError(f"{self.stage}/{self.clip_id}: array {name!r} has {data.ndim} dimensions "
                                f"{data.shape} but chunks {tuple(chunks)} has {len(tuple(chunks))}")
        chunks = tuple(max(1, min(int(c), int(s))) if s else 1 for c, s in zip(chunks, data.shape))
        arr = self.create_array(name, data.shape, data.dtype, chunks, attrs=attrs)
        if data.size:
            arr[...] = data

    def set_attrs(self, **attrs: Any) -> None:
        self._zarr().attrs.update(json.loads(json.dumps(attrs, default=_json_default)))

    def write_json(self, name: str, obj: Any) -> None:
        path = f"{self.dir}/{name}.json"
        self.store.fs.pipe_file(path, json.dumps(obj, indent=1, sort_keys=True, default=_json_default).encode())
        self.files[f"{name}.json"] = {}

    def write_bytes(self, name: str, data: bytes) -> None:
        self.store.fs.pipe_file(f"{self.dir}/{name}", bytes(data))
        self.files[name] = {}

    def write_file(self, name: str, local_path: str) -> None:
        self.store.fs.put_file(local_path, f"{self.dir}/{name}")
        self.files[name] = {}

    @property
    def has_zarr_group(self) -> bool:
        return self._group is not None

    def describe(self) -> tuple[dict, dict]:
        """(files, arrays) for the manifest, with sizes."""
        files = {}
        for name, info in self.files.items():
            try:
                size = int(self.store.fs.size(f"{self.dir}/{name}"))
            except FileNotFoundError:
                size = 0
            files[name] = {**info, "bytes": size}
        arrays = {n: {"shape": list(a.shape), "dtype": str(a.dtype), "chunks": list(a.chunks)}
                  for n, a in self.arrays.items()}
        return files, arrays

    def commit(self, manifest: Mapping) -> None:
        self.store.write_json(f"{self.dir}/{MANIFEST}", dict(manifest))
        if self.dir == self.store.artifact_dir(self.stage, self.clip_id, self.fingerprint):
            self.store.index(self.stage, self.clip_id, self.fingerprint, "manifest")  # after the manifest


def _zarr_store(store: Store, path: str, read_only: bool = False):
    import zarr
    if store.is_local:
        return zarr.storage.LocalStore(path, read_only=read_only)
    return zarr.storage.FsspecStore.from_url(store.full_url(path), storage_options=store.options,
                                             read_only=read_only)


def _json_default(value: Any) -> Any:
    import numpy as np
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")

