"""evaluate_policy: metrics on hand-checkable cases, the simple policies, its callers."""

import math

import gymnasium as gym
import numpy as np
import pytest

import microdreamer  # noqa: F401 - registers the environments
from microdreamer.baselines import (
    OffPolicy,
    PlannerPolicy,
    RandomPolicy,
    reference_scores,
    run_planner,
)
from microdreamer.envs import MicroRobotEnv
from microdreamer.evaluation import AgentPolicy, evaluate_policy, path_efficiency

TINY = {"layout_kwargs": {"cells": 2}, "max_steps": 60}
KEYS = {"success_rate", "return", "steps_to_target", "collisions", "path_efficiency",
        "length", "episodes", "per_episode", "frames"}


def tiny_maze(**kw) -> gym.Env:
    return gym.make("microdreamer/Maze-v0", **{**TINY, **kw})


def trail_length(env: MicroRobotEnv) -> float:
    trail = np.asarray(env._trail)
    return float(np.hypot(*np.diff(trail, axis=0).T).sum())


class Recorder:
    """Wraps a policy; keeps the start, swarm radius and target of each episode."""

    def __init__(self, inner):
        self.inner, self.starts = inner, []

    def reset(self, env, obs):
        u = env.unwrapped
        self.starts.append((u.state.x, u.state.y, u.radius_px, u.target.copy()))
        self.inner.reset(env, obs)

    def act(self, obs, env):
        return self.inner.act(obs, env)


def test_planner_on_tiny_maze_succeeds_with_near_shortest_path():
    env = tiny_maze(max_steps=100)
    rec = Recorder(PlannerPolicy())
    lengths = []
    seen = []

    def on_episode(success):
        seen.append(success)
        u = env.unwrapped
        lengths.append(trail_length(u))

    r = evaluate_policy(env, rec, episodes=3, seed=0, on_episode=on_episode)
    assert set(r) == KEYS and r["episodes"] == 3 and seen == [True, True, True]
    assert r["success_rate"] == 1.0
    assert r["steps_to_target"] == r["length"] == np.mean(r["per_episode"]["length"])
    # The path is the env's own trail (reset position, then one point per step) ...
    np.testing.assert_allclose(r["per_episode"]["path_px"], lengths, rtol=1e-9)
    # ... and the shortest way is the geodesic to the edge of the target disk.
    u = env.unwrapped
    for (x, y, radius, target), shortest in zip(rec.starts, r["per_episode"]["shortest_px"],
                                                strict=True):
        geo = u.layout.distance_field(target, radius)[int(round(y)), int(round(x))]
        assert shortest == pytest.approx(geo - u.target_radius_px)
    eff = r["per_episode"]["path_efficiency"]
    np.testing.assert_allclose(eff, np.divide(lengths, r["per_episode"]["shortest_px"]))
    assert r["path_efficiency"] == pytest.approx(np.mean(eff))
    # No path to the target disk is shorter than the geodesic one (the swarm's zigzag
    # under discrete pushes makes the planner's about twice as long).
    assert all(1.0 <= e <= 5.0 for e in eff), eff


class DetourThenPlan:
    """Random actions for ``detour`` steps, then the planner: a longer path, same target."""

    def __init__(self, detour):
        self.detour, self.random, self.planner = detour, RandomPolicy(1), PlannerPolicy()

    def reset(self, env, obs):
        self.n = 0
        self.random.reset(env, obs)
        self.planner.reset(env, obs)

    def act(self, obs, env):
        self.n += 1
        return (self.random if self.n <= self.detour else self.planner).act(obs, env)


def test_a_detour_lowers_path_efficiency():
    env = tiny_maze(max_steps=150)
    direct = evaluate_policy(env, PlannerPolicy(), episodes=2, seed=5)
    detour = evaluate_policy(env, DetourThenPlan(30), episodes=2, seed=5)
    assert direct["success_rate"] == detour["success_rate"] == 1.0
    assert detour["path_efficiency"] > direct["path_efficiency"] + 0.5
    assert detour["steps_to_target"] > direct["steps_to_target"]


def test_path_efficiency_definition_edges():
    assert path_efficiency(30.0, 20.0) == 1.5
    assert math.isnan(path_efficiency(5.0, 0.5))          # started at the target
    assert math.isnan(path_efficiency(5.0, math.inf))     # no way to the target


@pytest.mark.parametrize("action_type", ["discrete", "levels", "continuous"])
def test_off_policy_switches_every_pzt_off_and_never_succeeds(action_type):
    # Without the random displacement the undriven swarm stays put (with it, the bench's
    # heavy-tailed jitter can carry a swarm into a near target now and then).
    env = tiny_maze(action_type=action_type, max_steps=15, physics={"noise_um": 0.0})
    r = evaluate_policy(env, OffPolicy(), episodes=2, seed=0)
    assert r["success_rate"] == 0.0 and r["per_episode"]["path_px"] == [0.0, 0.0]
    assert math.isnan(r["steps_to_target"]) and math.isnan(r["path_efficiency"])
    off = OffPolicy.action_for(env)
    assert env.action_space.contains(off)
    assert np.all(env.unwrapped.action_to_drive(off)[:, 1] == 0)
    if action_type != "continuous":
        assert off == 0


