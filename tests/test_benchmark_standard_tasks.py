"""benchmarks/standard_tasks.py: sheeprl's output read right, matched settings, a quick run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import standard_tasks  # noqa: E402
from common import SHEEPRL_VENV  # noqa: E402


def test_sheeprl_lines_give_episodes_and_test_return():
    lines = [(1.0, "Seed set to 0"),
             (2.0, "Rank-0: policy_step=44, reward_env_1=11.0"),
             (2.5, "Rank-0: policy_step=60, reward_env_3=-1.5e+02"),
             (9.0, "Test - Reward: 37.0")]
    episodes, test = standard_tasks.parse_sheeprl(lines)
    assert episodes == [(44, 2.0, 11.0), (60, 2.5, -150.0)]
    assert test == 37.0
    assert standard_tasks.parse_sheeprl(lines[:1]) == ([], None)


def test_curve_is_the_mean_of_the_last_episodes_finished_by_each_step():
    episodes = [(s, s / 10, float(s)) for s in range(10, 301, 10)]  # 30 episodes
    points = standard_tasks.curve(episodes, every=100, budget=300)
    assert [p["step"] for p in points] == [100, 200, 300]
    assert points[0]["return"] == pytest.approx(55.0)                  # 10..100, all 10
    assert points[2]["return"] == pytest.approx(sum(range(110, 301, 10)) / 20)  # last 20
    assert points[2]["episodes"] == 30 and points[2]["wall_s"] == 30.0
    assert standard_tasks.curve([], every=100, budget=300) == []


def test_both_agents_get_the_same_ratio_batch_prefill_and_size():
    ours = standard_tasks.ours_config("pendulum", 5000, 64.0, 1024, 4, 2, 3, quick=False)
    theirs = standard_tasks.sheeprl_overrides("pendulum", 5000, 64.0, 1024, 4, 3)
    b, t = standard_tasks.BATCH
    assert (ours["batch_size"], ours["batch_length"]) == (b, t)
    assert f"algo.per_rank_batch_size={b}" in theirs
    assert f"algo.per_rank_sequence_length={t}" in theirs
    # replayed steps per env step (ours) = gradient steps per policy step x B x T (sheeprl)
    ratio = next(float(a.split("=")[1]) for a in theirs if a.startswith("algo.replay_ratio="))
    assert ratio * b * t == pytest.approx(ours["train_ratio"])
    assert "algo.learning_starts=1024" in theirs and ours["prefill"] == 1024
    assert "env.num_envs=4" in theirs and ours["num_envs"] == 4
    assert "seed=3" in theirs and ours["seed"] == 3
    assert "env.id=Pendulum-v1" in theirs and ours["env"] == "Pendulum-v1"
    size = standard_tasks.MATCHED[standard_tasks.SIZE]
    assert f"algo={standard_tasks.SIZE}" in theirs
    assert all(ours["agent"][k] == v for k, v in size.items())


@pytest.mark.parametrize("args, message", [
    (["--tasks", "acrobot"], "unknown task"),
    (["--agents", "ppo"], "unknown agent"),
    (["--budget", "1500", "--prefill", "1024"], "raise the budget"),
])
def test_bad_arguments_are_refused_before_anything_runs(args, message, capsys):
    with pytest.raises(SystemExit) as exc:
        standard_tasks.main(args)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def quick_run(out: Path, agent: str, task: str) -> dict:
    """``standard_tasks.py --quick`` for one agent and task, as a user runs it; its JSON."""
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "standard_tasks.py"),
                          "--quick", "--agents", agent, "--tasks", task, "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(out.read_text())


def test_quick_run_of_ours_as_written(tmp_path):
    out = tmp_path / "standard.json"
    result = quick_run(out, "ours", "pendulum")
    row = result["detail"]["tasks"]["pendulum"]["ours"]
    assert row["ok"] and row["curve"], row
    assert result["headline"]["return_at_budget"]["pendulum"]["ours"] == row["curve"][-1]["return"]
    assert row["curve"][-1]["return"] < 0  # Pendulum's returns are negative costs
    assert out.with_suffix(".png").exists()


@pytest.mark.skipif(not (SHEEPRL_VENV / "bin" / "python").exists(),
                    reason="sheeprl's venv is not installed here (agent_speed.py or a full "
                           "standard_tasks.py run installs it)")
def test_quick_run_of_sheeprl_as_written(tmp_path):
    result = quick_run(tmp_path / "standard.json", "sheeprl", "cartpole")
    row = result["detail"]["tasks"]["cartpole"]["sheeprl"]
    assert row["ok"], row.get("log")
    assert row["episodes"] >= 10 and row["curve"][-1]["return"] > 0
    assert "algo.replay_ratio=0.03125" in row["overrides"]  # quick: ratio 8 over 16 x 16
    # it trained as often as ours would: (600 - 200 prefill) x 8 / (16 x 16) updates
    assert row["updates"] == pytest.approx(400 * 8 / 256, abs=2)
