"""Catalog validation: every error names the file, the key and what was expected."""
from __future__ import annotations

import pytest
import yaml

from pipeline.api import Project
from pipeline.errors import CatalogError, ClipIdError


def load(toy, raw, name="catalog.yaml"):
    path = toy.root / name
    path.write_text(yaml.safe_dump(raw) if not isinstance(raw, str) else raw)
    return Project.load(path, project_module=toy.module)


def error(toy, raw) -> str:
    with pytest.raises(CatalogError) as info:
        load(toy, raw)
    message = str(info.value)
    assert "catalog.yaml" in message
    return message


def test_valid_catalog_from_file_with_env_interpolation(toy, monkeypatch):
    monkeypatch.setenv("TOY_DATA", str(toy.data))
    raw = {"store": "./store", "sources": {"txt": {"kind": "files", "path": "${TOY_DATA}"}},
           "stages": {"parse": {"params": {"scale": 2}}}}
    project = load(toy, raw)
    assert project.catalog.store_url == str((toy.root / "store").resolve())
    assert project.catalog.stages["parse"].params.scale == 2.0
    assert [c.clip_id for c in project.clips()] == ["a", "b", "c_test"]


def test_unknown_stage(toy):
    msg = error(toy, {**toy.catalog(), "stages": {"sqare": {}}})
    assert "stages.sqare" in msg and "did you mean 'square'" in msg


def test_unknown_param_and_mistyped_param(toy):
    msg = error(toy, toy.catalog(square={"params": {"ofset": 1}}))
    assert "stages.square.params.ofset" in msg and "did you mean 'offset'" in msg
    msg = error(toy, toy.catalog(square={"params": {"chunk": "four"}}))
    assert "stages.square.params.chunk" in msg and "expected an integer" in msg
    msg = error(toy, toy.catalog(square={"params": {"offset": True}}))
    assert "expected a number" in msg


def test_unknown_stage_key_device_and_backend(toy):
    assert "stages.square.parms" in error(toy, toy.catalog(square={"parms": {}}))
    assert "stages.square.device" in error(toy, toy.catalog(square={"device": "tpu"}))
    assert "has no backends" in error(toy, toy.catalog(square={"backend": "x"}))


def test_missing_source_path(toy):
    raw = toy.catalog()
    raw["sources"]["txt"]["path"] = str(toy.root / "nope")
    msg = error(toy, raw)
    assert "sources.txt.path" in msg and "not found" in msg


def test_unknown_source_kind_and_missing_sources(toy):
    raw = toy.catalog()
    raw["sources"]["txt"]["kind"] = "file"
    assert "did you mean 'files'" in error(toy, raw)
    assert "at least one source" in error(toy, {"store": "./s", "sources": {}})


def test_bad_store_url_and_top_level_key(toy):
    assert "unsupported URL" in error(toy, {**toy.catalog(), "store": "nosuchproto://x/y"})
    assert "did you mean 'stages'" in error(toy, {**toy.catalog(), "stagse": {}})


def test_missing_env_var_and_bad_yaml(toy, monkeypatch):
    monkeypatch.delenv("NOT_SET_ANYWHERE", raising=False)
    raw = toy.catalog()
    raw["store"] = "${NOT_SET_ANYWHERE}/store"
    assert "NOT_SET_ANYWHERE" in error(toy, raw)
    assert "not valid YAML" in error(toy, "store: [unclosed")


def test_yaml_is_loaded_safely(toy):
    msg = error(toy, "store: !!python/object/apply:os.system ['echo pwned']\n")
    assert "not valid YAML" in msg


@pytest.mark.parametrize("bad", ["a b", "../etc", "x..y", "a/b", "é"])
def test_invalid_clip_ids_are_rejected(toy, bad):
    (toy.data / "a.txt").unlink()
    toy.write(f"{bad}.txt".replace("/", "_") if "/" in bad else f"{bad}.txt", "1")
    if "/" in bad:  # a file name cannot hold '/', so test the validator directly
        from pipeline.api import validate_clip_id
        with pytest.raises(ClipIdError):
            validate_clip_id(bad)
        return
    with pytest.raises(ClipIdError) as info:
        toy.project().clips()
    assert repr(bad) in str(info.value)
