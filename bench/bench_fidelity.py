"""Intervention fidelity on SynthHDD: masking vs rendered removal vs re-simulation, for one model.

Takes a catalog with one synth source, asks it for rendered counterfactual windows
(`counterfactual_video: [removed, resimulated]`, `--frames` evenly spread Test2 frames of the
test sessions; stages/synth/counterfactual_release.py), points the `fidelity` stage at
`--checkpoint`, and runs only the counterfactual clips (`clips="cf-*"`): their perception,
then the fidelity stage (stages/fidelity.py).  Prints the fidelity table (schemas/fidelity.py
FIDELITY_SUMMARY; intervals resampled by session) and one JSON line.

    .venv/bin/python bench/bench_fidelity.py --catalog bench_catalog.yaml --checkpoint model.safetensors \\
        --store /tmp/fidelity_store --release-from /path/to/the/catalog/store --frames 20

`--release-from` links the synth release of another store (same source params) into this
store instead of generating it again.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import yaml  # noqa: E402

from pipeline.api import Project  # noqa: E402
from pipeline.stage import ALL_CLIPS  # noqa: E402
from schemas import fidelity as FI  # noqa: E402
from schemas import synth as SY  # noqa: E402
from stages.metrics.fidelity import format_fidelity  # noqa: E402
from stages.sources.synth import SOURCE, release_hash  # noqa: E402


CLIPS = "cf-*"  # the counterfactual clips' ids (stages/synth/counterfactual_release.py)


def fidelity_catalog(raw: dict, checkpoint: str, frames: int, store: str | None) -> tuple[dict, str]:
    """The catalog with counterfactual clips on its synth source and the fidelity stage's model."""
    raw = json.loads(json.dumps(raw))
    synth = [name for name, spec in raw["sources"].items() if spec.get("kind") == SOURCE.kind]
    if len(synth) != 1:
        raise SystemExit(f"bench_fidelity: the catalog needs exactly one synth source, it has {synth}")
    raw["sources"][synth[0]].update(counterfactual_video=list(SY.CF_VIDEO_KINDS), counterfactual_frames=frames)
    raw.setdefault("stages", {})["fidelity"] = {"device": "cpu", "params": {"checkpoint": os.path.abspath(checkpoint)}}
    if store:
        raw["store"] = store
    return raw, synth[0]


def link_release(project: Project, source_name: str, other_store: str) -> None:
    """Make this store's synth release a link to the one under other_store (same params)."""
    release = release_hash(project.catalog.sources[source_name].params)
    here = os.path.join(project.workdir, source_name, release)
    there = os.path.join(other_store, "_sources", source_name, release)
    if not os.path.isdir(there):
        raise SystemExit(f"bench_fidelity: no release {release} under {there}")
    if not os.path.exists(here):
        os.makedirs(os.path.dirname(here), exist_ok=True)
        os.symlink(there, here)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--catalog", required=True)
    ap.add_argument("--checkpoint", required=True, help="the model (a train artifact's model.safetensors)")
    ap.add_argument("--frames", type=int, default=20, help="Test2 frames to render counterfactuals of")
    ap.add_argument("--store", help="store for this run (default: the catalog's)")
    ap.add_argument("--release-from", help="a store whose synth release to link instead of generating one")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--label", default="", help="what the model is, printed with the numbers")
    args = ap.parse_args(argv)
    with open(args.catalog) as fh:
        raw, source_name = fidelity_catalog(yaml.safe_load(fh), args.checkpoint, args.frames, args.store)
    base = os.path.dirname(os.path.abspath(args.catalog))
    project = Project.from_dict(raw, base_dir=base)
    if args.release_from:
        link_release(project, source_name, args.release_from)
    t0 = time.time()
    clips = [c for c in project.clips() if c.split == SY.CF_SPLIT]
    listed = time.time() - t0
    report = project.run(until="fidelity", clips=CLIPS, scheduler="local", workers=args.workers)
    if not report.ok:
        raise SystemExit(f"bench_fidelity: run failed: {report.failures[:3]}")
    # the fan-in over the counterfactual clips alone (no train upstream): its node under the same filter
    node = project.nodes(clips=CLIPS, stages=["fidelity"])[("fidelity", ALL_CLIPS)]
    summary = project.store.reader("fidelity", ALL_CLIPS, node.fingerprint).json(FI.FIDELITY_SUMMARY)
    print(f"model: {args.label or args.checkpoint}; {len(clips)} counterfactual sessions "
          f"(built and listed in {listed:.0f} s), run {time.time() - t0 - listed:.0f} s")
    print(format_fidelity(summary))
    print(json.dumps({"label": args.label, "frames": args.frames, "sessions": len(clips),
                      "list_s": round(listed, 1), "run_s": round(time.time() - t0 - listed, 1), **summary}))


if __name__ == "__main__":
    main()
