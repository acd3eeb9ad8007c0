"""DictObservation: standard Gymnasium observations as the Dict the agent reads."""

import gymnasium as gym
import numpy as np
import pytest

from microdreamer.agent import Agent, AgentConfig
from microdreamer.train import DictObservation


def test_box_vector_becomes_a_float_vector_with_its_bounds():
    env = DictObservation(gym.make("CartPole-v1"))
    space = env.observation_space["vector"]
    assert space.shape == (4,) and space.dtype == np.float32
    inner = env.env.observation_space
    assert np.array_equal(space.high, inner.high.astype(np.float32))
    obs, _ = env.reset(seed=0)
    raw, _ = gym.make("CartPole-v1").reset(seed=0)
    assert np.allclose(obs["vector"], raw) and obs["vector"] in space


def test_discrete_becomes_one_hot():
    env = DictObservation(gym.make("FrozenLake-v1"))
    obs, _ = env.reset(seed=0)
    assert env.observation_space["vector"].shape == (16,)
    assert obs["vector"].sum() == 1 and obs["vector"][0] == 1  # the start is state 0
    obs, *_ = env.step(2)  # right (slippery: some neighbour); still one hot
    assert obs["vector"].sum() == 1


def test_rgb_box_becomes_an_image_and_a_matrix_is_flattened():
    class Fake(gym.Env):
        def __init__(self, space):
            self.observation_space, self.action_space = space, gym.spaces.Discrete(2)

        def reset(self, seed=None, options=None):
            return self.observation_space.sample(), {}

    img = DictObservation(Fake(gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)))
    assert img.key == "image" and img.observation_space["image"].dtype == np.uint8
    mat = DictObservation(Fake(gym.spaces.Box(-1, 1, (2, 3), np.float64)))
    obs, _ = mat.reset()
    assert mat.observation_space["vector"].shape == (6,) and obs["vector"].shape == (6,)
    with pytest.raises(ValueError, match="neither a Dict, a Box nor a Discrete"):
        DictObservation(Fake(gym.spaces.Tuple((gym.spaces.Discrete(2),))))


def test_agent_builds_and_acts_on_a_wrapped_standard_task():
    env = DictObservation(gym.make("Pendulum-v1"))  # unbounded-free: bounds +-8 on speed
    cfg = AgentConfig.from_preset("size1m")
    agent = Agent(env.observation_space, env.action_space, cfg)
    obs, _ = env.reset(seed=0)
    action, _ = agent.policy({k: v[None] for k, v in obs.items()}, None, np.array([True]))
    assert env.action_space.contains(np.asarray(action[0], np.float32))
