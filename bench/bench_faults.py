"""Fault injection: kill a real `pipeline run --until graphs` at random moments, rerun, compare.

A clean run on a small SynthHDD catalog gives the reference artifacts (a content hash of
every data file of every committed artifact).  Then, K times: a fresh store, a run killed
with SIGKILL (its whole process group, Dask workers included) after a random delay, a
rerun to completion, and a comparison with the reference: nothing missing, nothing
different, no lock or staging folder left.  With ``--worker`` the kill hits one Dask
worker process mid-run instead (the run itself must then finish on its own).

    .venv/bin/python bench/bench_faults.py --kills 20
    .venv/bin/python bench/bench_faults.py --kills 5 --worker

Prints one line per kill and the totals (goal: K/K identical, nothing left behind).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
SYNTH = {"kind": "synth", "sessions": 2, "seed": 4, "size": [160, 90], "fps": 10, "duration": 12,
         "test_fraction": 0.5, "val_fraction": 0.0, "counterfactual": False, "workers": 1}
STAGES = {"frames": {"params": {"fps": 3, "perception_size": [160, 90]}}, "tracks": {"backend": "sim"},
          "segmentation": {"backend": "sim"}, "depth": {"backend": "sim"}}


def catalog(root: Path, work: Path) -> Path:
    path = root / "catalog.yaml"
    path.write_text(yaml.safe_dump({"store": str(root / "store"), "workdir": str(work),
                                    "sources": {"synth": SYNTH}, "stages": STAGES}))
    return path


def run(cat: Path, *extra: str, start_new_session: bool = True) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", "run", "--until", "graphs", "--catalog", str(cat),
                             "--scheduler", "local", "--workers", "2", *extra],
                            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=start_new_session)


def artifacts(store: Path) -> tuple[dict[str, str], list[str]]:
    """(relative artifact file -> sha256 of its data, leftovers: locks and staging folders)."""
    out, left = {}, []
    for dirpath, dirnames, files in os.walk(store):
        rel_dir = os.path.relpath(dirpath, store)
        left += [os.path.join(rel_dir, n) for n in dirnames + files if n.endswith(".lock") or n.startswith(".")]
        if "_manifest.json" not in files:
            continue
        for sub, _, names in os.walk(dirpath):
            for name in names:
                if name == "_manifest.json":
                    continue  # holds timings and hosts: differs by design
                path = os.path.join(sub, name)
                with open(path, "rb") as f:
                    out[os.path.relpath(path, store)] = hashlib.sha256(f.read()).hexdigest()
    return out, sorted(left)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--worker", action="store_true", help="kill one Dask worker instead of the whole run")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    base = Path(tempfile.mkdtemp(prefix="bench-faults-"))
    work = base / "work"  # the SynthHDD release, shared: generated once
    ref_root = base / "reference"
    ref_root.mkdir()
    t0 = time.perf_counter()
    p = run(catalog(ref_root, work))
    assert p.wait() == 0, p.stderr.read()
    clean_s = time.perf_counter() - t0
    reference, left = artifacts(ref_root / "store")
    assert not left, left
    print(f"clean run: {len(reference)} data files in {clean_s:.1f} s")
    t0 = time.perf_counter()
    warm_root = base / "warm"
    warm_root.mkdir()
    p = run(catalog(warm_root, work))  # a fresh store, the release exists: what each kill interrupts
    assert p.wait() == 0, p.stderr.read()
    warm_s = time.perf_counter() - t0
    print(f"warm run (fresh store, release already generated): {warm_s:.1f} s; kills land in [0.5, {0.9 * warm_s:.1f}] s")
    ok = landed = finished_alone = 0
    for k in range(args.kills):
        root = base / f"kill{k}"
        root.mkdir()
        cat = catalog(root, work)
        delay = rng.uniform(0.5, max(1.0, warm_s * 0.9))
        p = run(cat)
        time.sleep(delay)
        if args.worker:
            # a worker process of this run's LocalCluster: a child of the run's process group
            pids = subprocess.run(["pgrep", "-g", str(os.getpgid(p.pid))], capture_output=True, text=True).stdout.split()
            workers = [int(x) for x in pids if int(x) != p.pid]
            running = p.poll() is None
            if workers:
                os.kill(rng.choice(workers), signal.SIGKILL)
            first = p.wait()
            landed += bool(workers) and running
            finished_alone += first == 0
            if first != 0:  # the run should survive a lost worker: say why it did not
                print("  run failed: " + " | ".join(p.stderr.read().strip().splitlines()[-3:]), flush=True)
        else:
            os.killpg(os.getpgid(p.pid), signal.SIGKILL)
            first = p.wait()
            landed += first != 0  # 0: the run had finished before the kill came
        rerun = run(cat)
        code = rerun.wait()
        got, left = artifacts(root / "store")
        missing = sorted(set(reference) - set(got))
        different = sorted(f for f in reference if f in got and got[f] != reference[f])
        good = code == 0 and not missing and not different and not left
        ok += good
        print(f"kill {k + 1:>2}: after {delay:5.1f} s (exit {first}); rerun exit {code}; missing {len(missing)}, "
              f"different {len(different)}, left behind {len(left)} -> {'ok' if good else 'FAIL'}"
              + (f" e.g. {(missing or different or left)[:2]}" if not good else ""), flush=True)
        shutil.rmtree(root, ignore_errors=True)
    print(f"{ok}/{args.kills} identical to the clean run with nothing left behind "
          f"({'a worker' if args.worker else 'the whole run'} killed; goal {args.kills}/{args.kills}); "
          f"{landed} of the {args.kills} kills hit a run that had not finished"
          + (f"; {finished_alone}/{args.kills} runs finished on their own" if args.worker else ""))


if __name__ == "__main__":
    main()
