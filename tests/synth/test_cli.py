"""`pipeline synth` command (click): reuses a matching release and prints the stats table."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pandas as pd

from click.testing import CliRunner

from schemas import hdd_layout as HL
from schemas import synth as SY
from stages.synth.cli import COMMANDS, counterfactual_command, synth_command
from stages.synth.stats import table1


def test_synth_cli_reuses_release_and_prints_stats(tiny_release, tiny_params):
    assert COMMANDS == [synth_command, counterfactual_command]
    w, h = tiny_params.size
    args = ["--out", tiny_release, "--sessions", str(tiny_params.sessions), "--seed", str(tiny_params.seed),
            "--size", f"{w}x{h}", "--fps", str(tiny_params.fps), "--duration", str(tiny_params.duration),
            "--test-fraction", str(tiny_params.test_fraction), "--val-fraction", str(tiny_params.val_fraction),
            "--workers", "1", "--stats"]
    res = CliRunner().invoke(synth_command, args)
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.splitlines()[0])
    assert summary["reused"] is True and summary["sessions"] == tiny_params.sessions
    assert summary["val"] == 1
    tabs = table1(tiny_release)
    t2 = tabs["test2"]
    assert f"total test2: {int(t2.sum())}" in res.output
    sets = ", ".join(f"{name} {int(s.sum())}" for name, s in tabs["test2_sets"].items())
    assert f"test2 sets: {sets}" in res.output
    assert "intention x response" in res.output


def test_synth_cli_rejects_a_bad_val_fraction(tmp_path):
    res = CliRunner().invoke(synth_command, ["--out", str(tmp_path / "x"), "--test-fraction", "0.6",
                                             "--val-fraction", "0.4"])
    assert res.exit_code != 0 and "val_fraction" in res.output and not (tmp_path / "x").exists()


def test_synth_cli_rejects_bad_size(tmp_path):
    res = CliRunner().invoke(synth_command, ["--out", str(tmp_path / "x"), "--size", "640by360"])
    assert res.exit_code != 0 and "WxH" in res.output


def _decoded(path: str) -> np.ndarray:
    cap = cv2.VideoCapture(path)
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            return np.stack(out)
        out.append(img)


def test_counterfactual_cli_renders_the_window_without_the_object(tiny_release, tmp_path):
    from stages.synth.truth import SessionTruth

    sid = sorted(os.listdir(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR)))[0]
    cf = pd.read_parquet(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR, sid, SY.COUNTERFACTUAL_TABLE))
    risk = cf[cf[SY.COL_IS_RISK]].iloc[-1]
    end, k = int(risk.frame), int(risk.instance_id)
    out = tmp_path / "cf"
    res = CliRunner().invoke(counterfactual_command, ["--release", tiny_release, "--session", sid, "--frame", str(end),
                                                      "--object", str(k), "--seconds", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    record = json.loads((out / "counterfactual.json").read_text())
    assert record["frames"] == [end - 20, end] and record["class"] == risk["class"]
    # the labelled cause: without it the re-simulated ego goes (the counterfactual table agrees)
    assert record["videos"]["resimulated"]["response"] == HL.RESPONSE_GO and not risk.ego_stops_without
    videos = {name: _decoded(str(out / f"{name}.mp4")) for name in ("factual", "removed", "resimulated")}
    assert all(len(v) == 21 for v in videos.values())
    truth = SessionTruth.load(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR, sid))
    box = truth.boxes(end).set_index(SY.COL_INSTANCE_ID).loc[k]
    inside = np.zeros(videos["factual"].shape[1:3], bool)
    inside[int(box.y1):int(np.ceil(box.y2)) + 1, int(box.x1):int(np.ceil(box.x2)) + 1] = True
    diff = np.abs(videos["factual"][-1].astype(int) - videos["removed"][-1].astype(int)).mean(-1)
    # removed differs from the film where k was and (beyond H.264's loss) nowhere else
    assert diff[inside].mean() > 10 and diff[~inside].mean() < 2, (diff[inside].mean(), diff[~inside].mean())
    # the re-simulated ego drove on: its camera moved, so the whole picture differs
    moved = np.abs(videos["factual"][-1].astype(int) - videos["resimulated"][-1].astype(int)).mean()
    assert moved > diff.mean()


def test_counterfactual_cli_names_what_is_wrong(tiny_release, tmp_path):
    sid = sorted(os.listdir(os.path.join(tiny_release, HL.GROUND_TRUTH_DIR)))[0]
    base = ["--release", tiny_release, "--out", str(tmp_path / "cf")]
    res = CliRunner().invoke(counterfactual_command, [*base, "--session", "209901010000", "--frame", "5",
                                                      "--object", "1"])
    assert res.exit_code != 0 and "209901010000" in res.output
    res = CliRunner().invoke(counterfactual_command, [*base, "--session", sid, "--frame", "5", "--object", "999999"])
    assert res.exit_code != 0 and "object 999999" in res.output and not (tmp_path / "cf").exists()
