"""benchmarks/world_model_curve.py: the world model's decoder error on the prefill alone."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = str(ROOT / "benchmarks" / "world_model_curve.py")


def test_quick_curve_reports_the_head_start_and_the_constant_guess(tmp_path):
    out = tmp_path / "world_model_curve.json"
    run = subprocess.run([sys.executable, SCRIPT, "--quick", "--envs", "Racetrack-v0",
                          "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    record = json.loads(out.read_text())
    head, (detail,) = record["headline"], record["detail"]["runs"]
    # the quick run's head start: prefill 200 x ratio 8 / (16 x 16) = 6 updates
    assert head["head_start"] == detail["head_start"] == 6
    row = head["Racetrack-v0/s0"]
    assert row["spread"] == detail["spread"]["agent_xy_mae"] > 0
    assert row["mae_at_head_start"] == detail["curve"][1]["agent_xy_mae"]  # scored at 10
    assert [p["updates"] for p in detail["curve"]] == [0, 10, 20]
    assert detail["prefill_steps"] == 200 and head["prefill_hold"] == 1.0
    assert out.with_suffix(".png").stat().st_size > 0


def test_bad_arguments_are_refused_before_any_run(tmp_path):
    out = tmp_path / "world_model_curve.json"
    for argv, message in ((["--envs", "Maze-v9"], "--envs Maze-v9: unknown Maze-v9"),
                          (["--prefill-hold", "0"], "--prefill-hold 0: give a mean hold >= 1")):
        run = subprocess.run([sys.executable, SCRIPT, "--quick", *argv, "--out", str(out)],
                             capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert run.returncode == 2 and message in run.stderr
        assert "Traceback" not in run.stderr and not out.exists()
