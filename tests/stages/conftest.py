"""The one SynthHDD end-to-end run that the train, score and evaluate tests share.

synth -> frames .. graphs (sim perception backends) -> labels -> train (the `mobile`
config on a shorter schedule than its preset) -> score -> evaluate -> report, through
`Project.from_dict(...).run(scheduler="sync")`, then train -> score -> evaluate again for the
second training seed on the same perception.  Built once per test session (about 19 minutes
on the slower kind of quiet 2-core machine here with one torch thread, as under `make test`:
perception 241 s, each training 370-410 s at 128 px, each scoring 45-60 s; under `make test` on
the faster kind 363 s for the first seed and 199 s for the second), so the expensive part of CI is paid once;
under `make test` (pytest-xdist, `--dist loadgroup`) one worker builds it and runs the tests that
read it while the other runs the rest of the suite (the two finished 50 s apart, README "Tests").

A test that uses it waits for the whole build, which beside another job (`make test` next to
`make demo`) took over 40 minutes; so those tests get E2E_TIMEOUT_S instead of the suite's
per-test timeout, which is there to catch hangs only.

Why the two seeds run one after the other in this process rather than side by side as two
`pipeline run` processes pinned to one core each: tried, it was no faster (each training took
720 s side by side; one `mobile` training alone on both cores took about 300 s at 160 px, and
scoring slowed the same way), and under `make test` the other core is the other worker's.

Why 26 sessions of 20 s rather than fewer, longer ones: held-out accuracy needs
many different scenes to train on.  On 8 sessions of 30 s the tiny model fits
the train windows (accuracy 0.81) but is at chance on the held-out sessions; on
24 x 20 s (18 train sessions) it generalises.  26 sessions keep 18 for training
beside 2 validation and 6 test sessions.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import pytest

E2E_SYNTH = {"kind": "synth", "sessions": 26, "seed": 0, "size": [320, 180], "fps": 10, "duration": 20,
             "test_fraction": 0.25, "val_fraction": 0.08}
# the demo's `mobile` + placebo (README "A pretrained backbone") on 40 + 90 steps of 8 windows
# instead of its 60 + 150, and at 128 px instead of 160 (training is 60 % of the suite's time;
# a 128 px frame costs 0.64 of a 160 px one), to keep the suite short; one DataLoader worker
# process.  30 + 65 steps was tried: seed 0's mean placebo delta on test2_mid was -0.051, outside
# test_train.PLACEBO_BOUND
E2E_TRAIN = {"config": "mobile", "augment": "placebo", "num_workers": 1, "stage1_iters": 40, "stage2_iters": 90,
             "model_overrides": {"input_size": 128}}
# learned properties are asserted for every one of these training seeds (synth_e2e is the first)
E2E_SEEDS = (0, 1)
# every seed scores what its tests read: Test1 predictions (every window, one forward each) and
# the one-frame-per-event sets' interventions with their placebos; the first seed also every
# 18th window, for the frame-level table.  The dense set (about ten times the interventions)
# feeds no e2e assertion, so no seed scores it here (the demo does: data_catalog.yaml).
E2E_FIRST_SEED_SCORE = {"chunk_size": 8, "windows": "test2", "frame_stride": 18}
E2E_LATER_SEED_SCORE = {"windows": "test2", "frame_stride": 0}
# the perception stages run on this many local Dask workers (synth_e2e); 2 = this machine's cores
PERCEPTION_WORKERS = 2
E2E_TIMEOUT_S = 5400   # CI's own limit: a loaded machine is slow, and only a hang should fail
E2E_FIXTURES = ("synth_e2e", "synth_e2e_seeds")


def pytest_collection_modifyitems(items):
    for item in items:
        if any(name in getattr(item, "fixturenames", ()) for name in E2E_FIXTURES):
            item.add_marker(pytest.mark.timeout(E2E_TIMEOUT_S))
            # under `pytest -n N --dist loadgroup` (make test) one worker builds the e2e run
            # once and runs every test that reads it, while the others run the rest
            item.add_marker(pytest.mark.xdist_group("synth_e2e"))


def e2e_catalog(root: Path) -> dict:
    return {
        "store": str(root / "cache"), "workdir": str(root / "work"),
        "sources": {"demo": dict(E2E_SYNTH)},
        "stages": {
            "frames": {"params": {"fps": 3, "perception_size": [320, 180]}},
            "tracks": {"backend": "sim"}, "segmentation": {"backend": "sim"}, "depth": {"backend": "sim"},
            "unproject": {"params": {"position": "center"}}, "graphs": {},
            "train": {"device": "cpu", "params": dict(E2E_TRAIN)},
            "score": {"params": dict(E2E_FIRST_SEED_SCORE)},
            "evaluate": {}, "report": {"params": {"samples": 3}},
        },
    }


@dataclass(frozen=True)
class E2ERun:
    project: object      # pipeline.api.Project
    root: Path           # holds catalog.yaml, cache/ (the store) and work/
    catalog: dict        # the catalog as a dict (a deep copy: edit freely)

    def catalog_copy(self) -> dict:
        return copy.deepcopy(self.catalog)


@pytest.fixture(scope="session")
def synth_e2e(tmp_path_factory) -> E2ERun:
    import torch
    import yaml

    from pipeline.api import Project
    from pipeline.stage import task_threads

    threads = torch.get_num_threads()
    torch.set_num_threads(task_threads())
    try:
        root = tmp_path_factory.mktemp("droid_e2e")
        raw = e2e_catalog(root)
        (root / "catalog.yaml").write_text(yaml.safe_dump(raw))
        project = Project.from_dict(raw, base_dir=str(root))
        # perception clip by clip on a two-worker Dask cluster on loopback (its sim backends are
        # numpy-bound, one core each: 140 s in this process, see PERCEPTION_WORKERS); train,
        # score, evaluate and report then in this process, with this worker's share of the cores
        # (tests/conftest.py: under `make test` one, the other xdist worker has the other)
        report = project.run(until="graphs", scheduler="local", workers=PERCEPTION_WORKERS)
        assert report.ok, report.failures
        report = project.run(until="report", scheduler="sync")
        assert report.ok, report.failures
    finally:
        torch.set_num_threads(threads)
    return E2ERun(project, root, copy.deepcopy(raw))


@pytest.fixture(scope="session")
def synth_e2e_seeds(synth_e2e) -> dict[int, E2ERun]:
    """The e2e project trained once per E2E_SEEDS on the same perception caches (only train,
    score and evaluate run again); seed 0 is `synth_e2e` itself."""
    import torch

    from pipeline.api import Project
    from pipeline.stage import task_threads
    from stages.report.ablations import merge_train_params

    runs = {E2E_SEEDS[0]: synth_e2e}
    threads = torch.get_num_threads()
    torch.set_num_threads(task_threads())
    try:
        for seed in E2E_SEEDS[1:]:
            raw = merge_train_params(merge_train_params(synth_e2e.catalog, {"seed": seed}),
                                     E2E_LATER_SEED_SCORE, stage="score")
            project = Project.from_dict(raw, base_dir=str(synth_e2e.root))
            report = project.run(until="evaluate", scheduler="sync")
            assert report.ok, report.failures
            runs[seed] = E2ERun(project, synth_e2e.root, copy.deepcopy(raw))
    finally:
        torch.set_num_threads(threads)
    return runs
