"""A counterfactual release: rendered counterfactual windows written as short sessions.

Design note
-----------
For evenly spread Test2 frames of a SynthHDD release's test sessions (frames
the model samples that carry a risk box) and every object visible there, each
counterfactual kind (stages/synth/counterfactual_video.py) is written as one
short session in the HDD layout: video, timestamps, CAN, calibration and the
ground truth the `sim` perception backends read; so is the frame's window as
filmed (kind CF_FACTUAL), the reference whose perception starts at the same
frame, so that the reference and a counterfactual differ by the object alone.  The pipeline then runs
perception on them like on any clip, so a model sees a counterfactual window
through exactly the inputs it sees a factual one through.

Each short session starts at a factual frame chosen so that sampling it at
``sample_fps`` picks the same source frames as sampling the whole session
(``aligned_start``): its last window is the factual window frame for frame,
apart from the object.  The index table (schemas/synth.py CF_WINDOW_COLUMNS)
links every short session to its factual session, frame, object and kind, and
a copy of its row sits in its ground-truth folder.

A counterfactual release of the *train* sessions (``split="train"``, what
training on rendered counterfactuals reads: stages/train.py
``counterfactual_windows``) picks its frames the same way among the train
sessions' risk-box frames, renders `removed` windows only, and writes no
CF_FACTUAL references (the factual windows are in the training set already).
Its windows are labelled with the session's counterfactual table (the truth the
labels stage hands to masking-based counterfactual training): Go where the
object is causal at the table's sample nearest the frame (within half a sample
period), Stop where it is not; an object the table does not list there is not
rendered.  Both training variants so learn from one and the same truth.  (The
`resimulated` kind's response differs in where the re-simulation starts: the
window's first frame, not the event's onset.)

Reading a counterfactual clip back: ``window_record`` (its index row, from its
ground-truth folder) and ``window_end_index`` (the sampled index of its window).

The release is built in a sibling temp folder and renamed into place with a
success marker and summary, like ``stages.synth.generate``; a release whose
summary matches the request is reused.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil

import numpy as np
import pandas as pd

from schemas import common as CM
from schemas import hdd_layout as HL
from schemas import labels as LB
from schemas import synth as SY
from stages.synth import counterfactual_video as CV
from stages.synth.session import camera_json, encode_video, write_parquet
from stages.sources.video import sample_indices

VERSION = "1"  # bump when what a counterfactual session holds changes
ALIGN_SEARCH = 200  # source frames searched back for an aligned start


SPLITS = ("test", "train")   # whose sessions a counterfactual release renders


def risk_frames(release_root: str, sample_fps: float, count: int, split: str = "test") -> pd.DataFrame:
    """``count`` evenly spread (session_id, frame) of the ``split`` sessions: sampled frames with a
    risk box (for the test sessions: Test2 frames)."""
    if split not in SPLITS:
        raise ValueError(f"counterfactual release: split must be one of {SPLITS}, got {split!r}")
    with open(os.path.join(release_root, HL.SPLIT_FILES[split])) as fh:
        sessions = {line.strip() for line in fh if line.strip()}
    risk = pd.read_parquet(os.path.join(release_root, HL.RISK_BOXES_FILE))
    risk = risk[risk[HL.COL_SESSION_ID].isin(sessions)]
    rows = []
    for sid, g in risk.groupby(HL.COL_SESSION_ID, sort=True):
        ego = pd.read_parquet(os.path.join(release_root, HL.GROUND_TRUTH_DIR, sid, SY.EGO_TABLE))
        sampled = set(sample_indices(ego[SY.COL_TIMESTAMP_MS].to_numpy(float), sample_fps).tolist())
        for f in sorted(set(g[SY.COL_FRAME].astype(int)) & sampled):
            rows.append((sid, f))
    if count < len(rows):
        rows = [rows[int((q + 0.5) * len(rows) / count)] for q in range(count)]
    return pd.DataFrame(rows, columns=[SY.COL_SESSION_ID, SY.COL_FRAME])


def test2_frames(release_root: str, sample_fps: float, count: int) -> pd.DataFrame:
    """``count`` evenly spread Test2 frames (session_id, frame) of the test sessions."""
    return risk_frames(release_root, sample_fps, count, "test")


def window_record(clip, stage: str) -> dict:
    """The counterfactual clip's row of the index (schemas/synth.py CF_WINDOW_COLUMNS), from its
    ground-truth folder; a clear error naming ``stage`` and the clip where there is none."""
    gt = getattr(clip.meta, "ground_truth_dir", None)
    path = os.path.join(gt, SY.CF_WINDOW_FILE) if gt else None
    if not path or not os.path.isfile(path):
        raise ValueError(f"{stage}: clip {clip.clip_id} has no {SY.CF_WINDOW_FILE} in its ground truth "
                         f"({gt}); is it a counterfactual clip of a synth source?")
    with open(path) as fh:
        record = json.load(fh)
    missing = [c for c in SY.CF_WINDOW_COLUMNS if c not in record]
    if missing:
        raise ValueError(f"{stage}: {path} lacks {missing}")
    return record


def window_end_index(clip, record: dict, T: int, stage: str) -> int:
    """Sampled index, in the clip, of the window ending at the record's frame."""
    local = int(record[SY.COL_FRAME]) - int(record[SY.COL_START_FRAME])
    frames = list(clip.meta.sampled_source_frames)
    if local not in frames or frames.index(local) < T - 1:
        raise ValueError(f"{stage}: clip {clip.clip_id} holds no whole window ending at its source frame {local}")
    return frames.index(local)


