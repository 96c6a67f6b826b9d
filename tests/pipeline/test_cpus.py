"""usable_cpus(), which in-process and fan-in tasks size their threads by: the CPUs the process may
use, not the machine's."""
from __future__ import annotations

import os
import subprocess
import sys

from pipeline.stage import usable_cpus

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
