"""`graphs` on hand-built upstream artifacts (frames, tracks, unproject) through the real store:
top-K selection, boxes at model size, spatial indicators against brute-force distances."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from pipeline.stage import Clip, StageContext
from pipeline.store import Store
from schemas import depth as DP
from schemas import frames as FR
from schemas import graphs as GR
from schemas import tracks as TK
from schemas import unproject as UP
from schemas.labelspace import STUFF_CLASSES, THING_CLASSES
from stages import graphs as graphs_stage

PW, PH = 320, 180
N_FRAMES = 3
S = len(STUFF_CLASSES)


def commit(store, stage, fill, clip_id="c"):
    writer = store.writer(stage, clip_id, f"fp-{stage}", "1")
    fill(writer)
    files, arrays = writer.describe()
    writer.commit({"files": files, "arrays": arrays, "attrs": True})
    return store.reader(stage, clip_id, f"fp-{stage}")


def run_graphs(store, inputs, clip_id, **params):
    writer = store.writer("graphs", clip_id, "fp-graphs", "1")
    clip = Clip(clip_id=clip_id, session="s", source="test", split="train", identity="x", meta={})
    ctx = StageContext(stage="graphs", fingerprint="fp", params=graphs_stage.GraphsParams(**params), backend=None,
                       device="cpu", inputs=inputs, out=writer, scratch="/tmp", clip=clip, show_progress=False)
    summary = graphs_stage.STAGE.run(ctx)
    files, arrays = writer.describe()
    writer.commit({"files": files, "arrays": arrays, "attrs": True})
    return store.reader("graphs", clip_id, "fp-graphs"), summary


def build(tmp_path, kind=DP.KIND_METRIC, object_of=None):
    """25 detections in frame 0 (> K), none in frame 1, two in frame 2 (one without valid depth).

    object_of: {track id: object id} for the tracks table's object_id column (default: its own)."""
    object_of = object_of or {}
    rng = np.random.default_rng(0)
    rows = []
    for i in range(25):
        score = 0.5 if i in (3, 4) else float(rng.uniform(0.3, 0.99))  # a score tie between tracks 3 and 4
        rows.append(dict(frame=0, track_id=i, cls=THING_CLASSES[i % 7], score=score,
                         box=(10.0 * i, 20.0, 10.0 * i + 30.0, 80.0), pos=(2.0 * i - 20.0, 0.5, 8.0 + i), valid=True))
    rows.append(dict(frame=2, track_id=3, cls="car", score=0.9, box=(0, 100, 64, 180), pos=(1.0, 0.8, 6.0), valid=True))
    rows.append(dict(frame=2, track_id=30, cls="person", score=0.8, box=(300, 90, 330, 170), pos=(np.nan,) * 3,
                     valid=False))
    store = Store(str(tmp_path / "store"))
    ego = np.array([[0.0, 1.5, 3.2]] * N_FRAMES, np.float32)

    def fill_frames(w):
        idx = pa.table({FR.COL_SAMPLED_IDX: pa.array(np.arange(N_FRAMES, dtype=np.int32)),
                        FR.COL_SESSION_IDX: pa.array(np.arange(N_FRAMES, dtype=np.int32)),
                        FR.COL_SOURCE_FRAME: pa.array(np.arange(N_FRAMES, dtype=np.int64) * 10),
                        FR.COL_TIMESTAMP_MS: pa.array(np.arange(N_FRAMES, dtype=np.int64) * 333)})
        w.write_table(FR.INDEX_TABLE, idx)
        w.write_array(FR.RGB_MODEL, np.zeros((N_FRAMES, 224, 224, 3), np.uint8), chunks=(20, 224, 224, 3))
        w.set_attrs(**{FR.ATTR_PERCEPTION_SIZE: [PW, PH], FR.ATTR_MODEL_SIZE: [224, 224],
                       FR.ATTR_SOURCE_SIZE: [640, 360]})

    def fill_tracks(w):
        tab = {c: [] for c in TK.TRACKS_SCHEMA.names}
        for r in rows:
            vals = [r["frame"], r["track_id"], r["cls"], THING_CLASSES.index(r["cls"]), r["score"], *r["box"], -1,
                    True, 0, 0, object_of.get(r["track_id"], r["track_id"])]
            for c, v in zip(TK.TRACKS_SCHEMA.names, vals):
                tab[c].append(v)
        w.write_table(TK.TRACKS_TABLE, pa.table(tab, schema=TK.TRACKS_SCHEMA), schema=TK.TRACKS_SCHEMA)

    stuff_present = np.zeros((N_FRAMES, S), np.uint8)
    stuff_dist = np.full((N_FRAMES, S), np.inf, np.float32)
    stuff_present[:, 3] = 1
    stuff_dist[:, 3] = [0.1, 2.5, 1.9]  # road: near, beyond 2 m, just within
    stuff_present[0, 1] = 1
    stuff_dist[0, 1] = 0.55

    def fill_unproject(w):
        tab = pa.table({UP.COL_FRAME: pa.array([r["frame"] for r in rows], pa.int32()),
                        UP.COL_TRACK_ID: pa.array([r["track_id"] for r in rows], pa.int64()),
                        UP.COL_CLASS_ID: pa.array([THING_CLASSES.index(r["cls"]) for r in rows], pa.int8()),
                        UP.COL_SCORE: pa.array([r["score"] for r in rows], pa.float32()),
                        UP.COL_U: pa.array([0.0] * len(rows), pa.float32()),
                        UP.COL_V: pa.array([0.0] * len(rows), pa.float32()),
                        UP.COL_DEPTH: pa.array([r["pos"][2] for r in rows], pa.float32()),
                        UP.COL_X: pa.array([r["pos"][0] for r in rows], pa.float32()),
                        UP.COL_Y: pa.array([r["pos"][1] for r in rows], pa.float32()),
                        UP.COL_Z: pa.array([r["pos"][2] for r in rows], pa.float32()),
                        UP.COL_VALID: pa.array([r["valid"] for r in rows])}, schema=UP.THINGS_SCHEMA)
        w.write_table(UP.THINGS_TABLE, tab, schema=UP.THINGS_SCHEMA)
        w.write_array(UP.EGO_POS, ego)
        masks = np.zeros((N_FRAMES, S, 28, 28), np.uint8)
        masks[:, 3, 20:] = 1
        w.write_array(UP.STUFF_MASK, masks)
        w.write_array(UP.STUFF_PRESENT, stuff_present)
        w.write_array(UP.STUFF_DIST, stuff_dist)
        w.set_attrs(**{UP.ATTR_DEPTH_KIND: kind})

    inputs = {"frames": commit(store, "frames", fill_frames), "tracks": commit(store, "tracks", fill_tracks),
              "unproject": commit(store, "unproject", fill_unproject)}
    return store, inputs, rows, ego, stuff_present, stuff_dist


