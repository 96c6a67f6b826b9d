"""The staleness matrix: what a change makes stale, and what `explain` says about it."""
from __future__ import annotations

import os

import numpy as np

from pipeline.plan import FRESH


def planned(project, **kw):
    return sorted((t.stage, t.clip_id) for t in project.plan(**kw).tasks)


CORE = ["parse", "square", "total", "report"]


def test_first_run_then_no_change_plans_nothing(toy):
    project = toy.project()
    assert len(project.plan(only=CORE).tasks) == 3 + 3 + 1 + 3
    report = project.run(only=CORE, scheduler="sync")
    assert report.ok and len(report.executed) == 10
    assert toy.project().plan(only=CORE).tasks == []


def test_param_change_invalidates_stage_and_downstream_only(toy):
    toy.project().run(only=CORE, scheduler="sync")
    project = toy.project(square={"params": {"offset": 2.0}})
    # square for all clips, total (fan-in over train clips), report for all clips; parse untouched
    assert planned(project, only=CORE) == sorted(
        [("square", c) for c in ("a", "b", "c_test")] + [("total", "_all")] + [("report", c) for c in ("a", "b", "c_test")])
    lines = project.explain("square", "a")
    assert any("param 'offset' changed: 0.0 -> 2.0" in line for line in lines)
    deep = "\n".join(project.explain("report", "b"))
    assert "upstream total/_all changed" in deep and "param 'offset' changed" in deep


def test_stage_version_bump_invalidates_downstream(toy):
    toy.project().run(only=CORE, scheduler="sync")
    toy.edit_stage_source("project", 'Stage("parse", parse, version="1"', 'Stage("parse", parse, version="2"')
    project = toy.project()
    assert {s for s, _ in planned(project, only=CORE)} == set(CORE)
    assert any("stage version changed: '1' -> '2'" in line for line in project.explain("parse", "a"))


def test_source_edit_of_one_stage_invalidates_it_and_downstream(toy):
    toy.project().run(only=CORE + ["boom"], scheduler="sync")
    toy.edit_stage_source("square", "values ** 2 + ctx.params.offset", "values * values + ctx.params.offset")
    project = toy.project()
    stale = planned(project, only=CORE + ["boom"])
    assert {s for s, _ in stale} == {"square", "total", "report"}
    assert any(f"code: {toy.package}/square.py changed" in line for line in project.explain("square", "a"))


def test_edit_of_a_module_the_stage_imports_transitively_is_named(toy):
    toy.project().run(only=CORE + ["boom"], scheduler="sync")
    toy.edit_stage_source("units", "np.asarray(values, dtype=np.float64)", "np.asarray(values, dtype=float)")
    project = toy.project()
    assert {s for s, _ in planned(project, only=CORE + ["boom"])} == {"square", "total", "report"}
    lines = project.explain("square", "a")
    assert f"code: {toy.package}/units.py changed" in "\n".join(lines), lines
    assert not any("square.py" in line for line in lines)


def test_docstring_and_comment_edits_do_not_invalidate(toy):
    toy.project().run(only=CORE, scheduler="sync")
    toy.edit_stage_source("square", '"""The `square` toy stage', '"""The `square` toy stage (edited docs)')
    toy.edit_stage_source("square", "def square(ctx):\n", "def square(ctx):\n    # a new comment\n")
    assert toy.project().plan(only=CORE).tasks == []


def test_input_file_change_invalidates_everything_downstream_of_it(toy):
    toy.project().run(only=CORE, scheduler="sync")
    path = toy.write("b.txt", "4 5 6")
    project = toy.project()
    assert planned(project, only=CORE) == sorted(
        [("parse", "b"), ("square", "b"), ("total", "_all")] + [("report", c) for c in ("a", "b", "c_test")])
    assert any("source files of clip b changed" in line for line in project.explain("parse", "b"))
    # touching a file without changing its content is not a change (content hash cached by identity)
    os.utime(path, (1e9, 1e9))
    toy.project().run(only=CORE, scheduler="sync")
    os.utime(path, None)
    assert toy.project().plan(only=CORE).tasks == []


def test_fan_in_stale_when_one_clip_changes_and_only_train_clips_count(toy):
    toy.project().run(only=CORE, scheduler="sync")
    toy.write("c_test.txt", "7")  # a test clip: not an input of `total` (splits=("train",))
    stale = planned(toy.project(), only=["total"])
    assert stale == []
    toy.write("a.txt", "1 2 3 4")
    project = toy.project()
    assert ("total", "_all") in planned(project, only=CORE)
    explanation = "\n".join(project.explain("total"))
    assert "upstream square/a changed" in explanation and "source files of clip a changed" in explanation


def test_fan_in_has_no_cap_on_inputs(toy):
    for i in range(300):
        toy.write(f"x{i:03d}.txt", str(i))
    project = toy.project()
    node = project.nodes(stages=["total"])[("total", "_all")]
    assert len([u for u in node.inputs["upstream"] if u[0] == "square"]) == 302
    report = project.run(only=["parse", "square", "total"], scheduler="sync")
    assert report.ok
    assert len(project.reader("total").json("total")["clips"]) == 302


def test_new_clip_is_missing_and_explained(toy):
    toy.project().run(only=CORE, scheduler="sync")
    toy.write("d.txt", "9")
    project = toy.project()
    assert ("parse", "d") in planned(project, only=CORE)
    assert "output is missing" in project.explain("parse", "d")[0]
    states = project.status()
    assert states["parse"][FRESH] == 3 and states["parse"]["missing"] == 1


