"""The `synth` source: params mirror the generator's, a complete release is reused, HDD reader path."""
from __future__ import annotations

import dataclasses
import os
import shutil

import pytest

from schemas import synth as SY
from stages.sources import synth as synth_source
from tests.sources.hddfix import SESSION_B
from tests.sources.localctx import make_env


def test_params_have_generator_and_clip_keys():
    names = {f.name for f in dataclasses.fields(synth_source.Params)}
    assert {"sessions", "seed", "size", "fps", "duration"} <= names
    assert {"sample_fps", "window", "clip_seconds"} <= names


def test_release_dir_depends_on_generator_params_only():
    a = synth_source.Params()
    b = dataclasses.replace(a, seed=a.seed + 1)
    c = dataclasses.replace(a, clip_seconds=60.0)
    assert synth_source.release_hash(a) != synth_source.release_hash(b)
    assert synth_source.release_hash(a) == synth_source.release_hash(c)  # clip cutting does not regenerate the data


def test_complete_release_is_listed_through_the_hdd_reader(hdd_release, tmp_path):
    env = make_env(tmp_path / "wd", tmp_path, name="demo")
    src = synth_source.SynthSource(synth_source.Params(clip_seconds=10.0), env)
    shutil.copytree(hdd_release, src.root)  # stands for an already generated release
    os.makedirs(os.path.join(src.root, "ground_truth", SESSION_B))
    open(os.path.join(src.root, SY.SUCCESS_MARKER), "w").close()
    clips = src.clips()
    assert {c.source for c in clips} == {"demo"} and all(c.meta.kind == "synth" for c in clips)
    gt = {c.session: c.meta.ground_truth_dir for c in clips}
    assert gt[SESSION_B] == os.path.join(src.root, "ground_truth", SESSION_B)
    assert sum(v is None for v in gt.values()) == 1


@pytest.mark.slow
@pytest.mark.skipif(synth_source.generate is None, reason="needs the SynthHDD generator")
def test_generated_release_end_to_end_labels(tmp_path):
    import stages.labels as labels_stage
    from schemas import labels as LB
    from tests.sources.localctx import run_stage

    env = make_env(tmp_path / "wd", tmp_path, name="demo")
    params = synth_source.Params(sessions=2, seed=0, size=(160, 96), fps=10.0, duration=12.0, workers=1, clip_seconds=10.0)
    src = synth_source.SynthSource(params, env)
    clips = src.clips()
    assert os.path.isfile(os.path.join(src.root, SY.SUCCESS_MARKER))
    assert {c.split for c in clips} == {"train", "test"}
    assert all(c.meta.ground_truth_dir and os.path.isdir(c.meta.ground_truth_dir) for c in clips)
    assert [c.identity for c in synth_source.SynthSource(params, env).clips()] == [c.identity for c in clips]  # reused
    for c in clips:
        _, reader, _ = run_stage(labels_stage.STAGE, c, labels_stage.LabelsParams(), tmp_path / c.clip_id)
        frames = reader.table(LB.FRAMES_TABLE).to_pandas()
        assert len(frames) == c.meta.n_sampled
        assert set(frames[LB.COL_RESPONSE]) <= {0, 1}


def test_two_processes_listing_a_fresh_synth_source_generate_once(tmp_path):
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    script = f"""
import sys
sys.path.insert(0, {repo!r})
import stages.sources.synth as S
from tests.sources.localctx import make_env
real = S.generate
def counting(*a, **k):
    print("GENERATED", flush=True)
    return real(*a, **k)
S.generate = counting
params = S.Params(sessions=2, seed=5, size=(64, 36), fps=5.0, duration=8.0, counterfactual=False, workers=1)
clips = S.SynthSource(params, make_env({str(tmp_path / "wd")!r}, {str(tmp_path)!r})).clips()
print("CLIPS", len(clips), flush=True)
"""
    procs = [subprocess.Popen([sys.executable, "-c", script], cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": repo}) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    text = "".join(o[0] for o in outs)
    assert text.count("GENERATED") == 1 and text.count("CLIPS 2") == 2
