"""benchmarks/sample_efficiency.py: steps to 90% per method, its headline and its errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import sample_efficiency as se  # noqa: E402

from microdreamer.evaluation import steps_to_success  # noqa: E402

SCRIPT = str(ROOT / "benchmarks" / "sample_efficiency.py")


def test_steps_to_success_reads_every_learners_history():
    agent = [{"step": 1000, "eval/success_rate": 0.5}, {"step": 2000, "eval/success_rate": 0.95},
             {"step": 3000, "eval/success_rate": 0.9}]
    assert steps_to_success(agent) == 2000
    sb3 = [{"step": 3000, "success_rate": 1.0}, {"step": 1500, "success_rate": 0.9}]
    assert steps_to_success(sb3) == 1500  # the first step, whatever the order
    assert steps_to_success(sb3, rate=1.0) == 3000
    # never reached, NaN, no success key, empty: None
    assert steps_to_success([{"step": 5, "success_rate": 0.89}]) is None
    assert steps_to_success([{"step": 5, "success_rate": math.nan}]) is None
    assert steps_to_success([{"step": 5, "train/return": 3.0}]) is None
    assert steps_to_success([]) is None


def _row(method, seed, steps_to_90, best, env="maze2"):
    return {"env": env, "method": method, "seed": seed, "steps_to_90": steps_to_90,
            "best_success": best, "wall_s": 1.0, "history": []}


def test_headline_counts_a_seed_that_never_reached_as_null():
    rows = [_row("microdreamer", 0, 2000, 1.0), _row("microdreamer", 1, 4000, 0.95),
            _row("ppo", 0, 9000, 0.9), _row("ppo", 1, 3000, 0.92),
            _row("sac", 0, 6000, 0.9), _row("sac", 1, None, 0.5),
            _row("planner", None, 0, 1.0)]
    head = se.headline(rows, ["maze2"], list(se.METHODS))
    steps = head["steps_to_90"]["maze2"]
    assert steps["microdreamer"] == {"mean": 3000, "reached": "2/2", "per_seed": [2000, 4000]}
    assert steps["sac"] == {"mean": None, "reached": "1/2", "per_seed": [6000, None]}
    assert steps["planner"]["reached"] == "1/1" and "dqn" not in steps
    assert head["best_success"]["maze2"]["sac"] == {"mean": 0.7, "min": 0.5, "max": 0.9}
    # the best model-free method that reached 90% on every seed (ppo, 6000) over the agent's
    assert head["best_model_free"]["maze2"] == "ppo"
    assert head["fewer_steps_than_model_free"]["maze2"] == 2.0
    rows[1]["steps_to_90"] = None  # the agent missed on one seed: no ratio
    assert se.headline(rows, ["maze2"], list(se.METHODS))[
        "fewer_steps_than_model_free"]["maze2"] is None


@pytest.mark.parametrize("env", list(se.ENVS))
def test_every_env_trains_the_default_agent_on_one_schedule(env, tmp_path):
    from microdreamer.cli import load_config
    from microdreamer.train import TrainConfig, check_config

    args = se.argparse.Namespace(quick=False, budget=None, eval_every=None, eval_episodes=None)
    sched = se.schedule(args, env)
    assert sched == {"budget": se.ENVS[env]["budget"], "eval_every": 1000, "eval_episodes": 20}
    cfg = se.agent_config(env, seed=2, sched=sched, threads=1, quick=False)
    assert cfg["agent"] == load_config("default", {})["agent"]  # nothing tuned per env
    assert cfg["env"] == "microdreamer/" + se.ENVS[env]["env"]
    assert cfg["env_kwargs"] == se.ENVS[env]["env_kwargs"] and cfg["seed"] == 2
    assert cfg["total_steps"] == sched["budget"] and cfg["target_success"] is None
    check_config(TrainConfig.from_dict({**cfg, "run_dir": str(tmp_path / env)}))


@pytest.mark.parametrize("argv, message", [
    (["--envs", "Maze-v9"], "--envs: unknown envs ['Maze-v9']: choose from Maze-v0"),
    (["--methods", "microdreamer,a2c"], "--methods: unknown methods ['a2c']: choose from"),
    (["--seeds", "0,x"], "--seeds '0,x': a comma list of integers"),
    (["--agent-seeds", ""], "--agent-seeds: give at least one seed"),
    (["--budget", "0"], "argument --budget: expected a whole number >= 1, got 0"),
])
def test_bad_arguments_exit_with_a_clear_message(argv, message, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["sample_efficiency.py", *argv])
    with pytest.raises(SystemExit) as err:
        se.main()
    assert err.value.code == 2 and message in capsys.readouterr().err


def test_quick_run_on_one_env_with_every_method(tmp_path):
    out = tmp_path / "se.json"
    run = subprocess.run([sys.executable, SCRIPT, "--quick", "--envs", "maze2", "--seeds",
                          "0", "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    record = json.loads(out.read_text())
    head = record["headline"]
    assert record["quick"] and head["runs_finished"] == "6/6"
    assert set(head["steps_to_90"]["maze2"]) == set(se.METHODS)
    for method, steps in head["steps_to_90"]["maze2"].items():
        n = 1  # one seed (a second doubles the time; the spread is tested above)
        assert set(steps) == {"mean", "reached", "per_seed"} and len(steps["per_seed"]) == n
        assert steps["reached"] == f"{sum(s is not None for s in steps['per_seed'])}/{n}"
        best = head["best_success"]["maze2"][method]
        assert best["min"] <= best["mean"] <= best["max"]
    assert "maze2" in head["fewer_steps_than_model_free"]
    runs = record["detail"]["runs"]
    by = {(r["method"], r["seed"]): r for r in runs}
    assert by[("sac", 0)]["env_kwargs"]["action_type"] == "continuous"
    assert by[("ppo", 0)]["obs_keys"] == ["agent_xy", "target_xy"]
    every = record["detail"]["envs"]["maze2"]["eval_every"]
    agent_steps = [h["step"] for h in by[("microdreamer", 0)]["history"]]
    assert agent_steps == [every * (i + 1) for i in range(len(agent_steps))]
    for method in ("ppo", "sac", "dqn"):  # the agent's schedule (so the same eval seeds)
        assert [h["step"] for h in by[(method, 0)]["history"]] == agent_steps
    assert by[("microdreamer", 0)]["updates"] > 0
    png = out.with_suffix(".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_the_agent_can_train_on_fewer_seeds_than_the_model_free_learners():
    plan = se.plan_of(["maze2"], ["microdreamer", "ppo", "random"], [0, 1, 2], [0])
    assert plan[0] == ("random", "maze2", None)
    assert [s for m, _, s in plan if m == "microdreamer"] == [0]
    assert [s for m, _, s in plan if m == "ppo"] == [0, 1, 2]
    # a seed only the agent has still comes after the whole seeds before it
    plan = se.plan_of(["maze2"], ["microdreamer", "ppo"], [0], [0, 3])
    assert plan == [("microdreamer", "maze2", 0), ("ppo", "maze2", 0),
                    ("microdreamer", "maze2", 3)]


def _run(*argv):
    return subprocess.run([sys.executable, SCRIPT, "--quick", "--envs", "maze2", *argv],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_add_to_runs_again_an_agent_run_of_other_settings_than_the_defaults(tmp_path):
    first, second = tmp_path / "first.json", tmp_path / "second.json"
    assert _run("--methods", "microdreamer", "--seeds", "0", "--out", str(first)
                ).returncode == 0
    before = json.loads(first.read_text())
    kept = _run("--methods", "microdreamer", "--seeds", "0", "--add-to", str(first),
                "--out", str(second))
    assert json.loads(second.read_text())["detail"]["runs"] == before["detail"]["runs"]
    assert "not kept" not in kept.stdout
    stale = json.loads(first.read_text())
    stale["detail"]["runs"][0]["agent"]["lr"] = 0.5  # as if the defaults changed since
    stale["detail"]["runs"][0]["training"]["prefill_hold"] = 99.0  # the training's too
    first.write_text(json.dumps(stale))
    rerun = _run("--methods", "microdreamer", "--seeds", "0", "--add-to", str(first),
                 "--out", str(second))
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert "lr: 0.5 then, 0.001 now, prefill_hold: 99.0 then" in rerun.stdout
    assert "not kept" in rerun.stdout
    row = json.loads(second.read_text())["detail"]["runs"][0]
    assert row["agent"] == before["detail"]["runs"][0]["agent"]  # trained again, today's
    assert row["training"] == before["detail"]["runs"][0]["training"]


def test_add_to_keeps_the_finished_runs_and_runs_only_the_rest(tmp_path):
    first, second = tmp_path / "first.json", tmp_path / "second.json"
    assert _run("--methods", "random", "--out", str(first)).returncode == 0
    before = json.loads(first.read_text())
    run = _run("--methods", "random,planner", "--add-to", str(first), "--out", str(second))
    assert run.returncode == 0, run.stderr[-2000:]
    after = json.loads(second.read_text())
    rows = {r["method"]: r for r in after["detail"]["runs"]}
    assert rows["random"] == before["detail"]["runs"][0]  # kept as it was, not rerun
    assert rows["planner"]["history"] and after["headline"]["runs_finished"] == "2/2"
    assert after["detail"]["added_to"]["commands"] == [before["command"]]
    assert after["detail"]["added_to"]["machines"] == [before["machine"]]
    # two results merged: each kept run from the result that holds it, nothing rerun
    planner, merged = tmp_path / "planner.json", tmp_path / "merged.json"
    assert _run("--methods", "planner", "--out", str(planner)).returncode == 0
    run = _run("--methods", "random,planner", "--add-to", str(first), str(planner),
               "--out", str(merged))
    assert run.returncode == 0, run.stderr[-2000:]
    both = json.loads(merged.read_text())
    assert both["detail"]["runs"] == [before["detail"]["runs"][0],
                                      json.loads(planner.read_text())["detail"]["runs"][0]][::-1]
    assert len(both["detail"]["added_to"]["commands"]) == 2
    # another schedule, or not this benchmark's result: refused before anything runs
    before["detail"]["runs"][0]["eval_episodes"] = 7
    first.write_text(json.dumps(before))
    run = _run("--methods", "planner", "--add-to", str(first), "--out", str(second))
    assert run.returncode == 2 and "its random run on maze2 used eval_episodes 7" in run.stderr
    first.write_text(json.dumps({"benchmark": "recipe", "detail": {"runs": []}}))
    run = _run("--add-to", str(first), "--out", str(second))
    assert run.returncode == 2 and "a 'recipe' result" in run.stderr
    run = _run("--add-to", str(tmp_path / "missing.json"), "--out", str(second))
    assert run.returncode == 2 and "not a readable sample_efficiency result" in run.stderr