def test_top_k_nodes_boxes_and_ego(tmp_path):
    store, inputs, rows, ego, *_ = build(tmp_path)
    g, summary = run_graphs(store, inputs, "clip_a")
    tid = np.asarray(g.array(GR.NODE_TRACK_ID)[:])
    valid = np.asarray(g.array(GR.NODE_VALID)[:]).astype(bool)
    box = np.asarray(g.array(GR.NODE_BOX)[:])
    assert tid.shape == (N_FRAMES, 21) and box.shape == (N_FRAMES, 21, 4)
    # ego in slot 0 of every frame with a full-frame box at model size
    assert (tid[:, 0] == GR.EGO_TRACK_ID).all() and valid[:, 0].all()
    np.testing.assert_array_equal(box[:, 0], [[0, 0, 224, 224]] * N_FRAMES)
    np.testing.assert_allclose(np.asarray(g.array(GR.NODE_POS)[:, 0]), ego)
    # frame 0: the 20 best of 25 by score, best first; the 3/4 tie broken by track id
    f0 = sorted((r for r in rows if r["frame"] == 0), key=lambda r: (-np.float32(r["score"]), r["track_id"]))
    assert tid[0, 1:].tolist() == [r["track_id"] for r in f0[:20]]
    first = f0[0]
    np.testing.assert_allclose(box[0, 1], np.array(first["box"]) * np.array([224 / PW, 224 / PH] * 2), rtol=1e-6)
    scores = np.asarray(g.array(GR.NODE_SCORE)[0, 1:])
    assert (np.diff(scores) <= 0).all()
    cls = np.asarray(g.array(GR.NODE_CLASS)[:])
    assert cls[0, 1] == THING_CLASSES.index(first["cls"]) and cls[0, 0] == -1
    # frame 1: no detections -> only the ego; frame 2: two nodes, then empty slots
    assert valid[1].sum() == 1 and (tid[1, 1:] == GR.EMPTY_TRACK_ID).all()
    assert tid[2, 1:3].tolist() == [3, 30] and valid[2].sum() == 3 and (cls[2, 3:] == -1).all()
    assert summary["frames_over_top_k"] == 1 and summary["mean_thing_nodes"] == pytest.approx(22 / 3, abs=1e-3)
    attrs = g.attrs()
    assert attrs[GR.ATTR_TOP_K] == 20 and attrs[GR.ATTR_STUFF_CLASSES] == list(STUFF_CLASSES)