def test_until_runs_exactly_the_needed_stages(toy):
    project = toy.project()
    plan = project.plan(until="square")
    assert plan.stages == ["parse", "square"]
    report = project.run(until="report", scheduler="sync")
    assert {r["stage"] for r in report.executed} == set(CORE)


def test_from_and_force(toy):
    project = toy.project()
    project.run(only=CORE, scheduler="sync")
    assert project.plan(from_="total").stages == ["total", "report"]
    forced = project.plan(only=CORE, force=["square"])
    assert {t.stage for t in forced.tasks} == {"square"}
    report = project.run(only=["square"], force=["square"], scheduler="sync")
    assert len(report.executed) == 3


def test_attrs_without_arrays_are_readable(toy):
    project = toy.project()
    project.run(only=["parse", "square"], scheduler="sync")
    assert project.reader("square", "a").attrs()["count"] == 3
    assert project.reader("parse", "a").attrs() == {}  # no zarr group at all


def test_a_source_facet_change_invalidates_only_the_stages_reading_it(toy):
    toy.write("a.tags", "stop")
    toy.project().run(only=CORE + ["tags"], scheduler="sync")
    toy.write("a.tags", "go")
    project = toy.project()
    assert planned(project, only=CORE + ["tags"]) == [("tags", "a")]
    assert any("the tags of clip a changed" in line for line in project.explain("tags", "a"))
    # a media change reaches the facet too (its identity includes the media's)
    toy.write("b.txt", "1")
    assert ("tags", "b") in planned(toy.project(), only=["tags"])


def test_an_execution_knob_change_makes_nothing_stale(toy):
    toy.project().run(only=CORE, scheduler="sync")
    assert toy.project(square={"params": {"chunk": 2}}).plan(only=CORE).tasks == []


def _no_staging_left(project, stage):
    base = project.store.path(stage)
    return [n for clip in os.listdir(base) for n in os.listdir(os.path.join(base, clip)) if n.startswith(".")]


def test_a_forced_rebuild_that_fails_keeps_the_previous_artifact(toy, monkeypatch):
    project = toy.project()
    assert project.run(only=["parse", "square"], scheduler="sync").ok
    before = {c: project.reader("square", c).manifest["created"] for c in ("a", "b", "c_test")}
    monkeypatch.setenv("TOY_SQUARE_FAILS", "1")
    report = project.run(only=["square"], force=["square"], scheduler="sync")
    assert not report.ok and len(report.failures) == 3
    monkeypatch.delenv("TOY_SQUARE_FAILS")
    assert toy.project().status()["square"][FRESH] == 3
    reader = project.reader("square", "a")
    assert reader.manifest["created"] == before["a"]
    np.testing.assert_array_equal(reader.array("squares")[:], [1.0, 4.0, 9.0])
    assert project.store.failure("square", "a", reader.fingerprint) is None
    assert _no_staging_left(project, "square") == []
    # a forced rebuild that succeeds replaces it in place
    assert project.run(only=["square"], force=["square"], scheduler="sync").ok
    reader = project.reader("square", "a")
    assert reader.manifest["created"] > before["a"]
    np.testing.assert_array_equal(reader.array("squares")[:], [1.0, 4.0, 9.0])
    assert _no_staging_left(project, "square") == []


def test_replacing_a_weights_file_in_place_makes_the_stage_stale(toy):
    import time

    import pytest

    from pipeline.errors import CatalogError

    weights = toy.root / "w.bin"
    weights.write_bytes(b"model v1")
    toy.project(square={"params": {"weights": str(weights)}}).run(only=CORE, scheduler="sync")
    assert toy.project(square={"params": {"weights": str(weights)}}).plan(only=CORE).tasks == []
    os.utime(weights, (time.time() + 5, time.time() + 5))  # touched, same bytes: not a change
    assert toy.project(square={"params": {"weights": str(weights)}}).plan(only=CORE).tasks == []
    weights.write_bytes(b"model v2")  # same path, new content
    project = toy.project(square={"params": {"weights": str(weights)}})
    assert {s for s, _ in planned(project, only=CORE)} == {"square", "total", "report"}
    assert any("param '@content' changed" in line for line in project.explain("square", "a"))
    with pytest.raises(CatalogError, match="square.params.weights"):
        toy.project(square={"params": {"weights": str(toy.root / "missing.bin")}})


def test_the_torch_hub_file_path_is_known_without_torch(monkeypatch, tmp_path):
    import torch
    from torchvision.models import detection as tvd

    from stages.perception.detection import OFFICIAL_FILES, hub_weights_path

    assert OFFICIAL_FILES == {"maskrcnn_resnet50_fpn": os.path.basename(tvd.MaskRCNN_ResNet50_FPN_Weights.COCO_V1.url),
                              "maskrcnn_resnet50_fpn_v2":
                                  os.path.basename(tvd.MaskRCNN_ResNet50_FPN_V2_Weights.COCO_V1.url)}
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    assert hub_weights_path("maskrcnn_resnet50_fpn") == os.path.join(torch.hub.get_dir(), "checkpoints",
                                                                     OFFICIAL_FILES["maskrcnn_resnet50_fpn"])
