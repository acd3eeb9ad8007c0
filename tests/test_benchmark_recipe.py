"""benchmarks/recipe.py: every task of the suite is a valid run of the shipped defaults."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import recipe  # noqa: E402

from microdreamer.cli import load_config  # noqa: E402
from microdreamer.train import TrainConfig, check_config  # noqa: E402


@pytest.mark.parametrize("name", list(recipe.TASKS))
def test_every_task_builds_with_the_default_agent(name, tmp_path, request):
    task = recipe.TASKS[name]
    if task["env"] == "FromMask-v0":
        request.getfixturevalue("shared_data")  # the lab's chip maps: skip without them
    cfg = recipe.task_config(name, None, threads=1)
    # nothing but the env, the observation's routing and the schedule differ from default
    agent = dict(cfg["agent"])
    if task.get("obs") == "image":
        assert agent.pop("encoder_keys") == ["image"] and agent.pop("decoder_keys") == ["image"]
    default = load_config("default", {})["agent"]
    assert {k: v for k, v in agent.items() if k not in ("encoder_keys", "decoder_keys")} == {
        k: v for k, v in default.items() if k not in ("encoder_keys", "decoder_keys")}
    assert cfg["total_steps"] == task["budget"] and cfg["eval_every"] >= 1000
    check_config(TrainConfig.from_dict({**cfg, "run_dir": str(tmp_path / name)}))
    assert not (tmp_path / name).exists()


def test_unknown_task_is_refused(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["recipe.py", "--tasks", "maze9"])
    with pytest.raises(SystemExit):
        recipe.main()
    assert "unknown task(s) ['maze9']" in capsys.readouterr().err


@pytest.mark.parametrize("flag, value", [("--budget", "0"), ("--budget", "-5"),
                                         ("--jobs", "0")])
def test_bad_counts_are_usage_errors(flag, value, capsys, monkeypatch, tmp_path):
    # refused while parsing (--budget 0 used to mean each task's own budget), nothing trained
    out = tmp_path / "recipe.json"
    monkeypatch.setattr(sys, "argv", ["recipe.py", "--tasks", "maze2", flag, value,
                                      "--out", str(out)])
    with pytest.raises(SystemExit) as exit_info:
        recipe.main()
    assert exit_info.value.code == 2
    assert f"argument {flag}: expected a whole number >= 1" in capsys.readouterr().err
    assert not out.exists()


def test_recipe_quick_runs_as_written(tmp_path):
    # README: python benchmarks/recipe.py (here its --quick smoke form on one task)
    import json
    import subprocess

    out, runs = tmp_path / "recipe.json", tmp_path / "runs"
    script = str(ROOT / "benchmarks" / "recipe.py")
    run = subprocess.run([sys.executable, script, "--quick", "--tasks", "maze2-levels",
                          "--out", str(out), "--runs", str(runs)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    record = json.loads(out.read_text())
    assert record["headline"]["tasks"] == 1
    row = record["detail"]["tasks"][0]
    assert row["task"] == "maze2-levels" and row["updates"] > 0 and row["history"]
    # --collect rebuilds the same table from the run folders without training
    again = tmp_path / "collected.json"
    run = subprocess.run([sys.executable, script, "--collect", str(runs), "--out", str(again)],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    collected = json.loads(again.read_text())["detail"]["tasks"][0]
    assert collected["finished"] and collected["updates"] == row["updates"]
    assert [h["step"] for h in collected["history"]] == [h["step"] for h in row["history"]]
    # the references are scored on the same episodes either way, beside the agent's return
    assert list(row["references"]) == ["random", "off", "planner"]
    assert collected["references"] == row["references"]
    assert row["final_return"] == row["history"][-1]["eval/return"]


def test_a_resumed_runs_pause_is_not_training_time():
    # records every 1,000 env steps of 8 envs; the run ended at 2,000 and was resumed with
    # --resume an hour later (its first record: one vector step on)
    times = [0.0, 100.0, 200.0, 3800.0, 3900.0]
    steps = [0, 1000, 2000, 2008, 3000]
    records = [{"time": t, "step": s} for t, s in zip(times, steps, strict=True)]
    assert recipe.training_clock(records, num_envs=8) == [0.0, 100.0, 200.0, 200.0, 300.0]
    # a slow stretch that still steps is training time
    records[3]["step"] = 2500
    assert recipe.training_clock(records, num_envs=8)[-1] == 3900.0
