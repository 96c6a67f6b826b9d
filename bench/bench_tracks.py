"""The `tracks` stage: identity quality per tracking setting, and throughput.

    .venv/bin/python bench/bench_tracks.py identity [--catalog data_catalog.yaml] [--sessions N]
    .venv/bin/python bench/bench_tracks.py throughput [--frames-sim 300] [--frames-tv 4] [--threads 2]

`identity` (the default): on the catalog's SynthHDD sessions (the demo's by
default; their `labels` must exist: `pipeline run --until labels`), every
setting of tracking rate (the sampled 3 fps, or 9 fps = track_fps 10 with
m = 3 tracking frames per model frame), sim misses (independent per frame, or
correlated over 1 s: the default) and stitching (off, motion, and the
oracle_identity upper bound) runs the real `track_clip` on frames rendered
from the session's ground truth (SessionTruth.image; the pipeline reads the
same renders through H.264, so appearance differs slightly), at the model's
frames:
  - MOTA, IDF1, HOTA (TrackEval, mean over sessions) and ID switches (sum) of
    the objects against the true instances, where ground truth = the objects
    the sim detector can see at all (detection probability > 0.3);
  - false merges: stitched objects (two or more tracklets) whose tracklets'
    majority true instances differ, as a share of stitched objects;
  - over every Stop window with a known risk object (all splits: the dense
    set's definition without the split filter, for enough events): the share
    where the risk object is exactly one object, the share where it is one
    Deep SORT tracklet, and the mean share of the window's 20 frames in which
    it is tracked (frames before it is visible included);
  - seconds per model frame of detect + embed + track + stitch.

`causation`: Test2 with one fixed model and the rest of the pipeline
unchanged.  The catalog's own pipeline runs to `train` (the demo's model);
then, per setting, the catalog with that setting's `frames` / `tracks` params
and ``train: {init_checkpoint: <that model>, 0 steps}`` runs to `evaluate`
(tracks, unproject, graphs, score, evaluate are recomputed; the model is the
same file), and the test sessions' Test2 rows are printed: mAcc of Causation,
Correlation, nearest and largest_box with 95 % event-bootstrap intervals, the
paired Causation - nearest / largest_box differences, and mean fragments per
scored object.  Paired across settings: the same model and the same events.

    .venv/bin/python bench/bench_tracks.py causation [--catalog data_catalog.yaml] [--scheduler sync]

`throughput`: `sim`: the sim detector over SynthHDD ground truth when ``stages.synth`` can
generate a session, otherwise over a procedural truth of 12 moving objects
(said in the output), at 640x360, hist embedder.  `torchvision`: a randomly
initialised ``maskrcnn_resnet50_fpn`` (resnet50 FPN, weights saved to a temp
file and loaded through the real loader) on 640x360 frames on the CPU, at
torchvision's default resize (min_size 800) and at native size (min_size 360).
Random weights give few boxes above threshold, so tracking cost is not
represented there; the detector dominates anyway.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from stages.perception import detection as det  # noqa: E402
from stages.perception.deepsort.embedders import EmbedderParams, build_embedder  # noqa: E402
from stages.perception.deepsort.tracker import TrackerParams  # noqa: E402
from stages.tracks import track_clip  # noqa: E402

W, H = 640, 360


class MovingTruth:
    """12 objects drifting across the frame (SessionTruth ``boxes`` contract, source px = 640x360)."""

    def __init__(self, n=12, seed=0):
        rng = np.random.default_rng(seed)
        self.x0, self.vx = rng.uniform(0, W, n), rng.normal(0, 6, n)
        self.h = rng.uniform(20, 120, n)
        self.n = n

    def boxes(self, f):
        import pandas as pd

        cx = (self.x0 + self.vx * f) % W
        h = self.h
        return pd.DataFrame({"instance_id": np.arange(self.n), "class": "car", "x1": cx - h * 0.7,
                             "y1": 200 - h / 2, "x2": cx + h * 0.7, "y2": 200 + h / 2, "visible_fraction": 0.9,
                             "truncation": 0.0, "depth_m": 3000 / h, "x": 0.0, "y": 0.0, "z": 3000 / h})


def synth_truth(tmp):
    """SessionTruth of a generated 100 s SynthHDD session (30 fps, 640x360), or None if unavailable."""
    try:
        from stages.synth import SynthParams, generate  # type: ignore
        from stages.synth.truth import SessionTruth

        generate(tmp, SynthParams(sessions=1, size=(W, H), fps=30, duration=100, workers=1))
        gt_dirs = sorted(dp for dp, _, files in os.walk(tmp) if "camera.json" in files)
        return SessionTruth.load(gt_dirs[0])
    except Exception as exc:  # noqa: BLE001 - the bench falls back and says so
        print(f"  (SynthHDD unavailable: {type(exc).__name__}: {str(exc)[:80]}; using procedural truth)")
        return None


def render(truth, frames, rng):
    """(F, H, W, 3) uint8: noise background with each truth box painted its own colour."""
    colours = rng.integers(0, 256, (10_000, 3))
    images = rng.integers(60, 120, (len(frames), H, W, 3), dtype=np.uint8)
    for img, f in zip(images, frames):
        if hasattr(truth, "image"):  # SynthHDD renders its own frames
            img[:] = truth.image(int(f), (W, H))
            continue
        gt = truth.boxes(int(f))
        sx, sy = W / truth_size(truth)[0], H / truth_size(truth)[1]
        for iid, x1, y1, x2, y2 in gt[["instance_id", "x1", "y1", "x2", "y2"]].itertuples(index=False):
            x1, x2 = (np.clip([x1 * sx, x2 * sx], 0, W)).astype(int)
            y1, y2 = (np.clip([y1 * sy, y2 * sy], 0, H)).astype(int)
            img[y1:y2, x1:x2] = colours[int(iid) % len(colours)]
    return images


def truth_size(truth):
    cam = getattr(truth, "camera", None)
    return (cam["width"], cam["height"]) if isinstance(cam, dict) else (W, H)


# ------------------------------------------------------------------ identity ---

SETTINGS = [  # (label, track_fps, miss correlation s, stitch mode)
    (f"{rate} {misses} {stitch}", fps, corr, stitch)
    for rate, fps in (("3fps", None), ("9fps", 10.0))
    for misses, corr in (("indep", 0.0), ("corr1s", 1.0))
    for stitch in ("off", "motion", "oracle_identity")
]


def _session_inputs(clip, labels_reader, max_step: int):
    """Truth, model frames, the tracking series of max_step and its rendered images, Stop windows."""
    from schemas import labels as LB
    from stages.frames import tracking_series
    from stages.synth.truth import SessionTruth

    truth = SessionTruth.load(clip.meta.ground_truth_dir)
    model = np.asarray(clip.meta.sampled_source_frames, np.int64)
    times = np.asarray(clip.meta.sampled_timestamps_ms, np.int64)
    series, _, _ = tracking_series(model, times, max_step)
    images = {int(f): truth.image(int(f), (W, H)) for f in np.unique(series)}
    win = labels_reader.table(LB.WINDOWS_TABLE).to_pandas()
    stops = win[(win[LB.COL_RESPONSE] == LB.RESPONSE_STOP) & (win[LB.COL_RISK_TRACK_ID] >= 0)]
    return truth, model, times, images, stops[[LB.COL_WINDOW_END_IDX, LB.COL_RISK_TRACK_ID]].to_numpy(np.int64)


def _run_setting(clip, truth, model, times, images, fps, corr, stitch):
    from schemas import frames as FR
    from stages.frames import tracking_series
    from stages.tracks import Stitching, TracksParams

    p = TracksParams(track_fps=fps, sim_miss_correlation_s=corr, stitch=stitch)
    step = FR.track_step(3.0, fps)
    series, _, _ = tracking_series(model, times, step)
    rate = 3.0 * step
    source_size = tuple(int(x) for x in clip.meta.source_size)
    detector = det.SimDetector(truth, clip.clip_id, source_size, (W, H), p.sim(), p.score_threshold, p.top_k,
                               source_fps=float(clip.meta.source_fps))
    embedder = build_embedder(p.embedder_params())
    stack = np.stack([images[int(f)] for f in series])
    t0 = time.perf_counter()
    _, tracks = track_clip(detector, embedder, stack, series, p.tracker(rate), 4, step,
                           Stitching(stitch, p.stitching(rate)))
    return tracks.to_pandas(), time.perf_counter() - t0, detector


def _identity_metrics(tracks, truth, model, detector, stops, clip):
    from schemas import tracks as TK
    from stages.perception.deepsort.metrics import tracking_metrics

    scale = np.array([W / clip.meta.source_size[0], H / clip.meta.source_size[1]] * 2)
    gt_ids, gt_boxes, tr_ids, tr_boxes = [], [], [], []
    by_frame = dict(tuple(tracks.groupby(TK.COL_FRAME)))
    for k, f in enumerate(model):
        gt = truth.boxes(int(f))
        boxes = gt[["x1", "y1", "x2", "y2"]].to_numpy(float).reshape(-1, 4) * scale
        p = detector.detection_probability(gt["visible_fraction"].to_numpy(float),
                                           np.maximum(gt["depth_m"].to_numpy(float), 0), boxes[:, 3] - boxes[:, 1])
        keep = p > 0.3
        gt_ids.append(gt["instance_id"].to_numpy(np.int64)[keep])
        gt_boxes.append(boxes[keep])
        rows = by_frame.get(k)
        tr_ids.append(np.zeros(0, np.int64) if rows is None else rows[TK.COL_OBJECT_ID].to_numpy())
        tr_boxes.append(np.zeros((0, 4)) if rows is None else rows[list(TK.BOX_COLUMNS)].to_numpy(float))
    metrics = tracking_metrics(gt_ids, gt_boxes, tr_ids, tr_boxes)

    from stages.perception.deepsort.stitching import majority_instance

    majority = tracks.groupby(TK.COL_TRACK_ID)[TK.COL_INSTANCE_ID].agg(lambda s: majority_instance(s.to_numpy()))
    frag = tracks.groupby(TK.COL_OBJECT_ID)[TK.COL_TRACK_ID].unique()
    stitched = [ts_ for ts_ in frag if len(ts_) > 1]
    false = sum(len({majority[t] for t in ts_} - {-1}) > 1 for ts_ in stitched)

    one_object = one_track = 0
    shares = []
    for end, risk in stops:
        rows = tracks[(tracks[TK.COL_FRAME] > end - 20) & (tracks[TK.COL_FRAME] <= end)
                      & (tracks[TK.COL_INSTANCE_ID] == risk)]
        one_object += rows[TK.COL_OBJECT_ID].nunique() == 1
        one_track += rows[TK.COL_TRACK_ID].nunique() == 1
        shares.append(rows[TK.COL_FRAME].nunique() / 20)
    return metrics, len(stitched), false, one_object, one_track, shares


def identity(args):
    from pipeline.api import Project
    from schemas import tracks as TK

    project = Project.load(args.catalog)
    clips = [c for c in project.clips() if c.meta.ground_truth_dir][: args.sessions or None]
    print(f"{len(clips)} SynthHDD clips of {args.catalog}; settings: rate, sim misses, stitching")
    agg = {label: {"mota": [], "idf1": [], "hota": [], "idsw": 0, "stitched": 0, "false": 0, "objects": 0,
                   "tracks": 0, "one_obj": 0, "one_trk": 0, "shares": [], "seconds": 0.0, "frames": 0, "stops": 0}
           for label, *_ in SETTINGS}
    t_render = time.perf_counter()
    for clip in clips:
        truth, model, times, images, stops = _session_inputs(clip, project.reader("labels", clip.clip_id), 3)
        for label, fps, corr, stitch in SETTINGS:
            tracks, seconds, detector = _run_setting(clip, truth, model, times, images, fps, corr, stitch)
            m, n_st, n_false, one_obj, one_trk, shares = _identity_metrics(tracks, truth, model, detector, stops,
                                                                           clip)
            a = agg[label]
            a["mota"].append(m["MOTA"]), a["idf1"].append(m["IDF1"]), a["hota"].append(m["HOTA"])
            a["idsw"] += m["IDSW"]
            a["stitched"] += n_st
            a["false"] += n_false
            a["objects"] += tracks[TK.COL_OBJECT_ID].nunique()
            a["tracks"] += tracks[TK.COL_TRACK_ID].nunique()
            a["one_obj"] += one_obj
            a["one_trk"] += one_trk
            a["shares"] += shares
            a["seconds"] += seconds
            a["frames"] += len(model)
            a["stops"] += len(stops)
    print(f"(wall {time.perf_counter() - t_render:.0f} s incl. rendering)")
    print(f"{'setting':30s} {'MOTA':>6s} {'IDF1':>6s} {'HOTA':>6s} {'IDSW':>5s} {'tracks':>6s} {'objects':>7s} "
          f"{'stitched':>8s} {'false%':>6s} {'risk=1obj':>9s} {'risk=1trk':>9s} {'tracked':>7s} {'ms/frame':>8s}")
    for label, *_ in SETTINGS:
        a = agg[label]
        false = 100 * a["false"] / a["stitched"] if a["stitched"] else 0.0
        print(f"{label:30s} {np.mean(a['mota']):6.3f} {np.mean(a['idf1']):6.3f} {np.mean(a['hota']):6.3f} "
              f"{a['idsw']:5d} {a['tracks']:6d} {a['objects']:7d} {a['stitched']:8d} {false:6.1f} "
              f"{a['one_obj'] / max(a['stops'], 1):9.3f} {a['one_trk'] / max(a['stops'], 1):9.3f} "
              f"{np.mean(a['shares']):7.3f} {1000 * a['seconds'] / max(a['frames'], 1):8.1f}")
    print(f"{agg[SETTINGS[0][0]]['stops']} Stop windows with a risk object; {agg[SETTINGS[0][0]]['frames']} model "
          "frames; ms/frame = detect + embed + track + stitch per model frame (9 fps tracks 3 frames per model "
          "frame)")


# ----------------------------------------------------------------- causation ---

CAUSATION_SETTINGS = [  # (label, track_fps, miss correlation s, stitch mode)
    ("before: 3fps indep off", None, 0.0, "off"),
    ("3fps indep oracle", None, 0.0, "oracle_identity"),
    ("3fps corr1s off", None, 1.0, "off"),
    ("3fps corr1s motion", None, 1.0, "motion"),
    ("3fps corr1s oracle", None, 1.0, "oracle_identity"),
    ("9fps corr1s off", 10.0, 1.0, "off"),
    ("9fps corr1s motion", 10.0, 1.0, "motion"),
    ("9fps corr1s oracle", 10.0, 1.0, "oracle_identity"),
]


def setting_catalog(raw, checkpoint: str, fps, corr: float, stitch: str) -> dict:
    """The catalog with one tracking setting and the fixed model (0 training steps from `checkpoint`)."""
    from stages.report.ablations import merge_train_params

    raw = merge_train_params(raw, {"init_checkpoint": checkpoint, "stage1_iters": 0, "stage2_iters": 0})
    # every setting keeps the 9 fps tracking series in `frames` (3 fps tracking ignores it), so frames,
    # segmentation and depth are shared by all settings
    raw = merge_train_params(raw, {"track_fps": 10.0}, stage="frames")
    return merge_train_params(raw, {"track_fps": fps, "sim_miss_correlation_s": corr, "stitch": stitch},
                              stage="tracks")


def set_row(evaluation, set_name: str) -> dict:
    """Test-session Test2 numbers of one set (labels' test2 / test2_mid / test2_dense), all frames."""
    from schemas import evaluation as EV
    from schemas import scores as SC

    droid = evaluation.table(EV.DROID_TABLE).to_pandas()
    droid = droid[(droid[EV.COL_SPLIT] == EV.SPLIT_TEST) & (droid[EV.COL_SET] == set_name)
                  & (droid[EV.COL_SUBSET] == EV.SUBSET_ALL) & (droid[EV.COL_SCENARIO] == EV.SCENARIO_ALL)]
    droid = droid.set_index(EV.COL_METHOD)
    paired = evaluation.table(EV.PAIRED_TABLE).to_pandas()
    paired = paired[(paired[EV.COL_SPLIT] == EV.SPLIT_TEST) & (paired[EV.COL_SET] == set_name)
                    & (paired[EV.COL_SUBSET] == EV.SUBSET_ALL) & (paired[EV.COL_SCENARIO] == EV.SCENARIO_ALL)
                    & (paired[EV.COL_METHOD] == SC.METHOD_CAUSATION)].set_index(EV.COL_BASELINE)
    row = {"frames": int(droid[EV.COL_WINDOWS].max()) if len(droid) else 0}
    for method in (SC.METHOD_CAUSATION, SC.METHOD_CORRELATION, SC.METHOD_NEAREST, SC.METHOD_LARGEST_BOX):
        for suffix in ("", EV.LO, EV.HI):
            row[f"macc_{method}{suffix}"] = float(droid[EV.COL_MACC + suffix].get(method, np.nan))
    for other in (SC.METHOD_NEAREST, SC.METHOD_LARGEST_BOX):
        for suffix in ("", EV.LO, EV.HI):
            row[f"causation_minus_{other}{suffix}"] = float(paired["diff_macc" + suffix].get(other, np.nan))
    return row


def print_set_rows(rows: list[tuple[str, dict]], set_name: str) -> None:
    print(f"--- {set_name}, test sessions: mAcc [95 % event-bootstrap interval]; paired differences")
    for label, r in rows:
        f = lambda m: f"{r[f'macc_{m}']:.3f} [{r[f'macc_{m}_lo']:.3f}, {r[f'macc_{m}_hi']:.3f}]"  # noqa: E731
        d = lambda m: (f"{r[f'causation_minus_{m}']:+.3f} [{r[f'causation_minus_{m}_lo']:+.3f}, "  # noqa: E731
                       f"{r[f'causation_minus_{m}_hi']:+.3f}]")
        print(f"{label:26s} n={r['frames']:4d} causation {f('causation')} correlation {r['macc_correlation']:.3f} "
              f"nearest {r['macc_nearest']:.3f} largest_box {r['macc_largest_box']:.3f} | "
              f"c-nearest {d('nearest')} c-largest {d('largest_box')}", flush=True)


def causation(args):
    import json

    import pandas as pd

    from pipeline.api import Project
    from schemas import scores as SC
    from schemas import train as TR

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_seeds import seed_row

    base = Project.load(args.catalog)
    t0 = time.perf_counter()
    report = base.run(until="train", scheduler=args.scheduler)
    if not report.ok:
        raise SystemExit(f"base pipeline failed: {report.failures[:3]}")
    checkpoint = base.reader("train").local_path(TR.CHECKPOINT_FILE)
    print(f"fixed model: {checkpoint} ({time.perf_counter() - t0:.0f} s to train or find it)", flush=True)
    rows, projects = [], []
    for label, fps, corr, stitch in CAUSATION_SETTINGS:
        project = Project.from_dict(setting_catalog(base.catalog.raw, checkpoint, fps, corr, stitch),
                                    base_dir=base.catalog.base_dir)
        projects.append(project)
        t0 = time.perf_counter()
        report = project.run(until="evaluate", scheduler=args.scheduler)
        if not report.ok:
            raise SystemExit(f"{label}: pipeline failed: {report.failures[:3]}")
        row = seed_row(project, 0, time.perf_counter() - t0)
        risk = pd.concat([r.table(SC.RISK_SCORES_TABLE, columns=[SC.COL_METHOD, SC.COL_TEST2, SC.COL_FRAGMENTS])
                          .to_pandas() for r in project.readers("score").values()])
        risk = risk[(risk[SC.COL_METHOD] == SC.METHOD_CAUSATION) & risk[SC.COL_TEST2]]
        row = {"setting": label, "fragments_mean": float(risk[SC.COL_FRAGMENTS].mean()), **row}
        rows.append(row)
        keep = ("setting", "wall_s", "test2_frames", "macc_causation", "macc_causation_lo", "macc_causation_hi",
                "macc_correlation", "macc_nearest", "macc_largest_box", "causation_minus_nearest",
                "causation_minus_nearest_lo", "causation_minus_nearest_hi", "causation_minus_largest_box",
                "causation_minus_largest_box_lo", "causation_minus_largest_box_hi", "placebo_mean_delta",
                "fragments_mean")
        print(json.dumps({k: round(row[k], 3) if isinstance(row[k], float) else row[k] for k in keep}), flush=True)
    table = pd.DataFrame(rows).set_index("setting")
    cols = ["test2_frames", "macc_causation", "macc_causation_lo", "macc_causation_hi", "macc_correlation",
            "macc_nearest", "macc_largest_box", "causation_minus_nearest", "causation_minus_largest_box",
            "placebo_mean_delta", "fragments_mean"]
    with pd.option_context("display.width", 250, "display.precision", 3, "display.max_columns", None):
        print(table[cols])
    for set_name in ("test2", "test2_dense"):
        print_set_rows([(r["setting"], set_row(p.reader("evaluate"), set_name)) for r, p in zip(rows, projects)],
                       set_name)


# ---------------------------------------------------------------- throughput ---


def bench(name, detector, images, source_frames, embedder="hist", **emb):
    e = build_embedder(EmbedderParams(kind=embedder, **emb))
    t0 = time.perf_counter()
    dets, tracks = track_clip(detector, e, images, source_frames, TrackerParams(), batch_size=4)
    dt = time.perf_counter() - t0
    n = len(source_frames)
    print(f"{name:48s} {n:5d} frames {dt:8.2f} s {n / dt:9.2f} frames/s  "
          f"({dets.num_rows} detections, {len(set(tracks.column('track_id').to_pylist()))} tracks)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", nargs="?", choices=("identity", "causation", "throughput"), default="identity")
    ap.add_argument("--scheduler", default="sync", help="causation: sync | local | tcp://host:port")
    ap.add_argument("--catalog", default="data_catalog.yaml")
    ap.add_argument("--sessions", type=int, default=0, help="first N SynthHDD clips (0 = all)")
    ap.add_argument("--frames-sim", type=int, default=300)
    ap.add_argument("--frames-tv", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.mode == "identity":
        return identity(args)
    if args.mode == "causation":
        return causation(args)
    import torch

    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} cpus")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        truth = synth_truth(tmp)
        kind = "synth" if truth is not None else "procedural"
        truth = truth or MovingTruth()
        frames = np.arange(args.frames_sim) * 10  # source frames at 3 fps of a 30 fps video
        images = render(truth, frames, rng)
        sim = det.SimDetector(truth, "bench_000000", truth_size(truth), (W, H), det.SimDetectorParams())
        bench(f"sim ({kind} truth) + hist + Deep SORT", sim, images, frames)

        images = images[: args.frames_tv]
        path = os.path.join(tmp, "maskrcnn_r50.pt")
        t0 = time.perf_counter()
        torch.save(det.build_maskrcnn(det.TorchvisionDetectorParams()).state_dict(), path)
        print(f"  random maskrcnn_resnet50_fpn saved in {time.perf_counter() - t0:.1f} s "
              f"({os.path.getsize(path) / 2**20:.0f} MiB)")
        for min_size in (800, 360):
            p = det.TorchvisionDetectorParams(weights=path, min_size=min_size, batch_size=2)
            tv = det.TorchvisionDetector(p, "cpu", score_threshold=0.05)
            bench(f"torchvision r50 min_size={min_size} + hist (cpu)", tv, images, np.arange(len(images)))


if __name__ == "__main__":
    main()
