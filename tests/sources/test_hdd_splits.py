"""HDD reader: train / val / test session lists, their errors, and the CAN table in the clip meta."""
from __future__ import annotations

import os
import shutil

import pandas as pd
import pytest

from schemas import hdd_layout as HL
from stages.sources import clips as C
from stages.sources import hdd as H
from stages.sources.errors import CatalogError
from tests.sources.hddfix import FOLDER_A, SESSION_A, SESSION_B
from tests.sources.localctx import make_env


def listing(root, tmp_path, **kw):
    env = make_env(tmp_path / "wd", tmp_path)
    return H.HddSource(H.HddParams(root=str(root), clip_seconds=10, **kw), env).clips()


def split_of(clips):
    out = {}
    for c in clips:
        out.setdefault(c.session, set()).add(c.split)
    return out


@pytest.fixture
def release(hdd_release, tmp_path):
    """A private copy of the shared release that a test may edit."""
    root = tmp_path / "rel"
    shutil.copytree(hdd_release, root)
    return root


def _write(path, *lines):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{x}\n" for x in lines))


def test_no_val_file_means_no_val_split(hdd_release, tmp_path):
    assert not os.path.exists(os.path.join(hdd_release, HL.SPLIT_FILES["val"]))
    assert split_of(listing(hdd_release, tmp_path)) == {SESSION_A: {"train"}, SESSION_B: {"test"}}


def test_val_split_from_the_default_file(release, tmp_path):
    _write(release / "splits" / "test.txt")  # empty test list
    _write(release / "splits" / "val.txt", SESSION_B)
    clips = listing(release, tmp_path)
    assert split_of(clips) == {SESSION_A: {"train"}, SESSION_B: {"val"}}
    # the split is part of the labels facet, not of the media identity
    before = {c.clip_id: c for c in listing(release, tmp_path, train_sessions=(SESSION_A,),
                                            test_sessions=(SESSION_B,))}
    for c in clips:
        if c.session == SESSION_B:
            assert c.identity == before[c.clip_id].identity
            assert c.facets[C.LABELS_FACET] != before[c.clip_id].facets[C.LABELS_FACET]


def test_val_split_from_explicit_files_and_lists(release, tmp_path):
    lists = tmp_path / "lists"
    _write(lists / "tr.txt", SESSION_A)
    _write(lists / "va.txt", SESSION_B)
    clips = listing(release, tmp_path, splits={"train": str(lists / "tr.txt"), "val": str(lists / "va.txt")})
    assert split_of(clips) == {SESSION_A: {"train"}, SESSION_B: {"val"}}
    clips = listing(release, tmp_path, train_sessions=(SESSION_B,), val_sessions=(SESSION_A,))
    assert split_of(clips) == {SESSION_A: {"val"}, SESSION_B: {"train"}}
    clips = listing(release, tmp_path, val_sessions=(SESSION_A,), test_sessions=(SESSION_B,))
    assert split_of(clips) == {SESSION_A: {"val"}, SESSION_B: {"test"}}


def test_a_session_in_two_splits_is_an_error(release, tmp_path):
    val = release / "splits" / "val.txt"
    _write(val, SESSION_A)  # also in train.txt
    with pytest.raises(CatalogError, match=rf"key 'splits'.*session {SESSION_A} is in two splits, 'train' "
                                           rf"\(.*train\.txt\) and 'val' \(.*val\.txt\)"):
        listing(release, tmp_path)
    with pytest.raises(CatalogError, match=rf"session {SESSION_B} is in two splits, 'val' \(val_sessions\) "
                                           rf"and 'test' \(test_sessions\)"):
        listing(release, tmp_path, train_sessions=(SESSION_A,), val_sessions=(SESSION_B,),
                test_sessions=(SESSION_B,))


def test_unknown_split_key_and_missing_required_list(release, tmp_path):
    lists = tmp_path / "lists"
    _write(lists / "tr.txt", SESSION_A)
    # the key is checked before its path: a typo is named even when the file is also missing
    with pytest.raises(CatalogError, match=r"key 'splits'.*unknown split 'validation'.*use train, val and test"):
        listing(release, tmp_path, splits={"train": str(lists / "tr.txt"), "validation": "nowhere.txt"})
    with pytest.raises(CatalogError, match=r"key 'splits\.val'.*does not exist"):
        listing(release, tmp_path, splits={"train": str(lists / "tr.txt"), "val": "nowhere.txt"})
    os.remove(release / "splits" / "test.txt")  # train and test stay required, val alone is optional
    with pytest.raises(CatalogError, match=r"key 'splits'.*session list for 'test' not found"):
        listing(release, tmp_path)


def test_can_table_is_in_the_meta_and_the_labels_facet(release, tmp_path):
    can = release / FOLDER_A / HL.CAN_FILE
    can.parent.mkdir(parents=True)
    pd.DataFrame({"frame": [0, 1], "timestamp_ms": [0, 33], "speed_mps": [5.0, 5.5],
                  "accel_mps2": [0.0, 0.1]}).to_parquet(can)
    clips = listing(release, tmp_path)
    assert {c.meta.can for c in clips if c.session == SESSION_A} == {str(can)}
    assert {c.meta.can for c in clips if c.session == SESSION_B} == {None}
    pd.DataFrame({"frame": [0, 1], "timestamp_ms": [0, 33], "speed_mps": [5.0, 0.5],
                  "accel_mps2": [0.0, -9.0]}).to_parquet(can)
    edited = {c.clip_id: c for c in listing(release, tmp_path)}
    for c in clips:
        e = edited[c.clip_id]
        assert e.identity == c.identity  # no perception cache is invalidated
        same_labels = e.facets[C.LABELS_FACET] == c.facets[C.LABELS_FACET]
        assert same_labels == (c.session == SESSION_B), c.clip_id


def test_a_bad_hdd_root_is_one_line_and_exit_code_1_through_the_cli(tmp_path):
    import subprocess
    import sys

    import yaml

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    (tmp_path / "empty").mkdir()
    (tmp_path / "splits").mkdir()
    catalog = tmp_path / "catalog.yaml"
    catalog.write_text(yaml.safe_dump({"store": str(tmp_path / "store"),
                                       "sources": {"hdd": {"kind": "hdd", "root": str(tmp_path / "empty"),
                                                           "train_sessions": ["201706061647"]}}}))
    out = subprocess.run([sys.executable, "-c", "from pipeline.cli import main; main()", "status", "--catalog",
                          str(catalog)], cwd=repo, env={**os.environ, "PYTHONPATH": repo}, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 1, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no session folders match" in lines[0] and "Traceback" not in out.stderr
