"""Every benchmark refuses a count below its minimum while parsing its arguments (a zero
budget used to mean "the default" in some and to fail deep inside a run in others)."""

import importlib
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

CASES = [
    ("agent_maze", "--budget", "0", 1),
    ("agent_maze", "--threads", "0", 1),
    ("agent_speed", "--threads", "0", 1),
    ("default_run_speed", "--updates", "0", 1),
    ("finetune", "--budget", "0", 1),
    ("generalisation", "--holdout", "0", 1),
    ("generalisation", "--episodes", "-3", 1),
    ("parallel", "--budget", "0", 1),
    ("parallel", "--ray-actors", "-1", 0),
    ("rewards", "--seeds", "0", 1),
    ("sample_efficiency", "--jobs", "0", 1),
    ("sample_efficiency", "--budget", "0", 1),
    ("standard_tasks", "--prefill", "-1", 0),
    ("standard_tasks", "--budget", "ten", 1),
    ("training_ratio", "--budget", "0", 1),
    ("transfer", "--episodes", "0", 1),
    ("twin", "--episodes", "0", 1),
    ("update_phases", "--threads", "0", 1),
]


@pytest.mark.parametrize(("script", "flag", "value", "minimum"), CASES)
def test_bad_count_is_a_usage_error(script, flag, value, minimum, capsys, monkeypatch):
    module = importlib.import_module(script)
    monkeypatch.setattr(sys, "argv", [f"{script}.py", flag, value])
    with pytest.raises(SystemExit) as exit_info:
        module.main()
    assert exit_info.value.code == 2
    assert f"argument {flag}: expected a whole number >= {minimum}" in capsys.readouterr().err
