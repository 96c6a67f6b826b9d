"""The one SynthHDD end-to-end run that the train, score and evaluate tests share.

synth -> frames .. graphs (sim perception backends) -> labels -> train (the `mobile`
config with its preset schedule) -> score -> evaluate, through
`Project.from_dict(...).run(scheduler="sync")`.  Built once per test session
(about 6 minutes on 2 cores), so the expensive part of CI is paid once.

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
# the `mobile` preset (60 + 150 steps of 8 windows on the frozen ImageNet MobileNetV2), placebo
# augmentation (README "A pretrained backbone"); one DataLoader worker process
E2E_TRAIN = {"config": "mobile", "augment": "placebo", "num_workers": 1}
# learned properties are asserted for every one of these training seeds (synth_e2e is the first)
E2E_SEEDS = (0, 1)


def e2e_catalog(root: Path) -> dict:
    return {
        "store": str(root / "cache"), "workdir": str(root / "work"),
        "sources": {"demo": dict(E2E_SYNTH)},
        "stages": {
            "frames": {"params": {"fps": 3, "perception_size": [320, 180]}},
            "tracks": {"backend": "sim"}, "segmentation": {"backend": "sim"}, "depth": {"backend": "sim"},
            "unproject": {"params": {"position": "center"}}, "graphs": {},
            "train": {"device": "cpu", "params": dict(E2E_TRAIN)},
            "score": {"params": {"chunk_size": 8, "windows": "test2_dense", "frame_stride": 9}},
            "evaluate": {"params": {"samples": 3}},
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

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        root = tmp_path_factory.mktemp("droid_e2e")
        raw = e2e_catalog(root)
        (root / "catalog.yaml").write_text(yaml.safe_dump(raw))
        project = Project.from_dict(raw, base_dir=str(root))
        report = project.run(until="evaluate", scheduler="sync")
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
    from stages.report.ablations import merge_train_params

    runs = {E2E_SEEDS[0]: synth_e2e}
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for seed in E2E_SEEDS[1:]:
            raw = merge_train_params(synth_e2e.catalog, {"seed": seed})
            project = Project.from_dict(raw, base_dir=str(synth_e2e.root))
            report = project.run(until="evaluate", scheduler="sync")
            assert report.ok, report.failures
            runs[seed] = E2ERun(project, synth_e2e.root, copy.deepcopy(raw))
    finally:
        torch.set_num_threads(threads)
    return runs