def brute_adjacency(pos, valid, mu):
    n = len(pos)
    adj = np.zeros((n, n), np.uint8)
    for i in range(n):
        for j in range(n):
            if valid[i] and valid[j]:
                d = float(np.sqrt(((pos[i].astype(np.float64) - pos[j]) ** 2).sum()))
                adj[i, j] = 1 if (i == j or d <= mu) else 0
    return adj


@pytest.mark.parametrize("kind,mu_t,mu_s", [(DP.KIND_METRIC, 10.0, 2.0), (DP.KIND_RELATIVE, 3.0, 0.6)])
def test_spatial_indicators_match_brute_force_distances(tmp_path, kind, mu_t, mu_s):
    store, inputs, rows, ego, present, dist = build(tmp_path, kind)
    g, summary = run_graphs(store, inputs, f"clip_{kind}")
    assert (g.attrs()[GR.ATTR_MU_THING], g.attrs()[GR.ATTR_MU_STUFF]) == (mu_t, mu_s)
    pos = np.asarray(g.array(GR.NODE_POS)[:])
    valid = np.asarray(g.array(GR.NODE_VALID)[:]).astype(bool)
    adj = np.asarray(g.array(GR.THING_ADJ)[:])
    linked = pairs = 0
    for f in range(N_FRAMES):
        want = brute_adjacency(pos[f], valid[f], mu_t)
        np.testing.assert_array_equal(adj[f], want, err_msg=f"frame {f}")
        iu = np.triu_indices(21, 1)
        both = valid[f][iu[0]] & valid[f][iu[1]]
        pairs += both.sum()
        linked += want[iu][both].sum()
    # every valid node has its self-loop; the node without valid depth has nothing else
    assert (np.diagonal(adj, axis1=1, axis2=2) == valid).all()
    assert adj[2, 2].sum() == 1 and adj[2, :, 2].sum() == 1
    assert summary["connected_pair_fraction"] == pytest.approx(linked / pairs, abs=1e-4)
    assert 0 < linked < pairs
    stuff_adj = np.asarray(g.array(GR.STUFF_ADJ)[:])
    np.testing.assert_array_equal(stuff_adj, (present.astype(bool) & (dist <= mu_s)).astype(np.uint8))
    np.testing.assert_array_equal(np.asarray(g.array(GR.STUFF_MASK)[:, 3, 20:]), 1)


def test_explicit_thresholds_and_zero_top_k(tmp_path):
    store, inputs, *_ = build(tmp_path)
    g, summary = run_graphs(store, inputs, "clip_mu", mu_thing=0.0, mu_stuff=100.0)
    adj = np.asarray(g.array(GR.THING_ADJ)[:])
    valid = np.asarray(g.array(GR.NODE_VALID)[:]).astype(bool)
    np.testing.assert_array_equal(adj, np.eye(21, dtype=np.uint8)[None] * valid[:, :, None])  # self-loops only
    assert summary["connected_pair_fraction"] == 0.0
    assert np.asarray(g.array(GR.STUFF_ADJ)[:]).sum() == 4  # every present stuff class
    g0, _ = run_graphs(store, inputs, "clip_k0", top_k=0)
    assert g0.array(GR.THING_ADJ).shape == (N_FRAMES, 1, 1)
    assert (np.asarray(g0.array(GR.THING_ADJ)[:]) == 1).all()


