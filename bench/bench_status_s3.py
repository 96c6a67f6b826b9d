"""`pipeline status` on an S3 store (a moto server on loopback): list requests against chunks.

Builds N clips x S stages of the bench project (bench/status_project.py) on
``s3://bench/store``: per artifact its manifest, its index key (what a committed
task leaves, pipeline/store.py) and C Zarr chunk objects inside ``data.zarr/``.
Then times `Project.status()` in this process with a cold s3fs cache and counts
the S3 requests it sends, for C = 0 and for the chunk count you ask for.  The
goal: the number of list requests does not grow with the number of chunks.

    .venv/bin/python bench/bench_status_s3.py --clips 2000 --stages 3 --chunks 20
"""
from __future__ import annotations

import argparse
import collections
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_moto() -> tuple[subprocess.Popen, str]:
    import boto3

    port = free_port()
    proc = subprocess.Popen([str(Path(sys.executable).parent / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    for key, value in (("AWS_ACCESS_KEY_ID", "bench"), ("AWS_SECRET_ACCESS_KEY", "bench"),
                       ("AWS_DEFAULT_REGION", "us-east-1")):
        os.environ.setdefault(key, value)
    deadline = time.monotonic() + 30
    while True:
        try:
            boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="bench")
            return proc, endpoint
        except Exception:
            if time.monotonic() > deadline:
                proc.kill()
                raise
            time.sleep(0.2)


def build(prefix: str, endpoint: str, n_clips: int, chunks: int, work: Path):
    from pipeline.api import Project
    from pipeline.store import MANIFEST

    data = work / "data"
    data.mkdir(parents=True, exist_ok=True)
    for i in range(n_clips):
        (data / f"c{i:06d}.txt").write_text(str(i))
    catalog = {"store": f"s3://bench/{prefix}", "store_options": {"endpoint_url": endpoint},
               "sources": {"d": {"kind": "dir", "path": str(data)}}}
    project = Project.from_dict(catalog, base_dir=str(work), project_module="status_project")
    store = project.store
    objects = {}
    for node in project.nodes().values():
        art = store.artifact_dir(node.stage, node.clip_id, node.fingerprint)
        objects[f"{art}/{MANIFEST}"] = b'{"fabricated": true}'
        objects[store._index_key(node.stage, node.clip_id, node.fingerprint, "manifest")] = b""
        for c in range(chunks):
            objects[f"{art}/data.zarr/v/c/{c}"] = b"\0" * 64
    t0 = time.perf_counter()
    keys = list(objects)
    for start in range(0, len(keys), 5000):  # s3fs sends the batch concurrently
        store.fs.pipe({k: objects[k] for k in keys[start:start + 5000]})
    print(f"built {n_clips} clips x {os.environ['BENCH_STAGES']} stages, {chunks} chunks per artifact: "
          f"{len(objects)} objects in {time.perf_counter() - t0:.1f} s", flush=True)
    return catalog, work


def timed_status(catalog: dict, work: Path) -> tuple[float, collections.Counter, dict]:
    import s3fs

    from pipeline.api import Project

    calls: collections.Counter = collections.Counter()
    real = s3fs.S3FileSystem._call_s3

    async def counting(self, method, *args, **kwargs):
        calls[getattr(method, "__name__", str(method))] += 1
        return await real(self, method, *args, **kwargs)

    s3fs.S3FileSystem._call_s3 = counting
    try:
        project = Project.from_dict(catalog, base_dir=str(work), project_module="status_project")
        project.store.fs.invalidate_cache()
        t0 = time.perf_counter()
        status = project.status()
        return time.perf_counter() - t0, calls, status
    finally:
        s3fs.S3FileSystem._call_s3 = real


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=2000)
    ap.add_argument("--stages", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=20)
    args = ap.parse_args()
    os.environ["BENCH_STAGES"] = str(args.stages)
    proc, endpoint = start_moto()
    try:
        for chunks in (0, args.chunks):
            work = Path(tempfile.mkdtemp(prefix="bench-status-s3-"))
            catalog, work = build(f"c{chunks}", endpoint, args.clips, chunks, work)
            seconds, calls, status = timed_status(catalog, work)
            fresh = sum(s.get("fresh", 0) for s in status.values())
            lists = sum(n for name, n in calls.items() if "list" in name.lower())
            print(f"{args.clips} clips x {args.stages} stages, {chunks:>3} chunks per artifact: status {seconds:.2f} s, "
                  f"{fresh} fresh, {lists} list requests, {sum(calls.values())} S3 requests in all "
                  f"({dict(calls)})", flush=True)
    finally:
        proc.kill()
        proc.wait()


if __name__ == "__main__":
    main()