def aligned_start(ts_ms: np.ndarray, end: int, sample_fps: float, window: int) -> tuple[int, int]:
    """(first, last) source frames of a short session whose own sampling ends with the factual
    window of ``window`` sampled frames ending at ``end`` (see module note)."""
    sampled = sample_indices(ts_ms, sample_fps)
    at = np.nonzero(sampled == end)[0]
    if not len(at) or at[0] < window - 1:
        raise ValueError(f"frame {end} is not the last frame of a sampled window")
    want = sampled[at[0] - window + 1: at[0] + 1]
    for first in range(int(want[0]), max(int(want[0]) - ALIGN_SEARCH, -1), -1):
        for last in (end, end + 1, end + 2):
            if last >= len(ts_ms):
                break
            own = sample_indices(ts_ms[first:last + 1], sample_fps) + first
            if len(own) >= window and np.array_equal(own[-window:], want):
                return first, last
    raise ValueError(f"no short session within {ALIGN_SEARCH} frames before frame {end} samples like the session")


def _rebased(table: pd.DataFrame, first: int, last: int, ts0: int) -> pd.DataFrame:
    """Rows of frames first..last renumbered from 0, timestamps (where there are) from 0."""
    out = table[table[SY.COL_FRAME].between(first, last)].copy()
    out[SY.COL_FRAME] = out[SY.COL_FRAME] - first
    if SY.COL_TIMESTAMP_MS in out:
        out[SY.COL_TIMESTAMP_MS] = out[SY.COL_TIMESTAMP_MS] - ts0
    return out.reset_index(drop=True)


def write_counterfactual_session(root: str, cf_id: str, world: CV.SessionWorld, scene, first: int, last: int,
                                 record: dict) -> None:
    """One short session (frames first..last of ``scene``) in the HDD layout under root."""
    sdir = os.path.join(root, cf_id)
    gdir = os.path.join(root, HL.GROUND_TRUTH_DIR, cf_id)
    vdir = os.path.join(sdir, os.path.dirname(HL.TIMESTAMPS_FILE))
    for d in (vdir, os.path.join(sdir, os.path.dirname(HL.CAN_FILE)), gdir):
        os.makedirs(d, exist_ok=True)
    ts0 = int(scene.ego[SY.COL_TIMESTAMP_MS].iloc[first])
    ego = _rebased(scene.ego.reset_index(drop=True)[list(SY.EGO_COLUMNS)], first, last, ts0)
    cam = camera_json(world.plan, world.camera, dataclasses.replace(world.info, session_id=cf_id), world.params)
    for p in (os.path.join(gdir, SY.CAMERA_FILE), os.path.join(sdir, HL.CALIBRATION_FILE)):
        with open(p, "w") as fh:
            json.dump(cam, fh, indent=1, sort_keys=True)
    write_parquet(ego[list(SY.CAN_COLUMNS)], os.path.join(sdir, HL.CAN_FILE))
    ego[list(HL.TIMESTAMPS_COLUMNS)].to_csv(os.path.join(sdir, HL.TIMESTAMPS_FILE), index=False)
    write_parquet(ego, os.path.join(gdir, SY.EGO_TABLE))
    write_parquet(_rebased(scene.agents, first, last, ts0), os.path.join(gdir, SY.AGENTS_TABLE))
    write_parquet(world.appearance[list(SY.APPEARANCE_COLUMNS)], os.path.join(gdir, SY.APPEARANCE_TABLE))
    with open(os.path.join(gdir, SY.CF_WINDOW_FILE), "w") as fh:
        json.dump(record, fh, indent=1, sort_keys=True)
    images = CV.render_frames(world, scene, range(first, last + 1))
    encode_video(images, os.path.join(vdir, f"{cf_id}.mp4"), world.camera.fps, (world.camera.width,
                                                                               world.camera.height))


