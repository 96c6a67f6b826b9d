"""usable_cpus() and task_threads(), which in-process and fan-in tasks size their threads by: the
CPUs the process may use, not the machine's, capped by DROID_THREADS where jobs share a machine."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pipeline.stage import THREADS_ENV, usable_cpus

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _pinned(cpus: set[int]) -> int:
    code = f"import os; os.sched_setaffinity(0, {sorted(cpus)!r}); from pipeline.stage import usable_cpus; print(usable_cpus())"
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": REPO},
                         capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


def test_usable_cpus_is_the_affinity_set_a_batch_system_or_taskset_gives():
    if not hasattr(os, "sched_setaffinity"):   # macOS, Windows: no affinity set, all CPUs
        assert usable_cpus() == (os.cpu_count() or 1)
        return
    cpus = sorted(os.sched_getaffinity(0))
    assert _pinned({cpus[0]}) == 1
    if len(cpus) >= 2:
        assert _pinned(set(cpus[:2])) == 2


def _threads_of(env_value: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != THREADS_ENV}
    if env_value is not None:
        env[THREADS_ENV] = env_value
    return subprocess.run([sys.executable, "-c", "from pipeline.stage import task_threads; print(task_threads())"],
                          env={**env, "PYTHONPATH": REPO}, capture_output=True, text=True)


def test_droid_threads_caps_a_tasks_threads_and_never_raises_them():
    cpus = usable_cpus()
    assert int(_threads_of(None).stdout) == cpus              # unset: the usable CPUs
    assert int(_threads_of("").stdout) == cpus                # empty counts as unset
    assert int(_threads_of("1").stdout) == 1                  # a cap at or below them
    assert int(_threads_of(str(cpus + 7)).stdout) == cpus     # a cap above them changes nothing


@pytest.mark.parametrize("value", ["0", "-2", "two", "1.5"])
def test_a_bad_droid_threads_is_a_clear_error_naming_the_variable(value):
    proc = _threads_of(value)
    assert proc.returncode != 0
    assert f"{THREADS_ENV}={value!r}" in proc.stderr and "positive integer" in proc.stderr


def test_in_process_and_fan_in_tasks_get_the_capped_threads(toy, monkeypatch):
    """Through the executor: the fan-in stage `total` of the toy project records ctx.threads."""
    monkeypatch.delenv(THREADS_ENV, raising=False)
    project = toy.project()
    assert project.run(until="total", scheduler="sync").ok
    assert project.reader("total").json("total")["threads"] == usable_cpus()
    monkeypatch.setenv(THREADS_ENV, "1")
    project = toy.project()
    assert project.run(until="total", scheduler="sync", force=["total"]).ok
    assert project.reader("total").json("total")["threads"] == 1
    monkeypatch.setenv(THREADS_ENV, "none")
    report = toy.project().run(until="total", scheduler="sync", force=["total"])
    assert not report.ok and {f["stage"] for f in report.failures} == {"total"}
    assert THREADS_ENV in report.failures[0]["error"]["message"]
    assert toy.project().reader("total").json("total")["threads"] == 1   # the committed artifact stays