# ---------------------------------------------------------------------------------------
# End to end on SynthHDD: frames -> tracks -> segmentation, depth -> unproject -> graphs
# through Project.from_dict(...).run(scheduler="sync"), checked against ground truth.
# ---------------------------------------------------------------------------------------
SYNTH = {"kind": "synth", "sessions": 2, "seed": 0, "size": [320, 180], "fps": 10, "duration": 8}


def synth_catalog(root, depth=None, unproject=None):
    return {
        "store": str(root / "cache"),
        "workdir": str(root / "work"),
        "sources": {"demo": dict(SYNTH)},
        "stages": {
            "frames": {"params": {"fps": 3, "perception_size": [320, 180]}},
            "tracks": {"backend": "sim"},
            "segmentation": {"backend": "sim"},
            "depth": depth if depth is not None else {"backend": "sim"},
            "unproject": unproject if unproject is not None else {"params": {"position": "center"}},
            "graphs": {},
        },
    }


@pytest.fixture(scope="module")
def synth_run(tmp_path_factory):
    from pipeline.api import Project

    root = tmp_path_factory.mktemp("synth_e2e")
    project = Project.from_dict(synth_catalog(root), base_dir=str(root))
    report = project.run(until="graphs", scheduler="sync")
    assert report.ok, report.failures
    return project


def _truth(clip):
    from stages.synth.truth import SessionTruth

    return SessionTruth.load(clip.meta.ground_truth_dir)


def _matched_positions(project, clip):
    """Rows (frame, track_id, estimated xyz, ground-truth xyz) for true-positive tracks."""
    import pandas as pd

    truth = _truth(clip)
    index = project.reader("frames", clip.clip_id).table(FR.INDEX_TABLE).to_pandas()
    tracks = project.reader("tracks", clip.clip_id).table(TK.TRACKS_TABLE).to_pandas()
    things = project.reader("unproject", clip.clip_id).table(UP.THINGS_TABLE).to_pandas()
    df = things.merge(tracks[[TK.COL_FRAME, TK.COL_TRACK_ID, TK.COL_INSTANCE_ID]],
                      left_on=[UP.COL_FRAME, UP.COL_TRACK_ID], right_on=[TK.COL_FRAME, TK.COL_TRACK_ID])
    df = df[df[TK.COL_INSTANCE_ID] >= 0]
    rows = []
    for frame, group in df.groupby(UP.COL_FRAME):
        src = int(index.loc[index[FR.COL_SAMPLED_IDX] == frame, FR.COL_SOURCE_FRAME].iloc[0])
        gt = truth.boxes(src).set_index("instance_id")
        for _, r in group.iterrows():
            if r[TK.COL_INSTANCE_ID] in gt.index:
                g = gt.loc[r[TK.COL_INSTANCE_ID]]
                rows.append((frame, r[UP.COL_TRACK_ID], r[UP.COL_X], r[UP.COL_Y], r[UP.COL_Z], g["x"], g["y"], g["z"]))
    return pd.DataFrame(rows, columns=["frame", "track_id", "x", "y", "z", "gx", "gy", "gz"])


@pytest.mark.slow
def test_synth_pipeline_runs_and_summaries_are_in_the_manifest(synth_run):
    project = synth_run
    clips = project.clips()
    assert len(clips) >= 2
    for clip in clips:
        g = project.reader("graphs", clip.clip_id)
        n = project.reader("frames", clip.clip_id).table(FR.INDEX_TABLE).num_rows
        assert g.array(GR.THING_ADJ).shape == (n, 21, 21)
        assert g.attrs()[GR.ATTR_DEPTH_KIND] == DP.KIND_METRIC
        summary = g.manifest.get("summary") or {}
        assert 0.0 <= summary.get("connected_pair_fraction", -1) <= 1.0


