"""The one SynthHDD end-to-end run that the train, score and evaluate tests share.

synth -> frames .. graphs (sim perception backends) -> labels in this process
(`Project.run(scheduler="sync")`), then train (the `mobile` config with its preset
schedule) -> score -> evaluate once per training seed (E2E_SEEDS), the seeds side by side
as `pipeline run` processes.  Built once per test session, so the expensive part of CI is
paid once.

A test that uses it waits for the whole build, which beside another job (`make test` next to
`make demo`) can take several times as long as on a quiet machine; so those tests get
E2E_TIMEOUT_S instead of the suite's per-test timeout, which is there to catch hangs only.

Why 26 sessions of 20 s rather than fewer, longer ones: held-out accuracy needs
many different scenes to train on.  On 8 sessions of 30 s the tiny model fits
the train windows (accuracy 0.81) but is at chance on the held-out sessions; on
24 x 20 s (18 train sessions) it generalises.  26 sessions keep 18 for training
beside 2 validation and 6 test sessions.
"""
from __future__ import annotations

import copy
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = str(Path(__file__).resolve().parents[2])

E2E_SYNTH = {"kind": "synth", "sessions": 26, "seed": 0, "size": [320, 180], "fps": 10, "duration": 20,
             "test_fraction": 0.25, "val_fraction": 0.08}
# the `mobile` preset (60 + 150 steps of 8 windows on the frozen ImageNet MobileNetV2), placebo
# augmentation (README "A pretrained backbone"); one DataLoader worker process
E2E_TRAIN = {"config": "mobile", "augment": "placebo", "num_workers": 1}
# learned properties are asserted for every one of these training seeds (synth_e2e is the first)
E2E_SEEDS = (0, 1)
E2E_TIMEOUT_S = 5400   # CI's own limit: a loaded machine may be slow, only a hang should fail
E2E_FIXTURES = ("synth_e2e", "synth_e2e_seeds")


def pytest_collection_modifyitems(items):
    for item in items:
        if any(name in getattr(item, "fixturenames", ()) for name in E2E_FIXTURES):
            item.add_marker(pytest.mark.timeout(E2E_TIMEOUT_S))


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


def _seed_catalog(raw: dict, seed: int) -> dict:
    from stages.report.ablations import merge_train_params
    return copy.deepcopy(raw) if seed == E2E_SEEDS[0] else merge_train_params(raw, {"seed": seed})


def _cpu_shares(n: int) -> list[set[int]] | None:
    """Disjoint CPU sets, one per concurrent run (None: the OS exposes no affinity, or too few CPUs)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < n:
        return None
    return [set(cpus[i::n]) for i in range(n)]


def _run_cli(catalog: Path, log: Path, cpus: set[int] | None) -> subprocess.Popen:
    """`pipeline run --until evaluate` on the catalog in its own process, pinned to `cpus` before
    anything else loads: its tasks size their torch threads by that set (pipeline.stage.usable_cpus)."""
    pin = f"os.sched_setaffinity(0, {sorted(cpus)!r}); " if cpus else ""
    code = f"import os, sys; {pin}from pipeline.cli import main; sys.exit(main())"
    args = [sys.executable, "-c", code, "run", "--catalog", str(catalog), "--until", "evaluate", "--scheduler", "sync"]
    with open(log, "w") as out:
        return subprocess.Popen(args, cwd=REPO, env={**os.environ, "PYTHONPATH": REPO}, stdout=out,
                                stderr=subprocess.STDOUT)


@pytest.fixture(scope="session")
def synth_e2e_seeds(tmp_path_factory) -> dict[int, E2ERun]:
    """The e2e project trained, scored and evaluated once per E2E_SEEDS on one set of perception
    caches.  Perception runs here; then the seeds' train -> score -> evaluate run at the same time,
    one `pipeline run` process per seed on its own share of the CPUs (one thread each on 2 cores:
    training scales poorly past one thread, so two runs side by side take about as long as one)."""
    import yaml

    from pipeline.api import Project

    root = tmp_path_factory.mktemp("droid_e2e")
    raws = {seed: _seed_catalog(e2e_catalog(root), seed) for seed in E2E_SEEDS}
    project = Project.from_dict(raws[E2E_SEEDS[0]], base_dir=str(root))
    for until in ("graphs", "labels"):
        report = project.run(until=until, scheduler="sync")
        assert report.ok, report.failures
    shares = _cpu_shares(len(E2E_SEEDS))
    procs = {}
    for i, seed in enumerate(E2E_SEEDS):
        catalog = root / ("catalog.yaml" if seed == E2E_SEEDS[0] else f"catalog_seed{seed}.yaml")
        catalog.write_text(yaml.safe_dump(raws[seed]))
        procs[seed] = (_run_cli(catalog, root / f"run_seed{seed}.log", shares[i] if shares else None),
                       root / f"run_seed{seed}.log")
        if shares is None:  # no CPU sets to share out: one run after the other
            procs[seed][0].wait()
    for seed, (proc, log) in procs.items():
        assert proc.wait() == 0, f"seed {seed}: pipeline run failed:\n{log.read_text()[-4000:]}"
    return {seed: E2ERun(Project.from_dict(raw, base_dir=str(root)), root, copy.deepcopy(raw))
            for seed, raw in raws.items()}


@pytest.fixture(scope="session")
def synth_e2e(synth_e2e_seeds) -> E2ERun:
    """The e2e run of the first training seed."""
    return synth_e2e_seeds[E2E_SEEDS[0]]
