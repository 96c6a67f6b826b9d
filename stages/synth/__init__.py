"""SynthHDD: a seeded, causally labelled driving world written in the HDD layout.

Design note
-----------
``generate(out_dir, SynthParams(...))`` writes a complete release
(schemas/hdd_layout.py layout plus ground_truth/, schemas/synth.py) and
returns a small summary.  It is idempotent: a release whose _SUCCESS marker
and summary match the params is reused; otherwise the release is built in a
sibling temp folder and renamed into place, so a half-written release is never
read.  Sessions are independent (their own seed from (seed, index)) and can be
generated in worker processes; label and ground-truth tables are byte-identical
for the same params.

Modules: world (grid, ground tile, static boxes), paths, agents, planner (ego
IDM + constraints), scenarios (route, elements, agent timing), events (labels
from the trace), counterfactual, camera, render, scene (per-session renderable
state), session (writes one session), truth (read side), stats, cli.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta

import numpy as np

from pipeline.fingerprint import execution_fields
from pipeline.stage import execution_knob
from schemas import common as CM
from schemas import hdd_layout as HL
from schemas import synth as SY

__all__ = ["SynthParams", "generate", "process_map", "session_infos"]


@dataclass(frozen=True)
class SynthParams:
    sessions: int = 24
    seed: int = 0
    size: tuple[int, int] = (1280, 720)  # (W, H) source pixels
    fps: float = 30.0
    duration: float = 60.0               # seconds per session
    test_fraction: float = 0.3
    val_fraction: float = 0.1            # share of all sessions held out for validation / tuning
    hfov_deg: float = 80.0
    camera_height_m: float = 1.45
    pitch_deg: float = 1.5               # camera tilted down
    vibration: float = 1.0               # scale of pitch/roll/bounce jitter (0 = rigid camera)
    noise_sigma: float = 3.0             # sensor noise (uint8 levels)
    counterfactual: bool = True
    # "v1": the HDD-like world (pinned: same releases as before the field existed); "v2": v1 plus
    # bystanders nearer than the cause of a stop (stages/synth/scenarios.py build_session)
    recipe: str = "v1"
    workers: int = execution_knob(0)     # processes; 0 = min(2, cpus), 1 = in-process

    def __post_init__(self):
        size = tuple(int(x) for x in self.size)
        object.__setattr__(self, "size", size)
        if self.sessions < 1:
            raise ValueError(f"SynthParams.sessions must be >= 1, got {self.sessions}")
        if len(size) != 2 or min(size) < 16 or size[0] % 2 or size[1] % 2:
            raise ValueError(f"SynthParams.size must be (W, H), even, >= 16 px; got {self.size}")
        if not self.fps > 0 or not self.duration > 0:
            raise ValueError(f"SynthParams.fps and duration must be > 0; got {self.fps}, {self.duration}")
        if self.recipe not in ("v1", "v2"):
            raise ValueError(f"SynthParams.recipe must be 'v1' or 'v2', got {self.recipe!r}")
        if not 0.0 <= self.test_fraction < 1.0:
            raise ValueError(f"SynthParams.test_fraction must be in [0, 1); got {self.test_fraction}")
        if not self.val_fraction >= 0.0 or not self.test_fraction + self.val_fraction < 1.0:
            raise ValueError(f"SynthParams.val_fraction must be >= 0 with test_fraction + val_fraction < 1; "
                             f"got val_fraction={self.val_fraction}, test_fraction={self.test_fraction}")


def session_infos(params: SynthParams):
    """Session ids, folders and seeds (distinct minutes, HDD-style names)."""
    from stages.synth.session import SessionInfo

    base = datetime(2017, 6, 1, 9, 0, 0)
    out = []
    for k in range(params.sessions):
        dt = base + timedelta(minutes=2 * k)
        seed = int(np.random.SeedSequence([int(params.seed), k]).generate_state(1)[0])
        out.append(SessionInfo(index=k, session_id=dt.strftime("%Y%m%d%H%M"),
                               folder=f"{dt:%Y%m%d}/{dt:%Y-%m-%d-%H-%M-%S}_new_0.75", seed=seed))
    return out


def _spread(ids: list[str], n: int) -> list[str]:
    """n of ids, evenly spread (the scenario cycles rotate with the index)."""
    picks = sorted({int((q + 0.5) * len(ids) / n) for q in range(n)}) if n else []
    return [ids[p] for p in picks]


def test_sessions(params: SynthParams, ids: list[str]) -> list[str]:
    """Evenly spread test sessions; with test_fraction > 0 at least one, and one left over."""
    n_test = int(round(len(ids) * params.test_fraction))
    if params.test_fraction > 0 and len(ids) > 1:
        n_test = min(max(n_test, 1), len(ids) - 1)
    return _spread(ids, n_test)


def val_sessions(params: SynthParams, ids: list[str]) -> list[str]:
    """Evenly spread validation sessions among the non-test ones (val_fraction of all sessions);
    with val_fraction > 0 and at least two non-test sessions, at least one val and one train."""
    test = set(test_sessions(params, ids))
    rest = [i for i in ids if i not in test]
    n_val = int(round(len(ids) * params.val_fraction))
    if params.val_fraction > 0 and len(rest) > 1:
        n_val = max(n_val, 1)
    return _spread(rest, min(n_val, max(len(rest) - 1, 0)))


def _params_json(params: SynthParams) -> dict:
    d = asdict(params)
    d["size"] = list(params.size)
    for name in execution_fields(SynthParams):
        d.pop(name)  # does not change the output
    if d["recipe"] == "v1":
        d.pop("recipe")  # v1 releases written before recipes existed stay valid
    return d


def process_map(fn, jobs: list, workers: int = 0) -> list:
    """[fn(job) for job in jobs] in ``workers`` spawned processes (0 = min(2, cpus)); in this
    process with one worker, one job, or inside a daemon (a Dask worker cannot have children)."""
    workers = workers or min(2, os.cpu_count() or 1)
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        if not mp.current_process().daemon:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
                return list(ex.map(fn, jobs))
    return [fn(j) for j in jobs]


def _one(args):
    root, info, params = args
    from stages.synth.session import write_session

    return write_session(root, info, params)


def generate(out_dir: str, params: SynthParams) -> dict:
    """Write a SynthHDD release into out_dir (see module docstring); return its summary."""
    from stages.synth.session import write_parquet

    out_dir = os.path.abspath(out_dir)
    marker = os.path.join(out_dir, SY.SUCCESS_MARKER)
    summary_path = os.path.join(out_dir, SY.SUMMARY_FILE)
    if os.path.exists(marker) and os.path.exists(summary_path):
        with open(summary_path) as fh:
            summary = json.load(fh)
        if summary.get("params") == _params_json(params):
            return dict(summary, root=out_dir, reused=True)
    if os.path.exists(out_dir) and os.listdir(out_dir) and not os.path.exists(summary_path):
        raise FileExistsError(f"synth: {out_dir} exists and is not a SynthHDD release; refusing to overwrite it")
    t0 = time.time()
    tmp = f"{out_dir}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    infos = session_infos(params)
    results = process_map(_one, [(tmp, info, params) for info in infos], params.workers)
    import pandas as pd  # here, not at import: `pipeline status` declares this source without pandas

    rows = [r for res in results for r in res["events"]]  # not a column: write_session's result key
    events = pd.DataFrame(rows, columns=list(HL.EVENT_COLUMNS))
    events = events.astype({HL.COL_EVENT_TYPE: np.int64, HL.COL_START_MS: np.int64, HL.COL_END_MS: np.int64})
    risk = pd.DataFrame([r for res in results for r in res["risk_boxes"]], columns=list(HL.RISK_BOX_COLUMNS))
    risk = risk.astype({CM.COL_FRAME: np.int64, **{c: np.float32 for c in CM.BOX}, CM.COL_TRACK_ID: np.int64})
    for rel in (HL.EVENTS_FILE, HL.RISK_BOXES_FILE, *HL.SPLIT_FILES.values()):
        os.makedirs(os.path.dirname(os.path.join(tmp, rel)), exist_ok=True)
    write_parquet(events, os.path.join(tmp, HL.EVENTS_FILE))
    write_parquet(risk, os.path.join(tmp, HL.RISK_BOXES_FILE))
    ids = [i.session_id for i in infos]
    # the split is decided here, after the sessions are written: no session's content depends on it
    test = test_sessions(params, ids)
    val = val_sessions(params, ids)
    train = [i for i in ids if i not in test and i not in val]
    for name, lst in (("train", train), ("val", val), ("test", test)):
        with open(os.path.join(tmp, HL.SPLIT_FILES[name]), "w") as fh:
            fh.write("".join(f"{x}\n" for x in lst))
    summary = {"params": _params_json(params), "sessions": len(ids), "train": len(train), "val": len(val),
               "test": len(test),
               "frames": int(sum(r["frames"] for r in results)), "events": int(len(events)),
               "risk_boxes": int(len(risk)), "schema_version": SY.SCHEMA_VERSION}
    with open(os.path.join(tmp, SY.SUMMARY_FILE), "w") as fh:
        json.dump(summary, fh, indent=1, sort_keys=True)
    with open(os.path.join(tmp, SY.SUCCESS_MARKER), "w") as fh:
        fh.write("ok\n")
    if os.path.exists(marker) and os.path.exists(summary_path):
        with open(summary_path) as fh:
            if json.load(fh).get("params") == _params_json(params):
                # another process finished the same release meanwhile: keep theirs
                shutil.rmtree(tmp, ignore_errors=True)
                return dict(summary, root=out_dir, reused=True)
    if os.path.exists(out_dir):
        shutil.rmtree(out_dir)
    os.rename(tmp, out_dir)
    summary = dict(summary, root=out_dir, seconds=round(time.time() - t0, 2))
    return summary
