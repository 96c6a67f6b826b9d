"""The training loop's step-level parts: one optimisation step, and resuming from a checkpoint."""
import math

import pytest
import torch

from schemas import labels as LB
from schemas import train as TR
from stages.driver_model import ModelConfig, build_model
from stages.driver_model.windows import WindowDataset, collate, window_refs
from stages.training.fixtures import fabricate_clip
from stages.training.loop import LoopSettings, StepContext, run_training, save_state, train_step

SETTINGS = LoopSettings(stage1_iters=3, stage1_lr=1e-2, stage2_iters=2, stage2_lr=1e-2, batch_size=2, seed=1,
                        checkpoint_every=1, fingerprint="fp-steps")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(config, dataset) of one fabricated clip for the tiny TRN model at 32 px."""
    cid = "201706061640_000000"
    frames, graphs, labels = fabricate_clip(str(tmp_path_factory.mktemp("clip")), cid, n_frames=24, size=32)
    config = ModelConfig.tiny(input_size=32, top_k=4)
    refs = window_refs(labels)
    return config, WindowDataset({cid: (frames, graphs)}, refs, T=config.frames, future_steps=config.dec_steps)


def _model(config):
    torch.manual_seed(0)
    return build_model(config)


@pytest.mark.parametrize("stage", [1, 2])
def test_one_step_moves_the_stages_parameters_and_logs_a_full_row(tiny, stage):
    config, dataset = tiny
    model = _model(config)
    batch = collate([dataset[0], dataset[1]])  # windows alternate Go / Stop
    go_rows = int((batch.response == LB.RESPONSE_GO).sum())
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    optimizer = torch.optim.Adam(model.parameters(), lr=SETTINGS.stage1_lr)
    row, _ = train_step(model, optimizer, batch, StepContext.build(config, SETTINGS, "cpu"), stage=stage,
                        step=2, lr=SETTINGS.stage1_lr, t0=0.0)

    assert list(row) == list(TR.TRAIN_LOG_COLUMNS)
    assert (row[TR.COL_STEP], row[TR.COL_STAGE], row[TR.COL_BATCH_SIZE]) == (2, stage, 2)
    assert math.isfinite(row[TR.COL_LOSS]) and math.isfinite(row[TR.COL_INTENTION_LOSS])
    moved = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    backbone = {n for n in before if n.startswith("backbone.")}
    head = {n for n in before if n.startswith("head.")}
    assert backbone & moved
    if stage == 1:  # the intention alone: the graph/head get no gradient, so Adam leaves them
        assert row[TR.COL_GLOBAL_STEP] == 2 and not head & moved
        assert math.isnan(row[TR.COL_RESPONSE_LOSS]) and row[TR.COL_AUGMENTED] == 0
    else:  # the joint TRN objective, and one tracklet removed from each Go window (it has several)
        assert row[TR.COL_GLOBAL_STEP] == 3 + 2 and head <= moved
        parts = row[TR.COL_RESPONSE_LOSS] + row[TR.COL_INTENTION_LOSS] + row[TR.COL_FUTURE_LOSS]
        assert row[TR.COL_LOSS] == pytest.approx(parts, rel=1e-5)
        assert row[TR.COL_AUGMENTED] == go_rows == 1


def test_resume_continues_at_the_saved_step_and_keeps_the_saved_log(tiny, tmp_path):
    config, dataset = tiny
    model = _model(config)
    saved_log = {c: [] for c in TR.TRAIN_LOG_COLUMNS}
    for c in TR.TRAIN_LOG_COLUMNS:
        saved_log[c].append(-7)  # a marker row, kept as it was
    optimizer = torch.optim.Adam(model.parameters(), lr=SETTINGS.stage2_lr)
    save_state(str(tmp_path), model=model, optimizer=optimizer, scaler=None, stage=2, step=1,
               log_rows=saved_log, fingerprint=SETTINGS.fingerprint)
    calls = []
    result = run_training(_model(config), config, dataset, SETTINGS, device="cpu", scratch=str(tmp_path),
                          progress=calls.append)

    assert result.resumed_from == (2, 1)
    assert calls == [3 + 1, 1]         # the steps already done, then the one step left
    assert result.steps == {"stage2": 2}
    assert result.log_rows[TR.COL_STEP] == [-7, 2]
    assert result.log_rows[TR.COL_GLOBAL_STEP] == [-7, 3 + 2]
    assert result.log_rows[TR.COL_STAGE] == [-7, 2]
