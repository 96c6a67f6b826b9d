"""The real store on a temporary directory: what it refuses, and how locks and JSON behave."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import PipelineError
from pipeline.store import MANIFEST, Store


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
