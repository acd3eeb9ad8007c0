"""benchmarks/training_ratio.py: the paper's ratios, a wall-time cap per run, its headline."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quick_sweep_reports_every_ratio_with_why_it_stopped(tmp_path):
    # README: python benchmarks/training_ratio.py (here its --quick form on two ratios)
    out = tmp_path / "training_ratio.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "training_ratio.py"),
                          "--quick", "--ratios", "1", "10", "--max-minutes", "5",
                          "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    head = json.loads(out.read_text())["headline"]
    assert set(head["steps_to_90"]) == set(head["wall_min_to_90"]) == {"1", "10"}
    for ratio in ("1", "10"):
        r = head["runs"][ratio]
        assert r["stopped"] == "steps" and r["env_steps"] >= 400
    # the higher ratio trains more per env step (ratio 1: under one update in 200 steps)
    assert head["runs"]["10"]["updates"] > head["runs"]["1"]["updates"]
    assert head["max_minutes"] == 5.0
    assert out.with_suffix(".png").stat().st_size > 0


def test_a_cap_that_is_not_positive_is_refused_before_any_run(tmp_path):
    out = tmp_path / "training_ratio.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "training_ratio.py"),
                          "--quick", "--max-minutes", "0", "--out", str(out)],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 2 and "--max-minutes 0: give a positive cap" in run.stderr
    assert "Traceback" not in run.stderr and not out.exists()
