"""The README's default-run speed benchmark runs as written (its --quick smoke form)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_default_run_speed_quick(tmp_path):
    out = tmp_path / "speed.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "default_run_speed.py"),
                          "--quick", "--out", str(out)], capture_output=True, text=True,
                         timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    record = json.loads(out.read_text())
    head = record["headline"]
    assert head["s_per_update"] > 0 and 0 < head["share_of_peak"] < 1
    row = record["detail"]["rows"][0]
    # the shipped default's batch, measured with the thread governor on
    assert row["batch"] == [16, 16] and row["policy"] == "adaptive"
    assert row["gflop_per_update"] > 0 and row["gemm_peak_gflops"] > 0