@pytest.mark.slow
def test_synth_3d_positions_close_to_ground_truth_agents(synth_run):
    """Box centre + ground-truth depth vs the agents' 3D box centres.

    The unprojected point is on the object's visible surface while the
    ground truth is its 3D centre, so the error is about half the object's
    depth extent (a car seen from behind: ~2.2 m at 10-40 m) plus the sim
    detector's box jitter: median relative error <= 15 %, 90th percentile <= 30 %.
    """
    import pandas as pd

    df = pd.concat([_matched_positions(synth_run, c) for c in synth_run.clips()])
    assert len(df) >= 10
    err = np.linalg.norm(df[["x", "y", "z"]].to_numpy() - df[["gx", "gy", "gz"]].to_numpy(), axis=1)
    rel = err / np.linalg.norm(df[["gx", "gy", "gz"]].to_numpy(), axis=1)
    assert np.median(rel) <= 0.15, np.median(rel)
    assert np.quantile(rel, 0.9) <= 0.30, np.quantile(rel, 0.9)


@pytest.mark.slow
def test_synth_graph_indicators_agree_with_ground_truth_distances(synth_run):
    """Spatial indicators from the graphs' node positions vs the same indicator on ground truth.

    Nodes: the ego plus every true-positive Thing node.  Ground truth: the agents'
    3D centres and, for the ego, the exact flat-ground point under the
    middle-bottom pixel.  Thresholds from 5 to 40 m so that both connected and
    unconnected pairs occur (the tiny clips hold few objects).
    """
    from stages.graphs import adjacency
    from stages.perception.camera import camera_from_dict

    agree = total = positives = 0
    for clip in synth_run.clips():
        g = synth_run.reader("graphs", clip.clip_id)
        tid = np.asarray(g.array(GR.NODE_TRACK_ID)[:])
        pos = np.asarray(g.array(GR.NODE_POS)[:])
        adj = np.asarray(g.array(GR.THING_ADJ)[:])
        mu_default = g.attrs()[GR.ATTR_MU_THING]
        cam = camera_from_dict(synth_run.reader("depth", clip.clip_id).attrs()[DP.ATTR_CAMERA])
        w, h = cam.size
        ego_gt = cam.unproject(np.array(float(w // 2)), np.array(float(h - 1)), cam.ground_depth(np.array(h - 1.0)))
        df = _matched_positions(synth_run, clip)
        for frame, group in df.groupby("frame"):
            slots = [0] + [int(np.flatnonzero(tid[frame] == t)[0]) for t in group.track_id if (tid[frame] == t).any()]
            gt = np.vstack([ego_gt] + [np.array([r.gx, r.gy, r.gz]) for r in group.itertuples()
                                       if (tid[frame] == r.track_id).any()])
            est = pos[frame, slots]
            valid = np.ones((1, len(slots)), bool)
            # the stored indicator is the one the positions give at the default threshold
            np.testing.assert_array_equal(adj[frame][np.ix_(slots, slots)], adjacency(est[None], valid, mu_default)[0])
            iu = np.triu_indices(len(slots), 1)
            for mu in (5.0, 10.0, 20.0, 40.0):
                a = adjacency(est[None], valid, mu)[0][iu]
                b = adjacency(gt[None], valid, mu)[0][iu]
                agree += int((a == b).sum())
                total += a.size
                positives += int(b.sum())
    assert total >= 40 and 0 < positives < total, (total, positives)
    assert agree / total >= 0.85, (agree, total)


@pytest.mark.slow
def test_synth_ground_plane_and_relative_depth_variants(synth_run, tmp_path_factory):
    """Same store, other depth backends: only depth and its downstream stages rerun."""
    import pandas as pd

    from pipeline.api import Project

    root = Path(synth_run.catalog.base_dir)
    gp = Project.from_dict(synth_catalog(root, depth={"backend": "ground-plane"}, unproject={}), base_dir=str(root))
    report = gp.run(until="graphs", scheduler="sync")
    assert report.ok, report.failures
    assert {r["stage"] for r in report.executed} == {"depth", "unproject", "graphs"}
    clip = gp.clips()[0]
    assert gp.reader("unproject", clip.clip_id).attrs()[UP.ATTR_POSITION] == "bottom"
    # flat-ground depth at the box bottom: the nearest bottom edge of the object, so a bit
    # nearer than its centre; a pitch/roll vibration of the synthetic camera adds error
    df = pd.concat([_matched_positions(gp, c) for c in gp.clips()])
    rel = (np.linalg.norm(df[["x", "y", "z"]].to_numpy() - df[["gx", "gy", "gz"]].to_numpy(), axis=1)
           / np.linalg.norm(df[["gx", "gy", "gz"]].to_numpy(), axis=1))
    assert np.median(rel) <= 0.2, np.median(rel)

    rel_project = Project.from_dict(synth_catalog(root, depth={"backend": "sim", "params": {"relative": True}}),
                                    base_dir=str(root))
    assert rel_project.run(until="graphs", scheduler="sync").ok
    g = rel_project.reader("graphs", clip.clip_id)
    assert g.attrs()[GR.ATTR_DEPTH_KIND] == DP.KIND_RELATIVE
    assert (g.attrs()[GR.ATTR_MU_THING], g.attrs()[GR.ATTR_MU_STUFF]) == (3.0, 0.6)
    assert rel_project.reader("depth", clip.clip_id).attrs()[DP.ATTR_QUANTITY] == DP.QUANTITY_INVERSE_DEPTH


@pytest.mark.slow
def test_synth_sim_segmentation_and_depth_follow_ground_truth(synth_run):
    """Sim segmentation = ground truth up to its noise model; sim depth = ground truth (float16)."""
    from schemas import segmentation as SG

    clip = synth_run.clips()[0]
    truth = _truth(clip)
    index = synth_run.reader("frames", clip.clip_id).table(FR.INDEX_TABLE).to_pandas()
    labels = synth_run.reader("segmentation", clip.clip_id).array(SG.LABEL_MAP)
    depth = synth_run.reader("depth", clip.clip_id).array(DP.DEPTH)
    accuracy = []
    for f in range(0, len(index), 5):
        gt = truth.render(int(index[FR.COL_SOURCE_FRAME].iloc[f]), size=(320, 180))
        accuracy.append(float((np.asarray(labels[f]) == gt["semantic"]).mean()))
        np.testing.assert_allclose(np.asarray(depth[f], np.float32), np.minimum(gt["depth"], 1000.0), rtol=1e-3)
    # 1 px boundary wobble and 2 % region flips: most pixels keep their label, but not all
    assert 0.9 <= np.mean(accuracy) < 1.0, accuracy


@pytest.mark.slow
def test_synth_hf_backends_with_tiny_models_through_the_stages(synth_run, tmp_path, monkeypatch):
    """`hf` segmentation and depth from local tiny random models, run as catalog backends."""
    import torch
    from transformers import (DPTConfig, DPTForDepthEstimation, DPTImageProcessor, SegformerConfig,
                              SegformerForSemanticSegmentation, SegformerImageProcessor)

    from pipeline.api import Project
    from schemas import segmentation as SG
    from schemas.labelspace import LABEL_INDEX

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    torch.manual_seed(0)
    torch.set_num_threads(1)
    names = ["road", "sky", "Lane Marking - General", "car", "Flying Saucer"]
    seg_dir, depth_dir = tmp_path / "seg", tmp_path / "dpt"
    SegformerForSemanticSegmentation(SegformerConfig(
        num_encoder_blocks=2, depths=[1, 1], sr_ratios=[2, 1], hidden_sizes=[8, 16], patch_sizes=[7, 3],
        strides=[4, 2], num_attention_heads=[1, 1], mlp_ratios=[2, 2], decoder_hidden_size=16,
        num_labels=len(names), id2label=dict(enumerate(names)),
        label2id={n: i for i, n in enumerate(names)})).save_pretrained(seg_dir)
    SegformerImageProcessor(size={"height": 64, "width": 64}).save_pretrained(seg_dir)
    DPTForDepthEstimation(DPTConfig(
        hidden_size=16, num_hidden_layers=4, num_attention_heads=2, intermediate_size=32, image_size=32,
        patch_size=8, backbone_out_indices=[0, 1, 2, 3], neck_hidden_sizes=[8, 8, 8, 8], fusion_hidden_size=8,
        reassemble_factors=[4, 2, 1, 0.5])).save_pretrained(depth_dir)
    DPTImageProcessor(size={"height": 32, "width": 32}).save_pretrained(depth_dir)

    root = Path(synth_run.catalog.base_dir)
    raw = synth_catalog(root, depth={"backend": "hf", "params": {"model_dir": str(depth_dir), "calibrate": False,
                                                                   "output_size": [160, 90]}})
    raw["stages"]["segmentation"] = {"backend": "hf", "params": {"model_dir": str(seg_dir)}}
    project = Project.from_dict(raw, base_dir=str(root))
    report = project.run(until="graphs", scheduler="sync")
    assert report.ok, report.failures
    clip = project.clips()[0]
    n = project.reader("frames", clip.clip_id).table(FR.INDEX_TABLE).num_rows
    seg = project.reader("segmentation", clip.clip_id)
    assert seg.array(SG.LABEL_MAP).shape == (n, 180, 320)
    assert seg.attrs()[SG.ATTR_UNKNOWN_CLASSES] == ["Flying Saucer"]
    got = set(np.unique(np.asarray(seg.array(SG.LABEL_MAP)[:])).tolist())
    assert got <= {LABEL_INDEX[x] for x in ("road", "sky", "lane marking", "car", "background")}
    depth = project.reader("depth", clip.clip_id)
    assert depth.array(DP.DEPTH).shape == (n, 90, 160)
    assert depth.attrs()[DP.ATTR_KIND] == DP.KIND_RELATIVE
    # unproject read the 320x180 labels at the 160x90 depth size
    assert project.reader("unproject", clip.clip_id).attrs()[UP.ATTR_MAP_SIZE] == [160, 90]


def test_object_arrays_hold_every_tracked_box_also_beyond_top_k(tmp_path):
    store, inputs, rows, *_ = build(tmp_path)
    g, _ = run_graphs(store, inputs, "clip_obj")
    oid = np.asarray(g.array(GR.OBJECT_ID)[:])
    otid = np.asarray(g.array(GR.OBJECT_TRACK_ID)[:])
    obox = np.asarray(g.array(GR.OBJECT_BOX)[:])
    assert oid.shape == (N_FRAMES, 25) and obox.shape == (N_FRAMES, 25, 4)   # M = 25 boxes in frame 0
    # frame 0: all 25 tracks (5 of them are not among the 20 nodes), best score first
    f0 = sorted((r for r in rows if r["frame"] == 0), key=lambda r: (-np.float32(r["score"]), r["track_id"]))
    assert otid[0].tolist() == [r["track_id"] for r in f0]
    outside = [r for r in f0[20:]]
    node_ids = set(np.asarray(g.array(GR.NODE_TRACK_ID)[0]).tolist())
    assert len(outside) == 5 and not node_ids & {r["track_id"] for r in outside}
    for slot, r in enumerate(f0):
        np.testing.assert_allclose(obox[0, slot], np.array(r["box"]) * np.array([224 / PW, 224 / PH] * 2), rtol=1e-6)
    # frame 1: nothing; frame 2: tracks 3 and 30 then padding
    assert (otid[1] == GR.EMPTY_TRACK_ID).all()
    assert otid[2, :2].tolist() == [3, 30] and (otid[2, 2:] == GR.EMPTY_TRACK_ID).all()
    # no stitching in these tracks: one tracklet = one object
    np.testing.assert_array_equal(oid, otid)
    np.testing.assert_array_equal(np.asarray(g.array(GR.NODE_OBJECT_ID)[:]), np.asarray(g.array(GR.NODE_TRACK_ID)[:]))


def test_object_ids_come_from_the_stitched_tracks(tmp_path):
    """Tracks 30 and 7 are fragments of object 100: both map to it in the object and node arrays."""
    store, inputs, rows, *_ = build(tmp_path, object_of={30: 100, 7: 100})
    g, _ = run_graphs(store, inputs, "clip_stitched")
    oid = np.asarray(g.array(GR.OBJECT_ID)[:])
    otid = np.asarray(g.array(GR.OBJECT_TRACK_ID)[:])
    expected = np.where(np.isin(otid, [30, 7]), 100, otid)
    np.testing.assert_array_equal(oid, expected)
    node_tid = np.asarray(g.array(GR.NODE_TRACK_ID)[:])
    node_oid = np.asarray(g.array(GR.NODE_OBJECT_ID)[:])
    np.testing.assert_array_equal(node_oid, np.where(np.isin(node_tid, [30, 7]), 100, node_tid))
    assert node_oid[0, 0] == GR.EGO_TRACK_ID and (oid[1] == GR.EMPTY_TRACK_ID).all()


def test_the_in_memory_core_builds_graphs_from_arrays():
    """build_graphs without a store: two frames, three tracks (two fragments of one object)."""
    things = pd.DataFrame({
        UP.COL_FRAME: [0, 0, 0, 1], UP.COL_TRACK_ID: [5, 7, 9, 7], UP.COL_CLASS_ID: [0, 1, 0, 1],
        UP.COL_SCORE: np.array([0.6, 0.9, 0.3, 0.8], np.float32),
        UP.COL_X: [0.0, 4.0, 0.0, 4.0], UP.COL_Y: [0.0, 0.0, 0.0, 0.0], UP.COL_Z: [5.0, 5.0, 30.0, 5.0],
        UP.COL_VALID: [True, True, True, True],
        # perception px (320 x 180) -> model px (160 x 90): halved
        TK.COL_X1: [0.0, 100.0, 300.0, 100.0], TK.COL_Y1: [0.0, 20.0, 0.0, 20.0],
        TK.COL_X2: [40.0, 140.0, 400.0, 140.0], TK.COL_Y2: [60.0, 80.0, 30.0, 80.0],
    })
    ego = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], np.float32)
    present = np.array([[1] + [0] * (S - 1), [0] * S], np.uint8)
    dist = np.full((2, S), 1.5, np.float32)
    g = graphs_stage.build_graphs(things, {5: 0, 7: 1, 9: 0}, ego, present, dist, n=2, model_size=[160, 90],
                                  perception=[320, 180], top_k=2, mu_t=6.0, mu_s=2.0)
    a = g.arrays
    # slot 0 the ego, then by descending score; track 9 (lowest score) is beyond top_k = 2
    assert a[GR.NODE_TRACK_ID].tolist() == [[GR.EGO_TRACK_ID, 7, 5], [GR.EGO_TRACK_ID, 7, GR.EMPTY_TRACK_ID]]
    assert a[GR.NODE_VALID].tolist() == [[1, 1, 1], [1, 1, 0]]
    assert a[GR.NODE_OBJECT_ID].tolist() == [[GR.EGO_TRACK_ID, 1, 0], [GR.EGO_TRACK_ID, 1, GR.EMPTY_TRACK_ID]]
    assert a[GR.NODE_BOX][0].tolist() == [[0, 0, 160, 90], [50, 10, 70, 40], [0, 0, 20, 30]]
    # the object arrays keep every box, also beyond top_k; track 9's box is clipped to the model frame
    assert a[GR.OBJECT_TRACK_ID][0].tolist() == [7, 5, 9] and a[GR.OBJECT_ID][0].tolist() == [1, 0, 0]
    assert a[GR.OBJECT_BOX][0, 2].tolist() == [150, 0, 160, 15]
    # ego at the origin: track 5 is 5 m away (connected at 6 m), track 7 sqrt(41) = 6.4 m (not); 5-7 4 m apart
    assert a[GR.THING_ADJ][0].tolist() == [[1, 0, 1], [0, 1, 1], [1, 1, 1]]
    assert a[GR.STUFF_ADJ].tolist() == [[1] + [0] * (S - 1), [0] * S]
    summary = graphs_stage.graphs_summary(g, n=2, top_k=2)
    assert summary["frames_over_top_k"] == 1 and summary["mean_thing_nodes"] == 1.5
