"""`pipeline synth` command (click): reuses a matching release and prints the stats table."""
from __future__ import annotations

import json

from click.testing import CliRunner

from stages.synth.cli import COMMANDS, synth_command
from stages.synth.stats import table1


def test_synth_cli_reuses_release_and_prints_stats(tiny_release, tiny_params):
    assert COMMANDS == [synth_command]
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
