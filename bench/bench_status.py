"""`pipeline status` and a no-op `pipeline run` over N cached clips x S stages, each in a fresh process.

Default: 2,000 clips x 8 stages, the cache built by real tasks (sync scheduler).
`--clips 2000 20000 100000 --stages 10 --fabricate` builds each cache by writing the
manifest of every planned (stage, clip) directly (what a real run leaves for `status`
to find; real tasks for 100,000 x 10 would take hours), then times, in fresh processes
like a user would see them: `pipeline status`, `pipeline run` with nothing to do, and
`pipeline run --dry-run`, and prints the time per (stage, clip).  Goals: 2,000 clips
under 3 s; 100,000 x 10 under 30 s, time growing linearly.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
N_CLIPS = int(os.environ.get("BENCH_CLIPS", "2000"))


def build(root: Path, n_clips: int, env: dict, fabricate: bool) -> Path:
    data = root / "data"
    data.mkdir(parents=True, exist_ok=True)
    for i in range(n_clips):
        p = data / f"c{i:06d}.txt"
        if not p.exists():
            p.write_text(str(i))
    catalog = root / "catalog.yaml"
    catalog.write_text(yaml.safe_dump({"store": str(root / "store"), "sources": {"d": {"kind": "dir",
                                                                                       "path": str(data)}}}))
    t0 = time.perf_counter()
    if fabricate:
        sys.path.insert(0, str(HERE))
        os.environ["BENCH_STAGES"] = env["BENCH_STAGES"]
        from pipeline.api import Project
        from pipeline.store import MANIFEST
        project = Project.load(catalog, project_module="status_project")
        for node in project.nodes().values():
            d = project.store.artifact_dir(node.stage, node.clip_id, node.fingerprint)
            path = os.path.join(d, MANIFEST)
            if os.path.exists(path):  # a BENCH_DIR kept from an earlier run
                continue
            os.makedirs(d, exist_ok=True)
            with open(path, "w") as f:
                f.write('{"fabricated": true}')
    else:
        subprocess.run([sys.executable, "-m", "pipeline.cli", "run", "--catalog", str(catalog), "--scheduler", "sync"],
                       env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    how = "manifests written" if fabricate else "real tasks"
    print(f"build cache: {n_clips} clips x {env['BENCH_STAGES']} stages ({how}) in {time.perf_counter() - t0:.1f} s")
    return catalog


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, nargs="+", default=[int(os.environ.get("BENCH_CLIPS", "2000"))])
    ap.add_argument("--stages", type=int, default=8)
    ap.add_argument("--fabricate", action="store_true")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--build-only", action="store_true", help="build the caches (under BENCH_DIR) and stop")
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": f"{HERE}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "PIPELINE_PROJECT": "status_project", "BENCH_STAGES": str(args.stages)}
    pipeline = [sys.executable, "-m", "pipeline.cli"]
    for n_clips in args.clips:
        root = Path(os.environ.get("BENCH_DIR") or tempfile.mkdtemp(prefix="bench-status-")) / f"n{n_clips}"
        catalog = build(root, n_clips, env, args.fabricate)
        if args.build_only:
            continue
        nodes = n_clips * args.stages
        for label, cmd in [("pipeline status", ["status"]), ("no-op pipeline run", ["run", "--scheduler", "sync"]),
                           ("pipeline run --dry-run", ["run", "--dry-run"])]:
            times = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                out = subprocess.run([*pipeline, *cmd, "--catalog", str(catalog)], env=env, check=True,
                                     capture_output=True, text=True).stdout
                times.append(time.perf_counter() - t)
            best = min(times)
            print(f"{n_clips:>7} clips  {label:<24} best {best:6.2f} s  median {sorted(times)[len(times) // 2]:6.2f} s"
                  f"  ({best / nodes * 1e6:.1f} us per (stage, clip))")
            if cmd == ["status"]:
                print("  " + out.splitlines()[2])


if __name__ == "__main__":
    main()
