"""`fidelity` stage (fan-in over the SynthHDD counterfactual clips): masking vs removal from the world.

Beyond the paper.  The paper removes an object by masking it (its tracklet out of
the graph, its boxes out of the partial convolutions) and reads the change in
P(go) as the object's causal effect.  SynthHDD can render the same window with
the object never there (`removed`) and the ego re-simulated without it
(`resimulated`; stages/synth/counterfactual_video.py), written as short sessions
of split schemas/synth.py CF_SPLIT when a catalog's synth source sets
``counterfactual_video``.  This stage runs the trained model on every one of
them and, on each frame's reference session (CF_FACTUAL: the window as filmed),
the paper's masking intervention through the score stage's scorer; the table
and summary are in schemas/fidelity.py.

Objects and tracklets: the reference session's tracks carry the ground-truth
instance of each detection (`sim` tracking), so object k's masking is that of
the model object whose tracks hold k at the window's last frame (or, where k is
not detected there, latest in the window).  An object no tracklet holds has no
masking value: the paper's method cannot remove what it does not see.

A catalog without counterfactual clips plans no task for this stage.  The
model is the catalog's `train` artifact, or the file of the ``checkpoint`` param.
"""
from __future__ import annotations

from dataclasses import dataclass

import pandas as pd
import pyarrow as pa

from pipeline.stage import Stage, StageContext, content_path, execution_knob
from schemas import fidelity as FI
from schemas import synth as SY
from schemas import tracks as TK
from schemas import train as TR
from stages.scoring import DEFAULT_CHUNK_SIZE
from stages.scoring.baselines import window_seed


@dataclass(frozen=True)
class FidelityParams:
    chunk_size: int = execution_knob(DEFAULT_CHUNK_SIZE, "batch")  # rows per forward (score stage's meaning)
    intervention_path: str = execution_knob("auto", "batch")       # see stages/score.py
    bootstrap: int = 1000               # replicates of the summary's intervals
    seed: int = 0                       # of the bootstrap
    # a saved model (the train stage's CHECKPOINT_FILE) to measure instead of the catalog's own
    # train artifact: with `pipeline run --clips 'cf-*'` no train task is planned, so a model
    # trained elsewhere is measured on the counterfactual clips' perception alone
    checkpoint: str | None = content_path()

    def __post_init__(self):
        if self.chunk_size < 1 or self.bootstrap < 0:
            raise ValueError(f"fidelity: chunk_size must be >= 1 and bootstrap >= 0, got {self.chunk_size}, "
                             f"{self.bootstrap}")


def window_record(clip) -> dict:
    """The counterfactual session's row of the index (schemas/synth.py CF_WINDOW_COLUMNS)."""
    from stages.synth.counterfactual_release import window_record as record_of
    return record_of(clip, "fidelity")


def end_index(clip, record: dict, T: int) -> int:
    """Sampled index, in the clip, of the window ending at the record's Test2 frame."""
    from stages.synth.counterfactual_release import window_end_index
    return window_end_index(clip, record, T, "fidelity")


def instance_objects(tracks: pd.DataFrame, end: int, T: int) -> dict[int, int]:
    """instance id -> model object id: the object holding it at the last frame, else latest in the window."""
    rows = tracks[tracks[TK.COL_FRAME].between(end - T + 1, end) & (tracks[TK.COL_INSTANCE_ID] >= 0)]
    rows = rows.sort_values([TK.COL_FRAME, TK.COL_OBJECT_ID], ascending=[False, True])
    latest = rows.drop_duplicates(TK.COL_INSTANCE_ID)
    return dict(zip(latest[TK.COL_INSTANCE_ID].astype(int), latest[TK.COL_OBJECT_ID].astype(int)))


