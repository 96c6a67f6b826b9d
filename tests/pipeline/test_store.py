"""The real store on a temporary directory: what it refuses, and how locks and JSON behave."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import PipelineError
from pipeline.store import FAILURE, LOCK_SUFFIX, MANIFEST, Store



@pytest.fixture
def store(tmp_path):
    return Store(str(tmp_path / "store"))


def test_json_refuses_values_that_are_not_json(store, tmp_path):
    path = store.path("s", "c", "fp", MANIFEST)
    store.write_json(path, {"n": np.int64(3), "t": (1, 2), "x": np.float32(0.5)})
    assert store.read_json(path) == {"n": 3, "t": [1, 2], "x": 0.5}
    with pytest.raises(PipelineError, match="cannot write JSON"):
        store.write_json(path, {"obj": object()})
    assert store.read_json(path)["n"] == 3  # the previous file is untouched


def test_write_array_refuses_chunks_of_the_wrong_length(store):
    writer = store.writer("s", "c", "fp", "1")
    with pytest.raises(PipelineError, match="has 3 dimensions .* chunks \\(4, 4\\) has 2"):
        writer.write_array("a", np.zeros((4, 4, 2)), chunks=(4, 4))
    writer.write_array("b", np.arange(12).reshape(3, 4), chunks=(2, 100))
    assert writer.arrays["b"].chunks == (2, 4)


def test_corrupt_json_is_a_clear_error(store, tmp_path):
    path = store.path("s", "c", "fp", MANIFEST)
    store.write_json(path, {"ok": True})
    with open(path, "w") as f:
        f.write("{broken")
    with pytest.raises(PipelineError, match="corrupt JSON"):
        store.read_json(path)


def populate_for_lookup(store):
    """fresh (a), failed (b), stale (c: only an older fingerprint), missing (d: nothing but a lock
    and a staging folder), absent (e: no folder at all)."""
    store.write_json(store.path("s", "a", "fa", MANIFEST), {"ok": True})
    store.write_json(store.path("s", "b", "fb", FAILURE), {"error": "x"})
    store.write_json(store.path("s", "c", "old", MANIFEST), {"ok": True})
    store.write_json(store.path("s", "d", ".staging-fd-1", MANIFEST), {"ok": True})
    store.write_json(store.path("s", "d", "fd-failed-only", FAILURE), {"error": "x"})
    for clip, fp, kind in [("a", "fa", "manifest"), ("b", "fb", "failure"), ("c", "old", "manifest"),
                           ("d", "fd-failed-only", "failure")]:
        store.index("s", clip, fp, kind)


WANTED = {"a": "fa", "b": "fb", "c": "fc", "d": "fd", "e": "fe"}
EXPECTED = {"a": "manifest", "b": "failure", "c": "other", "d": None, "e": None}


def test_lookup_tells_fresh_failed_stale_and_missing_apart(store):
    populate_for_lookup(store)
    with open(store.path("s", "d", "fd" + LOCK_SUFFIX), "w") as f:
        f.write("{}")
    assert store.lookup("s", WANTED) == EXPECTED
    assert store.lookup("never-ran", {"a": "fa"}) == {"a": None}


@pytest.mark.slow
def test_lookup_on_s3_answers_like_the_local_store(s3):
    s3_store = Store("s3://droid/lookup", {"endpoint_url": s3})
    populate_for_lookup(s3_store)
    assert s3_store.lookup("s", WANTED) == EXPECTED