def _visible_objects(world: CV.SessionWorld, frame: int) -> pd.DataFrame:
    boxes = world.scene().boxes(frame)
    return boxes[boxes[SY.COL_VISIBLE_FRACTION] > 0].sort_values(SY.COL_INSTANCE_ID)


def _record(cf_id: str, sid: str, end: int, first: int, kind: str, instance_id: int = SY.CF_NO_OBJECT,
            cls: str = "", is_risk: bool = False, response: str = HL.RESPONSE_STOP) -> dict:
    return {SY.COL_CF_SESSION_ID: cf_id, SY.COL_SESSION_ID: sid, SY.COL_FRAME: int(end),
            SY.COL_START_FRAME: int(first), SY.COL_INSTANCE_ID: int(instance_id), SY.COL_CLASS: cls,
            SY.COL_CF_KIND: kind, SY.COL_IS_RISK: bool(is_risk), SY.COL_RESPONSE: response}


def write_session_windows(args) -> list[dict]:
    """Every short session of one factual session's picked frames, under tmp; their index rows."""
    release_root, tmp, sid, ends, risk_ids_at, kinds, sample_fps, window, labels = args
    references = labels is None   # a test release: references, responses re-simulated; a train one: labelled
    world = CV.release_world(release_root, sid)
    ts = world.ego[SY.COL_TIMESTAMP_MS].to_numpy(float)
    rows = []
    for end in ends:
        first, last = aligned_start(ts, end, sample_fps, window)
        if references:
            # the reference: its perception starts where the counterfactuals' starts, so the two differ by k alone
            record = _record(f"cf-{sid}-{end:06d}-{SY.CF_FACTUAL}", sid, end, first, SY.CF_FACTUAL)
            write_counterfactual_session(tmp, record[SY.COL_CF_SESSION_ID], world, world.scene(), first, last, record)
            rows.append(record)
        for obj in _visible_objects(world, end).itertuples(index=False):
            k = int(obj.instance_id)
            if labels is not None and (end, k) not in labels:
                continue
            resim = CV.resimulated(world, k, first, end) if labels is None else None
            for kind in kinds:
                scene = resim.scene if kind == SY.CF_VIDEO_RESIMULATED else CV.removed_scene(world, k)
                record = _record(f"cf-{sid}-{end:06d}-{k}-{kind}", sid, end, first, kind, k, str(obj._1),
                                 k in risk_ids_at[end], resim.response if labels is None else labels[(end, k)])
                write_counterfactual_session(tmp, record[SY.COL_CF_SESSION_ID], world, scene, first, last, record)
                rows.append(record)
    return rows