def run(ctx: StageContext) -> dict:
    import torch

    from stages.driver_model.checkpoint import load_checkpoint
    from stages.driver_model.windows import load_window
    from stages.metrics.fidelity import fidelity_summary
    from stages.scoring.droid import intervention_scorer, score_baseline

    params: FidelityParams = ctx.params
    if params.checkpoint:
        path = params.checkpoint
    elif "train" in ctx.inputs:
        path = ctx.inputs["train"].local_path(TR.CHECKPOINT_FILE)
    else:
        raise ValueError("fidelity: no model: no train artifact among the inputs (were the train clips filtered "
                         "out?) and no `checkpoint` param")
    model, config, _ = load_checkpoint(path, device=ctx.device)
    model.eval()
    T = config.frames
    groups: dict[tuple[str, int], dict] = {}
    for clip in ctx.clips:
        record = window_record(clip)
        key = (record[SY.COL_SESSION_ID], int(record[SY.COL_FRAME]))
        groups.setdefault(key, {})[(record[SY.COL_CF_KIND], int(record[SY.COL_INSTANCE_ID]))] = (clip, record)

    def window_of(clip, record):
        """The window of a counterfactual clip that ends at its record's Test2 frame."""
        return load_window(ctx.inputs["frames"][clip.clip_id], ctx.inputs["graphs"][clip.clip_id],
                           end_index(clip, record, T), T)

    rows = []
    for (session, frame), members in sorted(groups.items()):
        reference = members.get((SY.CF_FACTUAL, SY.CF_NO_OBJECT))
        if reference is None:
            raise ValueError(f"fidelity: session {session} frame {frame} has counterfactual clips but no "
                             f"{SY.CF_FACTUAL} reference clip")
        clip, record = reference
        end = end_index(clip, record, T)
        window = window_of(clip, record)
        scorer = intervention_scorer(model, params.intervention_path, ctx.device, params.chunk_size)
        with torch.inference_mode():
            base = scorer.predict(model, [window], ctx.device)[0]
            scores = scorer.score_window(model, window, ctx.device, baseline=base, placebo=False,
                                         seed=window_seed(clip.clip_id, frame))
        tracks = ctx.inputs["tracks"][clip.clip_id].table(TK.TRACKS_TABLE).to_pandas()
        objects = instance_objects(tracks, end, T)
        at = {int(t): i for i, t in enumerate(scores.track_ids)}
        go_of: dict[tuple[str, int], float] = {}
        for (kind, k), (cf_clip, cf_record) in sorted(members.items()):
            if kind == SY.CF_FACTUAL:
                continue
            p = score_baseline(model, window_of(cf_clip, cf_record), ctx.device)[0]   # one forward, no removal
            go_of[(kind, k)] = float(p[0])
        described = {k: r for (kind, k), (_, r) in members.items() if kind != SY.CF_FACTUAL}
        for k, r in sorted(described.items()):
            i = at.get(objects.get(k, -1))
            rows.append({FI.COL_SESSION_ID: session, FI.COL_FRAME: frame, FI.COL_INSTANCE_ID: k,
                         FI.COL_CLASS: r[SY.COL_CLASS], FI.COL_IS_RISK: bool(r[SY.COL_IS_RISK]),
                         FI.COL_RESPONSE: r[SY.COL_RESPONSE],
                         FI.COL_CANDIDATE: bool(i is not None and scores.candidate[i]),
                         FI.COL_GO_BASELINE: float(scores.go_baseline),
                         FI.COL_GO_MASKED: float(scores.go_removed[i]) if i is not None else float("nan"),
                         FI.COL_GO_REMOVED_VIDEO: go_of.get((SY.CF_VIDEO_REMOVED, k), float("nan")),
                         FI.COL_GO_RESIMULATED: go_of.get((SY.CF_VIDEO_RESIMULATED, k), float("nan"))})
    df = pd.DataFrame(rows, columns=list(FI.FIDELITY_COLUMNS))
    table = pa.Table.from_pandas(df, schema=FI.FIDELITY_SCHEMA, preserve_index=False)
    ctx.out.write_table(FI.FIDELITY_TABLE, table)
    summary = fidelity_summary(df, params.bootstrap, params.seed)
    ctx.out.write_json(FI.FIDELITY_SUMMARY, summary)
    return {"frames": summary[FI.SUMMARY_FRAMES], "pairs": len(df)}


STAGE = Stage(
    name="fidelity",
    run=run,
    version="1",
    inputs=("train", "graphs", "frames", "tracks"),
    params=FidelityParams,
    fan_in=True,
    splits=(SY.CF_SPLIT,),
    schema_version=FI.SCHEMA_VERSION,
    gpu=True,
    description="beyond the paper, SynthHDD only: P(go) after masking vs on rendered counterfactual windows "
                "(removed, resimulated) of Test2 frames",
)