def test_random_policy_is_reproducible_with_its_seed():
    env = tiny_maze(max_steps=20)
    a = evaluate_policy(env, RandomPolicy(3), episodes=2, seed=0)["per_episode"]
    b = evaluate_policy(env, RandomPolicy(3), episodes=2, seed=0)["per_episode"]
    c = evaluate_policy(env, RandomPolicy(4), episodes=2, seed=0)["per_episode"]
    assert a["return"] == b["return"] and a["path_px"] == b["path_px"]
    assert a["path_px"] != c["path_px"]


def test_plain_box_env_works_without_path_efficiency():
    env = gym.make("CartPole-v1")
    r = evaluate_policy(env, RandomPolicy(0), episodes=3, seed=0)
    per = r["per_episode"]
    assert r["success_rate"] == 0.0 and r["collisions"] == 0.0
    assert per["return"] == [float(n) for n in per["length"]]   # +1 per step
    assert r["return"] == r["length"]
    assert math.isnan(r["path_efficiency"]) and all(math.isnan(p) for p in per["path_px"])
    with pytest.raises(TypeError, match="all PZTs off"):
        evaluate_policy(env, OffPolicy(), episodes=1)
    with pytest.raises(TypeError, match="MicroRobotEnv"):
        evaluate_policy(env, PlannerPolicy(), episodes=1)


def test_reference_scores_are_the_controllers_that_apply_on_the_same_episodes():
    env = tiny_maze(max_steps=40)
    scores = reference_scores(env, episodes=3, seed=7)
    assert list(scores) == ["random", "off", "planner"]
    for name, policy in (("random", RandomPolicy(7)), ("off", OffPolicy()),
                         ("planner", PlannerPolicy())):
        r = evaluate_policy(env, policy, episodes=3, seed=7)
        assert scores[name] == {k: round(r[k], 3) for k in ("success_rate", "return",
                                                             "collisions")}
    assert scores["planner"]["success_rate"] > scores["random"]["success_rate"]
    # a standard env: no PZTs to switch off, no layout to plan in
    assert list(reference_scores(gym.make("CartPole-v1"), episodes=2)) == ["random"]


def test_frames_and_bad_inputs():
    env = tiny_maze(max_steps=8)
    r = evaluate_policy(env, OffPolicy(), episodes=2, seed=0, record_frames=True)
    assert len(r["frames"]) == r["per_episode"]["length"][0] + 1     # reset + every step
    assert r["frames"][0].shape == (64, 64, 3) and r["frames"][0].dtype == np.uint8
    with pytest.raises(ValueError, match="episodes"):
        evaluate_policy(env, OffPolicy(), episodes=0)
    with pytest.raises(TypeError, match="act"):
        evaluate_policy(env, object(), episodes=1)


class FakeAgent:
    """Records what AgentPolicy hands to Agent.policy; always action 0."""

    def __init__(self):
        self.firsts, self.states = [], []

    def policy(self, batch, state, first, greedy=False):
        assert greedy and all(v.shape[0] == 1 for v in batch.values())
        self.firsts.append(bool(first[0]))
        self.states.append(state)
        return np.zeros(1, np.int64), {"t": len(self.firsts)}


def test_agent_policy_carries_state_and_resets_it_per_episode():
    env = tiny_maze(max_steps=4)
    agent = FakeAgent()
    r = evaluate_policy(env, AgentPolicy(agent), episodes=2, seed=0)
    assert r["per_episode"]["length"] == [4, 4]
    assert agent.firsts == [True, False, False, False] * 2
    assert agent.states[0] is None and agent.states[4] is None
    assert agent.states[1] == {"t": 1} and agent.states[5] == {"t": 5}


def test_train_evaluate_keeps_its_keys_and_writes_the_gif(tmp_path):
    from microdreamer.agent import Agent, AgentConfig
    from microdreamer.train import TrainConfig, evaluate, make_env

    cfg = TrainConfig(env_kwargs={"layout_kwargs": {"cells": 2}, "max_steps": 5})
    probe = make_env(cfg)
    agent = Agent(probe.observation_space, probe.action_space, AgentConfig.from_preset(
        "tiny", deter=32, hidden=32, stoch=4, classes=4, blocks=1, units=32, cnn_depth=4,
        mlp_layers=1))
    probe.close()
    seen = []
    gif = tmp_path / "eval.gif"
    r = evaluate(agent, cfg, 2, seed=0, gif_path=gif, on_episode=seen.append)
    assert set(r) == {"eval/success_rate", "eval/return", "eval/steps_to_target",
                      "eval/collisions", "eval/path_efficiency", "eval/episodes"}
    assert r["eval/episodes"] == 2 and len(seen) == 2 and 0 <= r["eval/success_rate"] <= 1
    assert gif.is_file() and gif.stat().st_size > 0


def test_run_planner_is_evaluate_policy_with_its_key_names():
    env = tiny_maze().unwrapped
    r = run_planner(env, episodes=2, seed=7, record=True)
    e = evaluate_policy(env, PlannerPolicy(), episodes=2, seed=7)
    assert {"success_rate", "mean_return", "mean_length", "mean_collisions", "episodes",
            "frames"} <= set(r)
    assert (r["success_rate"], r["mean_return"], r["mean_length"], r["path_efficiency"]) == (
        e["success_rate"], e["return"], e["length"], e["path_efficiency"])
    assert len(r["frames"]) == e["per_episode"]["length"][0] + 1
