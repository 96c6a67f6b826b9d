"""The `train` stage: schedule, augmentation choice, a short run on fabricated
artifacts, resume-after-kill, and (slow) learning on SynthHDD."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from safetensors.torch import load_file

from schemas import graphs as GR
from schemas import labels as LB
from schemas import train as TR
from stages import train as train_stage
from stages.driver_model.windows import collate, load_window
from stages.training.fixtures import DirArtifact, fabricate_clip
from stages.training.loop import choose_interventions, masked_cross_entropy
from stages.training.schedule import StepBatchSampler

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# A complete train-stage run on fabricated artifacts, as a script so that it
# can be killed with SIGKILL.  argv: root scratch out [extra params as JSON]
RUN_SCRIPT = textwrap.dedent("""
    import json, sys, torch
    torch.set_num_threads(1)
    from pipeline.stage import Clip, StageContext
    from stages.training.fixtures import DirArtifact, fabricate_clip
    from stages import train as T
    root, scratch, out = sys.argv[1:4]
    extra = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
    truth = extra.pop("_truth", False)   # fabricate the clips with SynthHDD-like counterfactual truth
    clips, inputs = [], {"frames": {}, "graphs": {}, "labels": {}}
    for i, split in enumerate(["train", "train", "val"]):
        cid = f"20170606164{i}_000000"
        f, g, l = fabricate_clip(root, cid, n_frames=28, size=112, top_k=4, split=split, seed=i, truth=truth)
        clips.append(Clip(cid, cid[:12], "fake", split, "id"))
        inputs["frames"][cid], inputs["graphs"][cid], inputs["labels"][cid] = f, g, l
    params = dict(model_overrides={"top_k": 4}, stage1_iters=3, stage2_iters=4, batch_size=2,
                  num_workers=0, checkpoint_every=2, seed=3)
    params.update(extra)
    ctx = StageContext(stage="train", fingerprint="fp-test", params=T.TrainParams(**params), backend=None,
                       device="cpu", inputs=inputs, out=DirArtifact(out), scratch=scratch,
                       clips=tuple(clips), show_progress=False)
    print("SUMMARY " + json.dumps(T.run(ctx)), flush=True)
