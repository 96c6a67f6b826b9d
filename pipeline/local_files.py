"""Local files written whole or not at all.

A reader, or a run killed while writing, sees the previous file or the new one, never a
part: the bytes go to a temporary file beside the target, which then replaces it in one
rename.  Used for the small local files the pipeline rewrites (source caches, the code
digest cache) and by projects for reports they rewrite in place.  Not for artifacts: the
store commits those with its own manifest (pipeline/store.py).
"""
from __future__ import annotations

import os
import uuid


def replace_file(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (its directory is created if missing)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
