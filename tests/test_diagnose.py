"""World-model diagnostics: the report's checks on an agent whose answers are known."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

import microdreamer  # noqa: F401  (registers the environments)
from microdreamer.agent import Agent, AgentConfig
from microdreamer.diagnose import _real_return, diagnose, summary_lines

SMALL = dict(deter=64, hidden=32, units=32, cnn_depth=4, classes=4, stoch=4, blocks=2,
             warmup=0, encoder_keys=("agent_xy", "target_xy"),
             decoder_keys=("agent_xy", "target_xy"))


def _setup():
    torch.manual_seed(0)
    env = gym.make("microdreamer/Maze-v0", layout_kwargs={"cells": 2}, max_steps=30)
    agent = Agent(env.observation_space, env.action_space,
                  AgentConfig.from_preset("tiny", **SMALL))
    return env, agent


def test_untrained_model_predicts_zero_reward_and_no_return_ranking():
    env, agent = _setup()
    report = diagnose(agent, env, episodes=2, states=2, horizon=3, rollouts=2)
    # the reward head is zero-initialised: every class is predicted as exactly 0
    seen = [r for r in report["reward"].values() if r["steps"]]
    assert seen and all(r["pred_mean"] == pytest.approx(0.0, abs=1e-6) for r in seen)
    assert sum(r["steps"] for r in report["reward"].values()) == pytest.approx(
        report["episodes"]["mean_length"] * 2)
    assert set(report["reconstruction"]) == {"agent_xy_mae", "target_xy_mae"}
    im = report["imagination"]
    assert im["states"] == 2 and len(im["per_state"][0]["model"]) == env.action_space.n
    # constant imagined returns cannot rank the actions: no correlation is reported
    assert im["mean_corr"] is None
    assert all(np.isfinite(s["real"]).all() for s in im["per_state"])
    assert any("imagined vs real" in line for line in summary_lines(report))


def test_real_return_is_the_discounted_sum_of_a_copied_rollout():
    env, agent = _setup()
    obs, _ = env.reset(seed=3)
    _, state = agent.policy({k: v[None] for k, v in obs.items()}, None, np.array([True]))
    twin = copy.deepcopy(env)
    torch.manual_seed(1)
    got = _real_return(agent, env, state, np.int64(2), horizon=1, rollouts=1)
    _, r, _, _, _ = twin.step(np.int64(2))
    # one step: the return is that step's reward (physics noise is seeded in the copy)
    assert got == pytest.approx(r)
    # the original env was not stepped
    assert env.unwrapped.steps == 0


def test_bad_arguments_are_named():
    env, agent = _setup()
    with pytest.raises(ValueError, match="horizon >= 1"):
        diagnose(agent, env, horizon=0)
