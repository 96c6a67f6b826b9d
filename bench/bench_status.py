"""`pipeline status` and a no-op `pipeline run` over 2,000 cached clips x 8 stages.

Builds the cache once (real tasks through the sync scheduler), then times, in
fresh processes like a user would see them: `pipeline status`, `pipeline run`
with nothing to do, and `pipeline run --dry-run`.  Goal: each under 3 s.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
N_CLIPS = int(os.environ.get("BENCH_CLIPS", "2000"))


def main() -> None:
    root = Path(os.environ.get("BENCH_DIR") or tempfile.mkdtemp(prefix="bench-status-"))
    data = root / "data"
    data.mkdir(parents=True, exist_ok=True)
    for i in range(N_CLIPS):
        p = data / f"c{i:05d}.txt"
        if not p.exists():
            p.write_text(str(i))
    catalog = root / "catalog.yaml"
    catalog.write_text(yaml.safe_dump({"store": str(root / "store"), "sources": {"d": {"kind": "dir", "path": str(data)}}}))
    env = {**os.environ, "PYTHONPATH": f"{HERE}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "PIPELINE_PROJECT": "status_project"}
    pipeline = [sys.executable, "-m", "pipeline.cli"]
    t0 = time.perf_counter()
    subprocess.run([*pipeline, "run", "--catalog", str(catalog), "--scheduler", "sync"], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print(f"build cache: {N_CLIPS} clips x 8 stages in {time.perf_counter() - t0:.1f} s")
    for label, args in [("pipeline status", ["status"]), ("no-op pipeline run", ["run", "--scheduler", "sync"]),
                        ("pipeline run --dry-run", ["run", "--dry-run"])]:
        times = []
        for _ in range(3):
            t = time.perf_counter()
            out = subprocess.run([*pipeline, *args, "--catalog", str(catalog)], env=env, check=True,
                                 capture_output=True, text=True).stdout
            times.append(time.perf_counter() - t)
        print(f"{label:<24} best {min(times):.2f} s  median {sorted(times)[1]:.2f} s  (goal < 3 s)")
        if args == ["status"]:
            print("  " + out.splitlines()[2])
    # in-process, to separate interpreter start-up from the work itself
    sys.path.insert(0, str(HERE))
    from pipeline.api import Project
    project = Project.load(catalog, project_module="status_project")
    t = time.perf_counter()
    project.clips()
    t_clips = time.perf_counter() - t
    t = time.perf_counter()
    project.status()
    print(f"in-process: list clips {t_clips:.2f} s, fingerprints + status {time.perf_counter() - t:.2f} s")


if __name__ == "__main__":
    main()
