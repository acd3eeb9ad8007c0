"""World-model diagnostics: the report's checks on an agent whose answers are known."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

import microdreamer  # noqa: F401  (registers the environments)
from microdreamer.agent import Agent, AgentConfig
from microdreamer.diagnose import (
    _actor_report,
    _auc,
    _real_return,
    diagnose,
    summary_lines,
    updates_to_learn,
    world_model_curve,
)
from microdreamer.train import TrainConfig, Trainer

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
    # a constant prediction tells no class apart from the rest
    assert all(r["auc"] == 0.5 for name, r in report["reward"].items()
               if r["steps"] and name != "mid")
    assert sum(r["steps"] for r in report["reward"].values()) == pytest.approx(
        report["episodes"]["mean_length"] * 2)
    assert set(report["reconstruction"]) == {"agent_xy_mae", "target_xy_mae"}
    im = report["imagination"]
    assert im["states"] == 2 and len(im["per_state"][0]["model"]) == env.action_space.n
    # constant imagined returns cannot rank the actions: no correlation is reported
    assert im["mean_corr"] is None and im["first_reward"]["corr"] is None
    assert im["first_reward"]["abs_error"] > 0
    assert all(np.isfinite(s["real"]).all() for s in im["per_state"])
    assert any("imagined vs real" in line for line in summary_lines(report))
    # the actor's probabilities at each state, and how its choice ranks
    probs = im["per_state"][0]["policy"]
    assert len(probs) == env.action_space.n and sum(probs) == pytest.approx(1.0, abs=1e-5)
    assert im["actor"]["states"] == 2 and im["actor"]["regret"] >= 0
    assert any("actor's most probable action" in line for line in summary_lines(report))


def test_a_policy_on_one_action_is_reported_as_collapsed():
    env, agent = _setup()
    report = diagnose(agent, env, episodes=2, states=0)
    acts = report["actions"]  # near uniform at the start: no action dominates
    assert acts["steps"] == sum(acts["counts"]) == report["episodes"]["mean_length"] * 2
    assert len(acts["counts"]) == env.action_space.n and acts["top_share"] < 0.5
    assert not any("collapsed" in line for line in summary_lines(report))
    with torch.no_grad():  # the actor's output now says action 3, whatever the state
        agent.actor.net.out.bias[3] = 50.0
    report = diagnose(agent, env, episodes=2, states=0)
    assert report["actions"]["top"] == 3 and report["actions"]["top_share"] >= 0.9
    assert any("3 most often" in line and "collapsed" in line
               for line in summary_lines(report))


def test_actor_report_ranks_the_most_probable_action():
    per_state = [
        # picks action 1: the model's best and the real best, no regret
        {"model": [0.0, 1.0, 0.5], "real": [0.1, 0.9, 0.2], "policy": [0.2, 0.7, 0.1]},
        # picks action 0 (staying still, say): the model prefers 2, the real best is 2
        {"model": [0.3, 0.1, 0.6], "real": [0.2, 0.0, 0.5], "policy": [0.8, 0.1, 0.1]},
    ]
    actor = _actor_report(per_state)
    assert actor == {"states": 2, "picks_model_best": 1, "picks_real_best": 1,
                     "regret": pytest.approx(0.15)}
    assert _actor_report([{**per_state[0], "policy": None}]) is None  # continuous actions


def test_real_return_is_the_discounted_sum_of_reseeded_copies():
    env, agent = _setup()
    obs, _ = env.reset(seed=3)
    _, state = agent.policy({k: v[None] for k, v in obs.items()}, None, np.array([True]))
    twin = copy.deepcopy(env)
    twin.unwrapped.reseed_noise(5)
    torch.manual_seed(1)
    got, first = _real_return(agent, env, state, np.int64(2), horizon=1, rollouts=1, seed=5)
    _, r, _, _, _ = twin.step(np.int64(2))
    # one step: the return is that step's reward, with the copy's noise drawn from the seed
    assert got == pytest.approx(r) and first == pytest.approx(r)
    # the original env was not stepped
    assert env.unwrapped.steps == 0


def test_reseeded_copies_draw_their_own_noise():
    env, _ = _setup()
    env.reset(seed=3)
    ends = []
    for seed in (0, 1, 0):
        sim = copy.deepcopy(env)
        sim.unwrapped.reseed_noise(seed)
        for _ in range(3):
            sim.step(np.int64(1))
        ends.append((sim.unwrapped.state.x, sim.unwrapped.state.y))
    # a plain deep copy would repeat the original's noise: the copies' real outcomes are
    # then one draw, not a mean over the swarm's random motion
    assert ends[0] == ends[2] and ends[0] != ends[1]


def test_auc_ranks_a_class_against_the_rest():
    assert _auc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 1.0
    assert _auc(np.array([0.0]), np.array([1.0, 2.0])) == 0.0
    assert _auc(np.array([1.0, 1.0]), np.array([1.0])) == 0.5
    assert _auc(np.array([]), np.array([1.0])) is None


def test_bad_arguments_are_named():
    env, agent = _setup()
    with pytest.raises(ValueError, match="horizon >= 1"):
        diagnose(agent, env, horizon=0)


def _curve_trainer(tmp_path, head_start: int) -> Trainer:
    return Trainer(TrainConfig(
        env_kwargs={"layout_kwargs": {"cells": 2}, "max_steps": 30},
        agent={**SMALL, "lr": 1e-3, "wm_head_start": head_start}, num_envs=2, prefill=256,
        batch_size=4, batch_length=8, threads=1, run_dir=str(tmp_path / "run")))


def test_the_world_model_curve_trains_only_the_model_on_the_prefill(tmp_path):
    trainer = _curve_trainer(tmp_path, head_start=250)
    actor = {k: v.clone() for k, v in trainer.agent.actor.state_dict().items()}
    world_model = {k: v.clone() for k, v in trainer.agent.wm.state_dict().items()}
    result = world_model_curve(trainer, updates=250, every=50, episodes=2)
    trainer.close()
    curve = result["curve"]
    assert [p["updates"] for p in curve] == [0, 50, 100, 150, 200, 250]
    # the prefill alone: no env step of a policy, the updates those of the head start
    assert result["prefill_steps"] == trainer.env_steps == 256
    assert trainer.updates == trainer.head_start_updates == 250
    assert all(torch.equal(actor[k], v) for k, v in trainer.agent.actor.state_dict().items())
    assert any(not torch.equal(world_model[k], v)
               for k, v in trainer.agent.wm.state_dict().items())
    # 2 held-out 30-step episodes, each closed by its final observation
    assert result["held_out_steps"] == 2 * 31
    assert set(result["spread"]) == {"agent_xy_mae", "target_xy_mae"}
    assert all(0 < v < 1 for v in result["spread"].values())
    # the model learns the target (constant within an episode) first: well below a
    # constant guess's error within 250 updates (0.13 against 0.23 here)
    assert updates_to_learn(result, "target_xy_mae", fraction=0.75) is not None
    assert curve[-1]["target_xy_mae"] < curve[0]["target_xy_mae"]
    assert updates_to_learn(result, "agent_xy_mae", fraction=1e-9) is None


def test_the_world_model_curve_refuses_a_run_whose_actor_would_train(tmp_path):
    trainer = _curve_trainer(tmp_path, head_start=5)
    with pytest.raises(ValueError, match="wm_head_start \\(5\\) must be at least updates=30"):
        world_model_curve(trainer, updates=30)
    assert trainer.env_steps == 0  # refused before any env step
    trainer.close()
