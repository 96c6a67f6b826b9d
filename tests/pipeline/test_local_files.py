"""pipeline.local_files.replace_file: a local file is replaced whole or left as it was."""
import pytest

from pipeline.local_files import replace_file


def test_replace_file_creates_then_replaces_and_leaves_nothing_beside_it(tmp_path):
    path = tmp_path / "sub" / "table.csv"
    replace_file(str(path), b"a,b\n1,2\n")
    assert path.read_bytes() == b"a,b\n1,2\n"
    replace_file(str(path), b"a,b\n3,4\n")
    assert path.read_bytes() == b"a,b\n3,4\n"
    assert [p.name for p in path.parent.iterdir()] == ["table.csv"]


def test_a_write_that_fails_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    path = tmp_path / "table.csv"
    path.write_bytes(b"old")
    with pytest.raises(TypeError):
        replace_file(str(path), "not bytes")   # raises after the temporary file is opened
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["table.csv"]
