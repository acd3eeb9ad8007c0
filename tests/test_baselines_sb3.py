"""SB3 baselines: each algorithm trains briefly and is scored by evaluate_policy."""

import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import microdreamer  # noqa: E402, F401 - registers the environments
from microdreamer.baselines import SB3Policy, train_sb3  # noqa: E402
from microdreamer.baselines.sb3 import default_policy  # noqa: E402
from microdreamer.evaluation import evaluate_policy  # noqa: E402

MAZE = "microdreamer/Maze-v0"
TINY = {"layout_kwargs": {"cells": 2}, "max_steps": 30}
VECTORS = ["agent_xy", "target_xy"]
SMALL = {"policy_kwargs": {"net_arch": [32, 32]}}
ALGO_KWARGS = {
    "ppo": {**SMALL, "n_steps": 64, "batch_size": 32, "n_epochs": 1},
    "dqn": {**SMALL, "learning_starts": 50, "batch_size": 16},
    "sac": {**SMALL, "learning_starts": 50, "batch_size": 16},
}


@pytest.mark.parametrize("algo", ["ppo", "dqn", "sac"])
def test_each_algo_trains_and_evaluates(algo):
    kwargs = {**TINY, "action_type": "continuous"} if algo == "sac" else TINY
    seen = []
    run = train_sb3(MAZE, algo, total_steps=200, seed=0, env_kwargs=kwargs, obs_keys=VECTORS,
                    eval_every=100, eval_episodes=1, on_eval=seen.append,
                    algo_kwargs=ALGO_KWARGS[algo], device="cpu")
    model, history = run
    assert model.num_timesteps >= 200
    assert [h["step"] for h in history][:2] == [100, 200] and seen == history
    assert {"success_rate", "return", "path_efficiency", "wall_s"} <= set(history[-1])
    assert set(model.observation_space.spaces) == set(VECTORS)
    # The policy runs on the full (unfiltered) env, through the common evaluation.
    env = gym.make(MAZE, **kwargs)
    r = evaluate_policy(env, SB3Policy(model), episodes=2, seed=3)
    assert r["episodes"] == 2 and 0.0 <= r["success_rate"] <= 1.0
    assert all(1 <= n <= 30 for n in r["per_episode"]["length"])
    # Deterministic: the same episodes twice give the same returns.
    assert evaluate_policy(env, SB3Policy(model), episodes=2, seed=3)["per_episode"][
        "return"] == r["per_episode"]["return"]


def test_ppo_on_images_uses_the_multi_input_policy():
    run = train_sb3(MAZE, "ppo", total_steps=64, env_kwargs=TINY,
                    obs_keys=["image", "target_xy"], eval_episodes=1, device="cpu",
                    algo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1})
    assert type(run.model.policy).__name__ == "MultiInputActorCriticPolicy"
    assert len(run.history) == 1 and run.history[0]["step"] >= 64


def test_factory_of_a_plain_box_env():
    made = []

    def factory(**kw):
        made.append(kw)
        return gym.make("CartPole-v1", **kw)

    run = train_sb3(factory, "ppo", total_steps=64, env_kwargs={"max_episode_steps": 50},
                    eval_episodes=2, device="cpu",
                    algo_kwargs={**SMALL, "n_steps": 32, "batch_size": 32, "n_epochs": 1})
    assert type(run.model.policy).__name__ == "ActorCriticPolicy"   # MlpPolicy
    assert made == [{"max_episode_steps": 50}] * 2                   # train and eval envs
    last = run.history[-1]
    assert last["return"] == last["length"] <= 50 and last["success_rate"] == 0.0
    assert np.isnan(last["path_efficiency"])
    with pytest.raises(TypeError, match="not a gym.Env"):
        train_sb3(lambda: object(), "ppo", total_steps=10)


def test_a_run_leaves_no_sb3_log_folder_in_the_temporary_directory(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3's own logger writes
    train_sb3("CartPole-v1", "ppo", total_steps=64, eval_episodes=1, device="cpu",
              algo_kwargs={**SMALL, "n_steps": 32, "batch_size": 32, "n_epochs": 1})
    assert not list(tmp_path.glob("SB3-*")), list(tmp_path.iterdir())


def test_policy_choice():
    from gymnasium import spaces

    assert default_policy(gym.make(MAZE).observation_space) == "MultiInputPolicy"
    assert default_policy(spaces.Box(0, 255, (64, 64, 3), np.uint8)) == "CnnPolicy"
    assert default_policy(gym.make("CartPole-v1").observation_space) == "MlpPolicy"


def test_bad_inputs_get_clear_errors(monkeypatch):
    with pytest.raises(ValueError, match="choose one of ppo, sac, dqn"):
        train_sb3(MAZE, "a2c", total_steps=10)
    with pytest.raises(ValueError, match="DQN needs a Discrete"):
        train_sb3(MAZE, "dqn", total_steps=10, env_kwargs={**TINY, "action_type": "continuous"})
    with pytest.raises(ValueError, match=r"SAC needs .*'action_type': 'continuous'"):
        train_sb3(MAZE, "sac", total_steps=10, env_kwargs=TINY)
    with pytest.raises(ValueError, match="obs_keys.*agent_xy"):
        train_sb3(MAZE, "ppo", total_steps=10, env_kwargs=TINY, obs_keys=["xy"])
    with pytest.raises(ValueError, match="needs Dict observations"):
        train_sb3("CartPole-v1", "ppo", total_steps=10, obs_keys=["x"])
    with pytest.raises(ValueError, match="total_steps"):
        train_sb3(MAZE, "ppo", total_steps=0)
    with pytest.raises(TypeError, match="Stable-Baselines3 model"):
        SB3Policy(object())
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # as if not installed
    with pytest.raises(ImportError, match=r"pip install 'microdreamer\[baselines\]'"):
        train_sb3(MAZE, "ppo", total_steps=10)


def test_readme_baselines_example_runs(capsys):
    """The README's baselines snippet, as written, at a budget of seconds."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## Baselines and evaluation"):]
    code = section[section.index("```python") + len("```python"):section.index("```\n", 10)]
    assert "total_steps=20_000" in code and "eval_every=5_000" in code
    exec(code.replace("total_steps=20_000", "total_steps=300")
         .replace("eval_every=5_000", "eval_every=150"), {})
    success, random_success = map(float, capsys.readouterr().out.split())
    assert 0 <= success <= 1 and 0 <= random_success <= 1