def table_labels(release_root: str, sid: str, ends, sample_fps: float) -> dict[tuple[int, int], str]:
    """(frame, instance id) -> go / stop of a session's frames, from its counterfactual table: the
    sample nearest each frame within half a sample period, the labels stage's own rule (module note)."""
    from stages.labels import box_tolerance, counterfactual_rows

    gt = os.path.join(release_root, HL.GROUND_TRUTH_DIR, sid)
    with open(os.path.join(gt, SY.CAMERA_FILE)) as fh:
        fps = float(json.load(fh)["fps"])
    ends = np.asarray(ends, np.int64)
    rows = counterfactual_rows(os.path.join(gt, SY.COUNTERFACTUAL_TABLE), ends, ends,
                               box_tolerance(fps, sample_fps)).to_pydict()
    return {(int(f), int(k)): HL.RESPONSE_GO if causal else HL.RESPONSE_STOP
            for f, k, causal in zip(rows[LB.COL_WINDOW_END_FRAME], rows[LB.COL_INSTANCE_ID], rows[LB.COL_CAUSAL])}


def build_counterfactual_release(release_root: str, out_dir: str, kinds: tuple[str, ...], frames: int,
                                 sample_fps: float, window: int, workers: int = 0, split: str = "test") -> dict:
    """Write (or reuse) the counterfactual release of ``release_root``'s ``split`` sessions into
    out_dir; its summary.  ``workers`` processes write the factual sessions' windows (0 = min(2,
    cpus), 1 = in-process).  A test release holds a CF_FACTUAL reference per frame, a train
    release none (module note)."""
    unknown = [k for k in kinds if k not in SY.CF_VIDEO_KINDS]
    if unknown or not kinds:
        raise ValueError(f"counterfactual kinds must be some of {SY.CF_VIDEO_KINDS}, got {list(kinds)}")
    request = {"release": os.path.basename(os.path.normpath(release_root)), "kinds": list(kinds), "frames": int(frames),
               "sample_fps": float(sample_fps), "window": int(window), "version": VERSION}
    if split != "test":   # a test release's request (and so its reuse) is as it was before train releases
        request["split"] = split   # not a column: a key of the release's request
        if tuple(kinds) != (SY.CF_VIDEO_REMOVED,):
            raise ValueError(f"a counterfactual release of the {split} sessions renders {SY.CF_VIDEO_REMOVED!r} "
                             f"windows only, got {list(kinds)}")
    summary_path = os.path.join(out_dir, SY.SUMMARY_FILE)
    if os.path.isfile(os.path.join(out_dir, SY.SUCCESS_MARKER)) and os.path.isfile(summary_path):
        with open(summary_path) as fh:
            summary = json.load(fh)
        if summary.get("request") == request:
            return summary
    tmp = f"{out_dir}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    picks = risk_frames(release_root, sample_fps, frames, split)
    risk = pd.read_parquet(os.path.join(release_root, HL.RISK_BOXES_FILE))
    jobs = []
    for sid, group in picks.groupby(SY.COL_SESSION_ID, sort=True):
        ends = [int(e) for e in group[SY.COL_FRAME]]
        mine = risk[risk[HL.COL_SESSION_ID] == sid]
        risk_ids_at = {e: {int(t) for t in mine[mine[SY.COL_FRAME] == e][CM.COL_TRACK_ID]} for e in ends}
        labels = None if split == "test" else table_labels(release_root, sid, ends, sample_fps)
        jobs.append((release_root, tmp, sid, ends, risk_ids_at, tuple(kinds), float(sample_fps), int(window), labels))
    from stages.synth import process_map

    rows = [r for res in process_map(write_session_windows, jobs, workers) for r in res]
    table = pd.DataFrame(rows, columns=list(SY.CF_WINDOW_COLUMNS)).astype(
        {SY.COL_FRAME: np.int64, SY.COL_START_FRAME: np.int64, SY.COL_INSTANCE_ID: np.int64, SY.COL_IS_RISK: bool})
    write_parquet(table, os.path.join(tmp, SY.CF_WINDOWS_TABLE))
    summary = {"request": request, "sessions": len(table), "frames": int(len(picks)),
               "schema_version": SY.SCHEMA_VERSION}
    with open(os.path.join(tmp, SY.SUMMARY_FILE), "w") as fh:
        json.dump(summary, fh, indent=1, sort_keys=True)
    with open(os.path.join(tmp, SY.SUCCESS_MARKER), "w") as fh:
        fh.write("ok\n")
    if os.path.exists(out_dir):
        shutil.rmtree(out_dir)
    os.rename(tmp, out_dir)
    return summary