""")


def _run_script(tmp_path, name, scratch, extra=None, wait=True):
    script = tmp_path / "run_train.py"
    script.write_text(RUN_SCRIPT)
    args = [sys.executable, str(script), str(tmp_path / f"art_{name}"), str(scratch), str(tmp_path / f"out_{name}")]
    if extra:
        args.append(json.dumps(extra))
    env = {**os.environ, "PYTHONPATH": REPO, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if not wait:
        return proc
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    line = [x for x in out.splitlines() if x.startswith("SUMMARY ")][-1]
    return json.loads(line[len("SUMMARY "):]), tmp_path / f"out_{name}"


def test_batch_order_is_a_function_of_the_step():
    full = list(StepBatchSampler(10, 4, seed=1, stage=2, start=0, stop=7))
    resumed = list(StepBatchSampler(10, 4, seed=1, stage=2, start=3, stop=7))
    assert full[3:] == resumed
    flat = [i for b in full for i in b]
    # epochs are permutations: the first 10 positions hold each window once
    assert sorted(flat[:10]) == list(range(10)) and sorted(flat[10:20]) == list(range(10))
    assert full != list(StepBatchSampler(10, 4, seed=2, stage=2, start=0, stop=7))


def test_interventions_only_for_go_windows_with_several_tracklets(tmp_path):
    frames, graphs, _ = fabricate_clip(str(tmp_path), "201706061647_000000", n_frames=25, size=32, top_k=3)
    go = load_window(frames, graphs, 20, labels=(0, LB.RESPONSE_GO))
    stop = load_window(frames, graphs, 20, labels=(0, LB.RESPONSE_STOP))
    lonely = load_window(frames, graphs, 21, labels=(0, LB.RESPONSE_GO))
    lonely.node_valid[:, :, 2:] = False  # only slot 1 tracks left, one per frame ...
    lonely.node_track_id[:, :, 1] = 7     # ... and all the same tracklet
    batch = collate([go, stop, lonely])
    picks = [choose_interventions(batch, np.random.default_rng(s)) for s in range(20)]
    present = set(torch.unique(go.node_track_id[go.node_valid & (go.node_track_id >= 0)]).tolist())
    assert all(int(p[0]) in present for p in picks)
    assert len({int(p[0]) for p in picks}) > 1  # random, not always the same tracklet
    assert all(int(p[1]) == -1 and int(p[2]) == -1 for p in picks)
    none = choose_interventions(batch, np.random.default_rng(0), prob=0.0)
    assert none.tolist() == [-1, -1, -1]


def test_masked_cross_entropy_ignores_unlabelled_rows():
    logits = torch.randn(4, 3, requires_grad=True)
    target = torch.tensor([0, -1, 2, -1])
    ref = torch.nn.functional.cross_entropy(logits[[0, 2]], target[[0, 2]])
    assert torch.allclose(masked_cross_entropy(logits, target), ref)
    empty = masked_cross_entropy(logits, torch.full((4,), -1))
    empty.backward()
    assert empty.item() == 0.0 and logits.grad is not None


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """One uninterrupted run of RUN_SCRIPT: (summary, output dir)."""
    tmp = tmp_path_factory.mktemp("train_ref")
    return _run_script(tmp, "ref", tmp / "scratch_ref")


@pytest.mark.slow
def test_train_stage_writes_checkpoint_log_and_validation(reference_run):
    summary, out = reference_run
    from stages.driver_model.checkpoint import load_checkpoint
    model, config, extra = load_checkpoint(str(out / TR.CHECKPOINT_FILE))
    assert config.top_k == 4 and extra[TR.EXTRA_STEPS] == {"stage1": 3, "stage2": 4}
    log = pq.read_table(out / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    assert list(log.columns) == list(TR.TRAIN_LOG_COLUMNS)
    assert log[TR.COL_STAGE].tolist() == [1] * 3 + [2] * 4
    assert log[TR.COL_GLOBAL_STEP].tolist() == list(range(1, 8))
    assert np.isfinite(log[TR.COL_LOSS]).all()
    assert log[TR.COL_RESPONSE_LOSS][:3].isna().all() and log[TR.COL_RESPONSE_LOSS][3:].notna().all()
    assert (log[TR.COL_AUGMENTED][:3] == 0).all()
    val = pq.read_table(out / f"{TR.VALIDATION_TABLE}.parquet").to_pandas()
    assert list(val.columns) == list(TR.VALIDATION_COLUMNS)
    metrics = dict(zip(val[TR.COL_METRIC], val[TR.COL_VALUE]))
    # the fabricated val clip has windows 19..27; labels alternate, intention = end % 12
    assert (val[TR.COL_COUNT][val[TR.COL_METRIC] == TR.METRIC_PERPLEXITY] == 9).all()
    assert 0.0 <= metrics[TR.METRIC_MICRO_ACCURACY] <= 1.0 and metrics[TR.METRIC_PERPLEXITY] > 0
    absent = [m for m in val[TR.COL_METRIC] if m.startswith(TR.METRIC_INTENTION_AP)
              and np.isnan(metrics[m])]
    assert len(absent) == 12 - 9  # 9 windows -> intentions 7..11, 0..3 present; 4, 5, 6 absent
    assert summary["train_windows"] == 18 and summary["val_windows"] == 9


@pytest.mark.slow
def test_resume_after_kill_equals_uninterrupted_run(tmp_path, reference_run):
    _, out_ref = reference_run
    scratch = tmp_path / "scratch_kill"
    ckpt = scratch / "train_state.pt"
    proc = _run_script(tmp_path, "kill", scratch, wait=False)
    deadline = time.time() + 240
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL, "training finished before it could be killed"
    assert ckpt.exists()
    summary, out_resumed = _run_script(tmp_path, "kill", scratch)
    assert summary["resumed_from"] is not None
    ref = load_file(str(out_ref / TR.CHECKPOINT_FILE))
    resumed = load_file(str(out_resumed / TR.CHECKPOINT_FILE))
    assert ref.keys() == resumed.keys()
    for name in ref:
        assert torch.equal(ref[name], resumed[name]), name
    log_ref = pq.read_table(out_ref / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    log_res = pq.read_table(out_resumed / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    assert log_ref[TR.COL_LOSS].tolist() == log_res[TR.COL_LOSS].tolist()


@pytest.mark.slow
@pytest.mark.parametrize("knob", [{"num_workers": 1}, {"checkpoint_every": 1000}, {"val_batch_size": 1}])
def test_execution_knobs_do_not_change_the_model(tmp_path, reference_run, knob):
    """The knobs left out of the fingerprint (pipeline.stage.execution_knob): worker count and
    checkpoint cadence give a byte-identical model; the validation batch size changes batch
    shapes only, so the validation metrics agree within the tolerance policy."""
    from pipeline.stage import TOLERANCE

    _, out_ref = reference_run
    _, out = _run_script(tmp_path, "knob", tmp_path / "scratch_knob", extra=knob)
    ref, got = load_file(str(out_ref / TR.CHECKPOINT_FILE)), load_file(str(out / TR.CHECKPOINT_FILE))
    assert ref.keys() == got.keys() and all(torch.equal(ref[k], got[k]) for k in ref)
    val_ref = pq.read_table(out_ref / f"{TR.VALIDATION_TABLE}.parquet").to_pandas()
    val = pq.read_table(out / f"{TR.VALIDATION_TABLE}.parquet").to_pandas()
    if "val_batch_size" not in knob:
        assert val[TR.COL_VALUE].equals(val_ref[TR.COL_VALUE])
        return
    # rank metrics (AP) can jump when near-tied scores swap; the policy is on probabilities,
    # so compare a smooth metric here and the probabilities themselves below
    ppl = lambda v: float(v.loc[v[TR.COL_METRIC] == TR.METRIC_PERPLEXITY, TR.COL_VALUE].iloc[0])  # noqa: E731
    assert abs(ppl(val) - ppl(val_ref)) <= TOLERANCE
    from stages.driver_model.checkpoint import load_checkpoint
    from stages.driver_model.windows import WindowDataset, window_refs
    from stages.training.fixtures import DirArtifact
    from stages.training.loop import predict

    model, config, _ = load_checkpoint(str(out_ref / TR.CHECKPOINT_FILE))
    art, cid = out_ref.parent / "art_ref", "201706061642_000000"  # RUN_SCRIPT's val clip
    clip = (DirArtifact(str(art / "frames" / cid), "frames", cid), DirArtifact(str(art / "graphs" / cid), "graphs", cid))
    refs = window_refs(DirArtifact(str(art / "labels" / cid), "labels", cid))
    data = WindowDataset({cid: clip}, refs, T=config.frames)
    one, many = (predict(model, data, device="cpu", batch_size=b) for b in (1, 16))
    for key in ("response", "intention"):
        np.testing.assert_allclose(getattr(one, key), getattr(many, key), atol=TOLERANCE, rtol=0)


# ---------------------------------------------------------------------------------------
# End to end on SynthHDD: the shared `synth_e2e` run (tests/stages/conftest.py) trains the
# `mobile` config with its preset schedule on 18 sessions, validates on 2 val sessions and is
# evaluated on 6 test sessions (the Test1 rows of `evaluate`); `synth_e2e_seeds` trains it
# again with a second seed on the same perception.
# ---------------------------------------------------------------------------------------
# What is asserted, for every seed, is what must hold for any working model: it beats every
# constant predictor on unseen sessions (Stop AUC and response mAP above their 0.5, macro
# accuracy above 0.5, micro accuracy above the majority share), each by MARGIN, and a hole
# where there is no object barely moves P(go) (|mean placebo delta| <= PLACEBO_BOUND on every
# Test2 set scored).  How
# Causation compares with the baselines is a benchmark claim with intervals (README), not a
# CI assertion.
MARGIN = 0.05
PLACEBO_BOUND = 0.05


def _validation(run):
    from pipeline.stage import ALL_CLIPS

    reader = run.project.reader("train", ALL_CLIPS)
    val = reader.table(TR.VALIDATION_TABLE).to_pandas()
    return reader, dict(zip(val[TR.COL_METRIC], val[TR.COL_VALUE])), val


def _windows(run, split):
    from stages.evaluate import load_label_tables

    labels = run.project.readers("labels")
    windows, _ = load_label_tables(labels, labels.keys())
    return windows[windows[LB.COL_SPLIT] == split]


def _test1_row(run):
    from schemas import evaluation as EV

    response = run.project.reader("evaluate").table(EV.RESPONSE_TABLE).to_pandas()
    return response[(response[EV.COL_SPLIT] == EV.SPLIT_TEST) & (response[EV.COL_METHOD] == EV.RESPONSE_METHOD_MODEL)
                    & (response[EV.COL_LABEL_OFFSET] == 0)].iloc[0]


@pytest.mark.slow
def test_train_on_synthhdd_through_project(synth_e2e):
    """Integration + optimisation on real upstream artifacts; validation on the val sessions only."""
    from stages.driver_model.checkpoint import load_checkpoint

    reader, metrics, val = _validation(synth_e2e)
    assert set(val[TR.COL_SPLIT]) == {LB.SPLIT_VAL}
    n_val = int(val.loc[val[TR.COL_METRIC] == TR.METRIC_PERPLEXITY, TR.COL_COUNT].iloc[0])
    train, val_windows, test = (_windows(synth_e2e, s) for s in (LB.SPLIT_TRAIN, LB.SPLIT_VAL, LB.SPLIT_TEST1))
    assert n_val == len(val_windows) > 0 and len(test) > 0
    # held-out means unseen sessions, not just unseen windows; val and test are disjoint too
    sessions = [set(w[LB.COL_SESSION]) for w in (train, val_windows, test)]
    assert not (sessions[0] & sessions[1] or sessions[0] & sessions[2] or sessions[1] & sessions[2])
    assert [len(s) for s in sessions] == [18, 2, 6]
    for name in (TR.METRIC_PERPLEXITY, TR.METRIC_MACRO_ACCURACY, TR.METRIC_MICRO_ACCURACY,
                 TR.METRIC_RESPONSE_MAP, TR.METRIC_INTENTION_MAP):
        assert np.isfinite(metrics[name]), name
    params = synth_e2e.catalog["stages"]["train"]["params"]
    trained = params["config"]
    s1, s2, _ = train_stage.TrainParams(**params).resolved()
    log = reader.table(TR.TRAIN_LOG_TABLE).to_pandas()
    assert len(log) == s1 + s2
    assert set(log.loc[log[TR.COL_STAGE] == 2, TR.COL_LR]) == {train_stage.TrainParams().stage2_lr}
    assert (log[TR.COL_AUGMENTED] > 0).any()  # Go windows with several tracklets lost one
    # the optimisation works: the stage-1 intention loss on the training batches falls
    stage1 = log[log[TR.COL_STAGE] == 1][TR.COL_INTENTION_LOSS].to_numpy()
    assert stage1[-15:].mean() < 0.8 * stage1[:10].mean(), stage1
    model, config, extra = load_checkpoint(reader.local_path(TR.CHECKPOINT_FILE))
    # the named config with the catalog's overrides (conftest.E2E_TRAIN: 128 px), and nothing else
    assert config == train_stage.model_config(train_stage.TrainParams(
        config=trained, model_overrides=params.get("model_overrides", {})))
    preset = train_stage.model_config(train_stage.TrainParams(config=trained))
    assert config.input_size == params["model_overrides"]["input_size"] != preset.input_size
    assert extra[TR.EXTRA_TRAIN_WINDOWS] == len(train)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_model_beats_every_constant_predictor_and_ignores_placebo_holes(synth_e2e_seeds, seed):
    from schemas import evaluation as EV

    run = synth_e2e_seeds[seed]
    row = _test1_row(run)
    summary = {k: round(float(row[k]), 3) for k in ("micro_accuracy", "macro_accuracy", "response_map",
                                                     "stop_auc")}
    test = _windows(run, LB.SPLIT_TEST1)
    stop_share = float(np.mean(test[LB.COL_RESPONSE] == LB.RESPONSE_STOP))
    assert row["windows"] == len(test), summary
    assert row["stop_auc"] >= 0.5 + MARGIN, summary
    assert row["response_map"] >= 0.5 + MARGIN, summary
    assert row["macro_accuracy"] >= 0.5 + MARGIN, summary
    assert row["micro_accuracy"] >= max(stop_share, 1 - stop_share) + MARGIN, (summary, stop_share)
    # every Test2 set the run scored (the first seed: all three; later seeds: test2 and test2_mid)
    placebo = run.project.reader("evaluate").table(EV.PLACEBO_TABLE).to_pandas()
    placebo = placebo[(placebo[EV.COL_SPLIT] == EV.SPLIT_TEST) & (placebo[EV.COL_PLACEBOS] > 0)]
    assert EV.SET_DEFAULT in set(placebo[EV.COL_SET]), placebo
    for _, row in placebo.iterrows():
        assert abs(float(row[EV.COL_MEAN_PLACEBO_DELTA])) <= PLACEBO_BOUND, row.to_dict()


def test_i3d_weights_param_is_loaded_and_a_mismatched_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "rgb_imagenet.pt"
    torch.save({"not_an_i3d_key": torch.zeros(3)}, bad)
    proc = _run_script(tmp_path, "weights", tmp_path / "scratch", extra={"i3d_weights": str(bad)}, wait=False)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode != 0
    assert "I3DWeightsError" in err and str(bad) in err


def test_mobile_config_trains_on_the_frozen_wheel_mobilenet_and_fingerprints_it(tmp_path):
    from stages.driver_model.pretrained_files import wheel_weights_path
    mobile = {"config": "mobile", "model_overrides": {"top_k": 4, "input_size": 96}}
    summary, out = _run_script(tmp_path, "mobile", tmp_path / "scratch_mobile", extra=mobile)
    saved = load_file(str(out / TR.CHECKPOINT_FILE))
    imagenet = torch.load(wheel_weights_path(), weights_only=True)
    backbone = {k[len("backbone."):]: v for k, v in saved.items() if k.startswith("backbone.")}
    assert len(backbone) == len(imagenet)
    assert all(torch.equal(v, imagenet[k]) for k, v in backbone.items())      # frozen: still ImageNet
    assert train_stage.TrainParams(**mobile).content_paths(None) == {"mobilenet_weights@wheel": str(wheel_weights_path())}
    assert train_stage.TrainParams(**mobile, pretrained=False).content_paths(None) == {}
    assert train_stage.TrainParams().content_paths(None) == {}                          # I3D: nothing to hash
    bad = tmp_path / "mobilenet.pt"
    torch.save({"features.0.0.weight": torch.zeros(1)}, bad)
    proc = _run_script(tmp_path, "mobile_bad", tmp_path / "scratch_bad", extra={**mobile, "mobilenet_weights": str(bad)},
                       wait=False)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode != 0 and "MobileNetWeightsError" in err and str(bad) in err


def test_trn_decoder_is_supervised_by_the_next_frames_labels():
    """future_cross_entropy = CE over the known (t, j) targets only, and its gradient reaches the
    decoder's classifier (unsupervised before: the response loss alone trains it only through
    the future gate)."""
    from stages.training.loop import future_cross_entropy
    logits = torch.randn(2, 4, 3, 2)
    target = torch.full((2, 4, 3), -1, dtype=torch.int64)
    target[0, 1, 2], target[1, 3, 0], target[1, 0, 1] = 1, 0, 1
    keep = [(0, 1, 2), (1, 3, 0), (1, 0, 1)]
    ref = torch.nn.functional.cross_entropy(torch.stack([logits[k] for k in keep]), torch.tensor([1, 0, 1]))
    assert torch.allclose(future_cross_entropy(logits, target), ref)
    assert future_cross_entropy(logits, torch.full((2, 4, 3), -1)).item() == 0.0



def test_trn_decoder_gradient_comes_from_future_labels(tmp_path):
    from stages.driver_model import ModelConfig, build_model
    from stages.driver_model.windows import WindowDataset, collate, window_refs
    from stages.training.fixtures import fabricate_clip
    from stages.training.loop import future_cross_entropy
    frames, graphs, labels = fabricate_clip(str(tmp_path), "201706061647_000000", n_frames=30, size=32, top_k=4)
    refs = window_refs(labels)
    ds = WindowDataset({refs[0].clip_id: (frames, graphs)}, refs, T=20, future_steps=3)
    batch = collate([ds[0], ds[3]])
    torch.manual_seed(0)
    model = build_model(ModelConfig.tiny(input_size=32, top_k=4))
    out = model(batch)
    assert out.future_logits.shape == (2, 20, 3, 2)
    future_cross_entropy(out.future_logits, batch.future_response).backward()
    grad = model.head.dec_classifier.weight.grad
    assert grad is not None and grad.abs().sum() > 0
    assert model.head.sta_classifier.weight.grad is None     # the response classifier is not involved


def test_init_checkpoint_with_no_steps_keeps_the_saved_model(tmp_path, reference_run):
    _, out_ref = reference_run
    saved = str(out_ref / TR.CHECKPOINT_FILE)
    summary, out = _run_script(tmp_path, "init", tmp_path / "scratch_init",
                               {"init_checkpoint": saved, "stage1_iters": 0, "stage2_iters": 0, "seed": 11})
    ref, copied = load_file(saved), load_file(str(out / TR.CHECKPOINT_FILE))
    assert ref.keys() == copied.keys()
    for name in ref:  # a different init seed, but the weights are the saved model's
        assert torch.equal(ref[name], copied[name]), name
    # a model of another config is refused by name
    script = tmp_path / "run_train.py"
    args = [sys.executable, str(script), str(tmp_path / "art_bad"), str(tmp_path / "scratch_bad"),
            str(tmp_path / "out_bad"), json.dumps({"init_checkpoint": saved, "model_overrides": {"top_k": 4,
                                                   "d_model": 24}})]
    proc = subprocess.run(args, cwd=REPO, env={**os.environ, "PYTHONPATH": REPO, "OMP_NUM_THREADS": "1"},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "init_checkpoint" in proc.stderr and "another config" in proc.stderr


def test_single_shot_stage_distils_a_head_onto_a_saved_model(tmp_path, reference_run):
    """Stage 3 on a saved model without the head: every saved weight is kept, the head is fitted
    (its own log rows, stage 3) on the causal inference of train Stop windows, and the
    checkpoint says what the distillation used."""
    from stages.driver_model.checkpoint import read_metadata

    _, out_ref = reference_run
    saved = str(out_ref / TR.CHECKPOINT_FILE)
    summary, out = _run_script(tmp_path, "single_shot", tmp_path / "scratch_ss", {
        "init_checkpoint": saved, "stage1_iters": 0, "stage2_iters": 0, "single_shot_iters": 12,
        "single_shot_windows": 2, "model_overrides": {"top_k": 4, "single_shot": True}})
    ref, got = load_file(saved), load_file(str(out / TR.CHECKPOINT_FILE))
    for name in ref:
        assert torch.equal(ref[name], got[name]), name
    head = sorted(set(got) - set(ref))
    assert head and all(k.startswith("risk_head.") for k in head)
    log = pq.read_table(out / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    assert log[TR.COL_STAGE].tolist() == [3] * 12 and log[TR.COL_STEP].tolist() == list(range(1, 13))
    config, extra = read_metadata(out / TR.CHECKPOINT_FILE)
    facts = extra[TR.EXTRA_SINGLE_SHOT]
    # the two fabricated train clips hold 2 x 9 windows, Stop every other one: 2 picked (the teacher is
    # causal inference, 1 + N forwards a window: most of this test's time), both with objects
    assert config.single_shot and facts[TR.SINGLE_SHOT_WINDOWS] == 2
    assert summary[TR.EXTRA_SINGLE_SHOT][TR.SINGLE_SHOT_WINDOWS] == 2
    assert float(got["risk_head.output_scale"]) == pytest.approx(facts[TR.SINGLE_SHOT_TAU])
    assert summary["steps"] == {"stage3": 12}
    # the same head trained in one run from scratch (stages 1, 2 and 3) is the same model, tensor for
    # tensor: what lets `pipeline ablate` distil `single_shot` onto row 8's saved model (WARM_STARTS)
    _, out_full = _run_script(tmp_path, "single_shot_full", tmp_path / "scratch_ss_full", {
        "single_shot_iters": 12, "single_shot_windows": 2, "model_overrides": {"top_k": 4, "single_shot": True}})
    full = load_file(str(out_full / TR.CHECKPOINT_FILE))
    assert full.keys() == got.keys()
    for name in full:
        assert torch.equal(full[name], got[name]), name


def test_placebo_augmentation_cuts_holes_in_training_and_paper_mode_none(tmp_path, reference_run):
    _, out_ref = reference_run
    ref_log = pq.read_table(out_ref / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    assert (ref_log[TR.COL_PLACEBO_HOLES] == 0).all()  # augment: true = paper Algorithm 1 exactly
    _, out = _run_script(tmp_path, "placebo", tmp_path / "scratch_placebo", {"augment": "placebo"})
    log = pq.read_table(out / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    stage2 = log[log[TR.COL_STAGE] == 2]
    assert stage2[TR.COL_PLACEBO_HOLES].sum() > 0 and (log[log[TR.COL_STAGE] == 1][TR.COL_PLACEBO_HOLES] == 0).all()
    assert stage2[TR.COL_AUGMENTED].tolist() == ref_log[ref_log[TR.COL_STAGE] == 2][TR.COL_AUGMENTED].tolist()


def test_windows_carry_cause_labels_and_node_classes(tmp_path):
    from stages.driver_model.windows import WindowDataset, window_refs
    from schemas import hdd_layout as HL
    _, graphs, labels = fabricate_clip(str(tmp_path), "201706061640_000000", n_frames=26, size=112, top_k=4)
    refs = window_refs(labels)
    table = labels.table(LB.WINDOWS_TABLE).to_pandas()
    assert [HL.CAUSE_CLASSES[r.cause] for r in refs] == table[LB.COL_CAUSE].tolist()
    frames = DirArtifact(str(tmp_path / "frames" / "201706061640_000000"), "frames", "201706061640_000000")
    batch = collate([WindowDataset({"201706061640_000000": (frames, graphs)}, refs)[i] for i in range(3)])
    assert batch.cause.tolist() == [r.cause for r in refs[:3]]
    stored = np.asarray(graphs.array(GR.NODE_CLASS))
    assert torch.equal(batch.node_class[0], torch.from_numpy(stored[refs[0].end_idx - 19:refs[0].end_idx + 1]).long())
    # a windows table written before cause labels existed still reads: no cause (-1) on any row
    old_dir = tmp_path / "labels_without_cause" / "201706061640_000000"
    old_dir.mkdir(parents=True)
    pq.write_table(labels.table(LB.WINDOWS_TABLE).drop_columns([LB.COL_CAUSE]), old_dir / f"{LB.WINDOWS_TABLE}.parquet")
    old = window_refs(DirArtifact(str(old_dir), "labels", "201706061640_000000"))
    assert [(r.end_idx, r.response) for r in old] == [(r.end_idx, r.response) for r in refs]
    assert {r.cause for r in old} == {-1} and {r.cause for r in refs} != {-1}


def test_category_augmentation_removes_objects_from_stop_windows_in_training(tmp_path, reference_run):
    _, out_ref = reference_run
    ref_log = pq.read_table(out_ref / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    _, out = _run_script(tmp_path, "category", tmp_path / "scratch_category",
                         {"augment": "category", "category_prob": 1.0, "stage2_iters": 6})
    log = pq.read_table(out / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    stage2, ref2 = log[log[TR.COL_STAGE] == 2], ref_log[ref_log[TR.COL_STAGE] == 2]
    # Algorithm 1 touches the Go rows only (the fabricated windows alternate Go / Stop); with
    # category_prob 1 every Stop row is touched too (each has objects of a removable kind).
    # The batches of a step are the same in both runs (the order is a function of seed and step).
    both = stage2.merge(ref2, on=TR.COL_STEP, suffixes=("", "_paper"))
    assert len(both) == len(ref2) >= 4
    assert (both[TR.COL_AUGMENTED] == both[TR.COL_BATCH_SIZE]).all(), both[TR.COL_AUGMENTED]
    extra = both[TR.COL_AUGMENTED] - both[f"{TR.COL_AUGMENTED}_paper"]
    assert (extra >= 0).all() and (extra > 0).any(), extra.tolist()   # some batches hold Stop rows
    assert stage2[TR.COL_PLACEBO_HOLES].sum() > 0


def test_category_decoys_are_cut_in_training_and_logged(tmp_path):
    _, out = _run_script(tmp_path, "decoys", tmp_path / "scratch_decoys",
                         {"augment": "category", "category_prob": 1.0, "category_decoys": True,
                          "stage1_iters": 0, "stage2_iters": 4})
    log = pq.read_table(out / f"{TR.TRAIN_LOG_TABLE}.parquet").to_pandas()
    stage2 = log[log[TR.COL_STAGE] == 2]
    # the fabricated Stop windows all have objects of their cause's kind: about half keep them
    # beside decoys, so some batch cuts decoys, and a batch's decoy rows count as holed rows
    assert stage2[TR.COL_DECOY_HOLES].sum() > 0, stage2[TR.COL_DECOY_HOLES].tolist()
    assert (stage2.loc[stage2[TR.COL_DECOY_HOLES] > 0, TR.COL_PLACEBO_HOLES] > 0).all()
